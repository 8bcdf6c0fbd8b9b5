"""Progress of a launch on stderr (scenario time, every robot's mode), fed by the robots'
status and the plant's truth samples."""
from __future__ import annotations

import shutil
import sys
import threading
import time


class Progress:
    def __init__(self, scn, stream=sys.stderr):
        self.scn = scn
        self.stream = stream
        self.tty = stream.isatty()
        self.last = 0.0
        self.every = 0.2 if self.tty else 5.0
        self.t = 0.0
        self.t0: float | None = None      # the plant's start time on the clock (from truth)
        self.T = 1.0 / scn.control["rate_hz"]
        self.modes: dict[int, str] = {r.id: "starting" for r in scn.robots}
        self.truth: list[tuple[float, tuple[int, ...], tuple]] = []    # (t, ids, states) at 10 Hz
        self.lock = threading.Lock()
        from protocol.rejects import Rejects
        self.rejects = Rejects("formation launch", stream)   # bad status/truth samples

    def line(self, wall: float) -> str:
        d = self.scn.duration
        frac = min(1.0, self.t / d) if d else 0.0
        n = 24
        bar = "#" * int(frac * n) + "-" * (n - int(frac * n))
        robots = " ".join(f"{rid}:{m}" for rid, m in sorted(self.modes.items()))
        return f"[{bar}] t={self.t:6.1f}/{d:.0f} s wall {wall:6.1f} s  {robots}"

    def show(self, wall: float, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self.last < self.every:
            return
        self.last = now
        with self.lock:
            text = self.line(wall)
        if self.tty:
            cols = shutil.get_terminal_size().columns    # (80, 24) when not a terminal
            self.stream.write("\r" + text[:160].ljust(160)[:max(20, cols - 1)])
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def end(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


def _on_status(sample, progress: Progress, live=None) -> None:
    from protocol.messages import Status
    from protocol.rejects import decode_or_reject
    st = decode_or_reject(Status.decode, sample.payload, progress.rejects, "status")
    if st is None:
        return
    with progress.lock:
        progress.modes[st.robot_id] = st.mode
    if live is not None:
        live.on_status(st)


def _on_truth(sample, progress: Progress, live=None) -> None:
    from protocol.messages import Truth
    from protocol.rejects import decode_or_reject
    tr = decode_or_reject(Truth.decode, sample.payload, progress.rejects, "truth")
    if tr is None:
        return
    with progress.lock:
        progress.t = max(progress.t, tr.t)
        progress.truth.append((tr.t, tr.robot_ids, tr.states))
        if tr.t > 0:      # stamp = clock now, t = now - t0 (within a physics step); the
            # samples before the start (the plant publishes from the moment it picks t0)
            # carry t = 0 and say nothing about t0
            progress.t0 = round((tr.stamp - tr.t) / progress.T) * progress.T
    if live is not None:
        live.on_truth(tr)


def _capacity_warning(scn, speed: float) -> None:
    """One line when the team is beyond what this machine sustains (formation.capacity):
    its robots would overrun and stop with 'overload' instead of holding the formation."""
    from ..capacity import HEADROOM, estimate
    try:
        est = estimate(scn, speed)
    except Exception:                     # an estimate must never stop a launch
        return
    if not est["fits"]:
        print(f"formation launch: warning: {est['robots']} robots at {speed:g}x need about "
              f"{est['need_cores']:.1f} CPUs by this machine's measured cost, it has "
              f"{est['cores']} (plan: {HEADROOM:.0%}); expect overruns, and robots that cannot "
              "hold their rate stop with 'overload'", file=sys.stderr)
