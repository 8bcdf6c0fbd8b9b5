"""Two processes exchange frames over the fallback bus; a private network namespace run proves
the bus needs nothing but loopback."""

import json
import os
import select
import shutil
import subprocess
import sys

import can
import pytest

from protocol import can_codec as c
from protocol.udp_bus import LoopbackUdpBus, stop_frame

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _readline(proc, timeout=10.0) -> str:
    ready, _, _ = select.select([proc.stdout], [], [], timeout)
    if not ready:
        raise AssertionError(f"process {proc.pid} printed nothing within {timeout} s")
    return proc.stdout.readline()


def _end(proc):
    """End a process we started, by its pid, if it has not ended by itself."""
    if proc.poll() is None:
        proc.kill()
    proc.wait(timeout=10)


def test_two_processes_exchange_frames():
    channel = f"t-proc-{os.getpid()}"
    bus = LoopbackUdpBus(channel=channel)        # open before the peer can answer
    peer = subprocess.Popen([sys.executable, "-m", "protocol.udp_bus", "echo", "--channel", channel],
                            stdout=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        assert _readline(peer).startswith("ready")
        left, right = c.axis_nodes(2)
        sent = []
        for i in range(200):
            msg = c.set_input_torque(left if i % 2 else right, 0.01 * i)
            bus.send(msg)
            sent.append(msg)
        got = [bus.recv(timeout=2.0) for _ in sent]
        assert all(g is not None for g in got)
        for s, g in zip(sent, got):                 # echo: id + 1, same DLC and data
            assert g.arbitration_id == s.arbitration_id + 1 and g.dlc == s.dlc
            assert bytes(g.data) == bytes(s.data)
        bus.send(stop_frame())
        report = json.loads(_readline(peer))
        assert report["frames"] == 200 and report["lost"] == 0 and report["malformed"] == 0
        assert peer.wait(timeout=10) == 0
        assert bus.stats["lost"] == 0
    finally:
        _end(peer)
        bus.shutdown()


def _unshare_works() -> bool:
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return False
    try:
        return subprocess.run(["unshare", "-n", "true"], capture_output=True, timeout=10).returncode == 0
    except (OSError, subprocess.SubprocessError):
        return False


@pytest.mark.skipif(not _unshare_works(), reason="needs `unshare -n` (root or user namespaces) and `ip`")
def test_runs_in_private_network_namespace_with_only_lo():
    script = f"ip link set lo up && exec {sys.executable} -m protocol.udp_bus selftest --channel netns --frames 50"
    proc = subprocess.Popen(["unshare", "-n", "--", "sh", "-c", script], stdout=subprocess.PIPE,
                            text=True, cwd=ROOT)
    try:
        out, _ = proc.communicate(timeout=30)
    finally:
        _end(proc)
    report = json.loads(out.strip().splitlines()[-1])
    assert report["interfaces"] == ["lo"]          # nothing else exists to send on
    assert report["ready"] and report["echoed"] == report["frames"] == 50
    assert proc.returncode == 0
