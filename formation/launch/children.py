"""The launcher's child processes: start (and start again), poll, log tail, stop."""
from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import time
from pathlib import Path

STOP_WAITS = (1.5, 1.0, 1.0)     # s after SIGINT, SIGTERM, SIGKILL
LOG_TAIL = 15


def _pdeathsig() -> None:                       # runs in the child before exec
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)           # PR_SET_PDEATHSIG
    except Exception:
        pass


class Child:
    def __init__(self, role: str, robot: int | None, cmd: list[str], log_path: Path, env=None):
        self.role, self.robot, self.cmd, self.log_path = role, robot, cmd, log_path
        self.env = env
        log_path.parent.mkdir(parents=True, exist_ok=True)
        self.log = open(log_path, "wb")
        self.pids: list[int] = []
        self._start(cmd)

    def _start(self, cmd: list[str]) -> None:
        self.proc = subprocess.Popen(cmd, stdout=self.log, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, preexec_fn=_pdeathsig, env=self.env)
        self.pid = self.proc.pid
        self.pids.append(self.pid)
        self.stopping = False
        self.planned_exit = False     # killed by a [[process_faults]] entry: not a failure
        self.exit_seen = False        # its exit has been recorded (event / planned)
        self.frozen = False           # SIGSTOPped by a [[process_faults]] entry
        self.token_seen = False       # this process's liveliness token has appeared
        self.lost_at: float | None = None     # wall time its token went missing (alive)
        self.lost_reported = False
        self.started_wall = time.monotonic()

    def restart(self, extra: list[str] = ()) -> None:
        """Start the same command again (the old process is gone), same log (appended)."""
        self.log.write(f"--- formation launch: restarted (was pid {self.pid}) ---\n".encode())
        self.log.flush()
        self._start([*self.cmd, *extra])
        self.restarted = True

    restarted = False

    @property
    def name(self) -> str:
        return self.role if self.robot is None else f"{self.role}{self.robot}"

    def poll(self):
        return self.proc.poll()

    def tail(self, n: int = LOG_TAIL) -> list[str]:
        try:
            if not self.log.closed:
                self.log.flush()
            lines = self.log_path.read_text(errors="replace").splitlines()
        except (OSError, ValueError):
            return []
        return lines[-n:]

    def info(self) -> dict:
        return {"role": self.role, "robot": self.robot, "pid": self.pid, "pids": list(self.pids),
                "cmd": self.cmd, "log": str(self.log_path)}


def exit_desc(code: int | None) -> str:
    """'SIGKILL' for a death by signal, 'status 1' for an exit."""
    if code is None:
        return "running"
    if code < 0:
        try:
            return signal.Signals(-code).name
        except ValueError:
            return f"signal {-code}"
    return f"status {code}"


def stop_children(children: list[Child], waits=STOP_WAITS) -> None:
    """SIGCONT (a SIGSTOPped child ignores the rest until continued), then SIGINT, then
    SIGTERM, then SIGKILL, each with a bounded wait."""
    alive = [c for c in children if c.poll() is None]
    for c in alive:
        try:
            os.kill(c.pid, signal.SIGCONT)
        except ProcessLookupError:
            pass
        c.frozen = False
    for sig, wait in zip((signal.SIGINT, signal.SIGTERM, signal.SIGKILL), waits):
        for c in alive:
            c.stopping = True
            try:
                os.kill(c.pid, sig)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + wait
        for c in alive:
            try:
                c.proc.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
        alive = [c for c in alive if c.poll() is None]
        if not alive:
            break
    for c in children:
        try:
            c.log.close()
        except Exception:
            pass


def _open_when_up(router: Child, endpoint: str, open_session, peer_config):
    """Wait for the router's READY line in its log (an event, bounded), then connect."""
    deadline = time.monotonic() + 20.0
    while time.monotonic() < deadline:
        if router.poll() is not None:
            raise RuntimeError(f"zenoh router exited with status {router.poll()}")
        try:
            if "READY" in router.log_path.read_text(errors="replace"):
                return open_session(peer_config(connect=[endpoint]))
        except OSError:
            pass
        time.sleep(0.02)
    raise RuntimeError("zenoh router not ready after 20 s")
