"""tests/vm/vm.py's teardown without qemu: a fake 'qemu' (a shell that ignores SIGTERM) must
be gone by pid whatever ends the run -- the timeout, or a signal that lands while the run is
already waiting for the guest to power off (the harness's SIGTERM handler raises
KeyboardInterrupt) -- and its temporary directory with it.  A qemu left behind keeps
emulated CPUs spinning on the host's cores; one did, for 10 minutes, under the next VM
test's timing."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import vm  # noqa: E402


@pytest.fixture
def fake_qemu(monkeypatch, tmp_path):
    pidfile = tmp_path / "pid"
    monkeypatch.setattr(vm, "POWEROFF_WAIT", 0.5)
    monkeypatch.setattr(vm, "find_setup", lambda kernel=None: ("0-test", tmp_path, {}, "bb", "q"))
    monkeypatch.setattr(vm, "build_initramfs", lambda dest, *a, **k: (
        work.append(Path(dest).parent), Path(dest).write_bytes(b"")))
    work = []
    monkeypatch.setattr(vm, "qemu_command", lambda *a, **k: [
        "sh", "-c", f"trap '' TERM INT; echo $$ > {pidfile}; echo booting; "
        "while :; do sleep 0.05; done"])
    started = []

    class Popen(subprocess.Popen):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            started.append(self)
    monkeypatch.setattr(vm.subprocess, "Popen", Popen)
    yield started, work
    for p in started:              # whatever the test saw, leave nothing running
        if p.poll() is None:
            p.kill()
            p.wait()


def _gone(p: subprocess.Popen) -> bool:
    return p.poll() is not None


def _cleaned(work: list[Path]) -> bool:
    """The run's temporary directory (initramfs, output share) is removed."""
    return len(work) == 1 and not work[0].exists()


def test_timeout_kills_the_guest(fake_qemu):
    started, work = fake_qemu
    rc, console = vm.run("true", timeout=0.5, echo=None)
    assert rc == vm.EXIT_VM_FAILED and "timeout" in console
    assert started and _gone(started[0]) and _cleaned(work)


def test_a_signal_during_the_poweroff_wait_still_kills_the_guest(fake_qemu, monkeypatch):
    cls = vm.subprocess.Popen                # the fixture's recording subclass
    base_wait = cls.__mro__[1].wait
    calls = []

    def wait(self, timeout=None):
        calls.append(timeout)
        if len(calls) == 1:        # the SIGTERM handler's KeyboardInterrupt, mid-wait
            raise KeyboardInterrupt
        return base_wait(self, timeout)
    monkeypatch.setattr(cls, "wait", wait)
    started, work = fake_qemu
    with pytest.raises(KeyboardInterrupt):
        vm.run("true", timeout=0.5, echo=None)
    p = started[0]
    assert _gone(p), f"the fake qemu (pid {p.pid}) outlived the run"
    assert _cleaned(work), f"{work} left behind"
    with pytest.raises(ProcessLookupError):
        os.kill(p.pid, 0)
