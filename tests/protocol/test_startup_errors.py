"""Start-up errors of the real buses are one line and exit 2, never a traceback (issue 17):
a SocketCAN channel that is not there, and a host whose /dev/shm Zenoh cannot use.
(The VM test, tests/vm/, checks the same missing-channel line on a kernel that has CAN.)"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCENARIO = ROOT / "tests" / "vm" / "vm-short.toml"


def formation(*args, pre: tuple[str, ...] = (), timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([*pre, sys.executable, "-m", "formation.cli", *map(str, args)],
                          cwd=ROOT, capture_output=True, text=True, timeout=timeout)


def one_line(p: subprocess.CompletedProcess) -> str:
    assert p.returncode == 2, (p.returncode, p.stderr[-2000:])
    assert "Traceback" not in p.stderr, p.stderr[-2000:]
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1, lines
    return lines[0]


def test_robot_on_a_missing_socketcan_channel():
    line = one_line(formation("robot", SCENARIO, "--id", 2, "--can-interface", "socketcan",
                              "--can-channel", "vcan97"))
    assert "vcan97" in line and "docker/vcan-setup.sh up 97" in line, line


def test_launch_on_missing_socketcan_channels(tmp_path):
    if os.path.exists("/sys/class/net/vcan1"):
        pytest.skip("this host has vcan1: the channel is not missing")
    line = one_line(formation("launch", SCENARIO, "--can-interface", "socketcan",
                              "--out", tmp_path / "run", "--no-figures"))
    assert "vcan1" in line and "docker/vcan-setup.sh" in line, line


def _without_shm() -> tuple[str, ...]:
    """A command prefix running the rest in a private mount namespace whose /dev/shm is an
    empty read-only tmpfs (the host's is untouched); skips where that is not allowed."""
    unshare = shutil.which("unshare")
    if unshare is None:
        pytest.skip("no unshare(1)")
    probe = subprocess.run([unshare, "--mount", "--propagation", "private", "sh", "-c",
                            "mount -t tmpfs -o ro,size=4k none /dev/shm"],
                           capture_output=True, text=True)
    if probe.returncode != 0:
        pytest.skip(f"cannot make a private /dev/shm here: {probe.stderr.strip()[:100]}")
    return (unshare, "--mount", "--propagation", "private", "sh", "-c",
            'mount -t tmpfs -o ro,size=4k none /dev/shm && exec "$@"', "sh")


@pytest.mark.parametrize("prog", ["launch", "robot"])
def test_no_usable_dev_shm(tmp_path, prog):
    pre = _without_shm()
    args = (["launch", SCENARIO, "--out", tmp_path / "run", "--no-figures"] if prog == "launch"
            else ["robot", SCENARIO, "--id", 2, "--can-interface", "formation_udp",
                  "--can-prefix", f"shm{os.getpid()}-"])
    line = one_line(formation(*args, pre=pre))
    assert "/dev/shm" in line, line
