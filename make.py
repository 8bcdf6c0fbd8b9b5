#!/usr/bin/env python3
"""Set-up and entry commands; needs only Python >= 3.11.

    python3 make.py run     # create .venv, install, run the paper scenario as separate processes
    python3 make.py test    # create .venv, install with test extras, run the whole test suite
                            # (with arguments: pytest with those arguments, nothing else)

Extra arguments after the verb are passed on (to `formation launch` or to pytest).
"""
from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent
VENV = ROOT / ".venv"
BIN = VENV / ("Scripts" if os.name == "nt" else "bin")
PY = BIN / "python"


def _ensure_venv(extras: str) -> None:
    if sys.version_info < (3, 11):
        sys.exit(f"make.py: Python >= 3.11 is needed, this is {sys.version.split()[0]}")
    if not PY.exists():
        subprocess.check_call([sys.executable, "-m", "venv", str(VENV)])
    stamp = VENV / f".installed-{extras or 'base'}"
    digest = hashlib.sha256((ROOT / "pyproject.toml").read_bytes()).hexdigest()
    if stamp.exists() and stamp.read_text() == digest:
        return
    subprocess.check_call([str(PY), "-m", "pip", "install", "-q", "--upgrade", "pip"])
    target = f".[{extras}]" if extras else "."
    subprocess.check_call([str(PY), "-m", "pip", "install", "-q", "-e", target], cwd=ROOT)
    stamp.write_text(digest)


def main(argv: list[str]) -> int:
    if not argv or argv[0] not in {"run", "test"}:
        print(__doc__.strip())
        return 2
    verb, rest = argv[0], argv[1:]
    if verb == "run":
        _ensure_venv("")
        args = rest or ["scenarios/paper-static.toml", "--out", "results/paper-static"]
        return subprocess.call([str(BIN / "formation"), "launch", *args], cwd=ROOT)
    _ensure_venv("test")
    if rest:
        return subprocess.call([str(PY), "-m", "pytest", *rest], cwd=ROOT)
    return _whole_suite()


def _lowest_priority() -> None:
    """In the child before exec: SCHED_IDLE (it runs on what nothing else wants), and nice
    19 where that policy is not allowed."""
    os.nice(19)
    try:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    except (AttributeError, OSError):
        pass


def _call_in_background(cmd: list[str]) -> int:
    """``cmd`` at the least CPU share: SCHED_IDLE and nice 19, in a session of its own whose
    autogroup is at nice 19 too.  With the kernel's autogroup scheduling
    (sched_autogroup_enabled, on here and in CI) nice ranks processes only within one
    session's group, and the groups share the CPU equally: qemu, in a session of its own
    (tests/vm/vm.py), got about half of the two cores beside the nice-19 tests."""
    proc = subprocess.Popen(cmd, cwd=ROOT, start_new_session=True, preexec_fn=_lowest_priority)
    try:
        Path(f"/proc/{proc.pid}/autogroup").write_text("19\n")
    except OSError:
        pass                             # no autogroup scheduling: the policy and nice rank it
    try:
        return proc.wait()
    except BaseException:                # Ctrl-C reaches our process group, not its session
        os.killpg(proc.pid, signal.SIGINT)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        raise


def _whole_suite() -> int:
    """Every test, in two phases, to fit CI's 25 minutes on 2 cores:

    1. the in-process tests on two xdist workers, and the SocketCAN VM test (tests/vm;
       FORMATION_VM=0 leaves it out, and it skips where there is no qemu) beside them, they
       in the background (_call_in_background), so the guest's clock is the only
       timing-sensitive thing running and gets the CPU first;
    2. the multi-process tests, one at a time: each holds its robots' rate on its own clock,
       and two at once would overload two cores.
    """
    pytest = [str(PY), "-m", "pytest"]
    vm_test = "tests/vm/test_socketcan_vm.py"
    fast = [*pytest, "-m", "not slow", "-n", "2", "--durations=10", f"--ignore={vm_test}"]
    slow = [*pytest, "-m", "slow", "--durations=20", f"--ignore={vm_test}"]
    rcs = {}
    if os.environ.get("FORMATION_VM", "1") == "1":
        vm_log = ROOT / ".pytest-vm.log"
        with open(vm_log, "w") as log:
            vm = subprocess.Popen([*pytest, vm_test, "-p", "no:cacheprovider", "-rs", "-s"],
                                  cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
            try:
                rcs["in-process"] = _call_in_background(fast)
            finally:
                rcs["vm"] = vm.wait()
        print(f"\n----- {vm_test} (run beside the in-process tests; log {vm_log.name}) -----")
        print(vm_log.read_text(), end="", flush=True)
    else:
        rcs["in-process"] = subprocess.call(fast, cwd=ROOT)
        slow = slow[:-1]                 # the VM test is collected, and says why it skips
    rcs["multi-process"] = subprocess.call(slow, cwd=ROOT)
    print("make.py test: " + ", ".join(f"{k} exit {v}" for k, v in rcs.items()), flush=True)
    return max(rcs.values())


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
