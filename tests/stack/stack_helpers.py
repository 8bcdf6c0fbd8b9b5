"""Fixtures for the multi-process stack tests.

Every process a test starts is ended by pid in a finally block (SIGKILL after SIGINT
and SIGTERM), including the plant and robot processes a launcher started (read back
from processes.json).  Nothing is found by name.
"""
from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PY = sys.executable
SPEED = float(os.environ.get("FORMATION_TEST_SPEED", "2"))


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    # a zombie child of ours still answers kill(0): reap check through /proc
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


def kill_pid(pid: int) -> None:
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
        if not pid_alive(pid):
            return
        try:
            os.kill(pid, sig)
        except ProcessLookupError:
            return
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline and pid_alive(pid):
            time.sleep(0.02)


class Proc:
    """A child process whose stdout+stderr lines are collected by a thread."""

    def __init__(self, cmd, cwd=ROOT, env=None):
        self.cmd = cmd
        self.p = subprocess.Popen(cmd, cwd=cwd, env=env, stdout=subprocess.PIPE,
                                  stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, text=True)
        self.pid = self.p.pid
        self.lines: list[str] = []
        self.q: queue.Queue[str | None] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.p.stdout:
            self.lines.append(line.rstrip("\n"))
            self.q.put(line.rstrip("\n"))
        self.q.put(None)

    def wait_line(self, pred, timeout: float) -> str:
        """Block until a line satisfying pred arrives (an event), bounded by timeout."""
        deadline = time.monotonic() + timeout
        for line in list(self.lines):
            if pred(line):
                return line
        while True:
            rest = deadline - time.monotonic()
            if rest <= 0:
                raise AssertionError(f"no matching line within {timeout} s; output:\n"
                                     + "\n".join(self.lines[-40:]))
            try:
                line = self.q.get(timeout=rest)
            except queue.Empty:
                continue
            if line is None:
                raise AssertionError(f"process exited ({self.p.poll()}) before a matching line; "
                                     "output:\n" + "\n".join(self.lines[-40:]))
            if pred(line):
                return line

    def wait(self, timeout: float) -> int:
        return self.p.wait(timeout=timeout)

    def output(self) -> str:
        return "\n".join(self.lines)


@pytest.fixture
def procs():
    """Start processes with procs.start(cmd); all are killed by pid at teardown, and so are
    the children listed in any processes.json registered with procs.watch(dir)."""
    started: list[Proc] = []
    dirs: list[Path] = []

    class Starter:
        def start(self, cmd, **kw) -> Proc:
            p = Proc(cmd, **kw)
            started.append(p)
            return p

        def watch(self, out: Path) -> None:
            dirs.append(out)

    try:
        yield Starter()
    finally:
        for p in started:
            kill_pid(p.pid)
            try:
                p.p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                pass
        for d in dirs:
            f = d / "processes.json"
            if f.exists():
                for info in json.loads(f.read_text())["processes"]:
                    kill_pid(info["pid"])


FORMATION = str(Path(PY).parent / "formation")      # the console script of the venv


def formation_cmd(*args) -> list[str]:
    return [FORMATION, *map(str, args)]
