"""The launch's supervisor: the scenario's [[process_faults]] on the scenario clock, child
exits (planned or not), --respawn, liveliness lost/back, and the events of it all."""
from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time

from .children import Child, exit_desc

LIVELINESS_GRACE = 3.0           # wall s a live child's token may be missing before the run
                                 # fails under --on-exit stop (by default a lost token is
                                 # only logged): with the 1 s Zenoh lease an overloaded
                                 # launcher (SCHED_OTHER under RT throttling) can drop a link
                                 # that reconnects at once; a dead child is caught by poll()
LOST_CONFIRM = 0.1               # wall s a token must stay missing (process alive) to count:
                                 # a dying process's token may go a moment before poll() sees it
RESPAWN_MAX = 3                  # --respawn: restarts per child at most (a crash loop ends)
RESPAWN_DELAY = 1.0              # wall s between a child's death and its respawn


def _r(t: float | None) -> float | None:
    return None if t is None else round(float(t), 3)


class Supervisor:
    """The run's bookkeeping: the scenario's [[process_faults]] on the scenario clock,
    child exits (planned or not), liveliness lost/back, and the events of it all."""

    def __init__(self, scn, children: list[Child], speed: float, quiet: bool,
                 restart_args=None, on_restart=None, stream=sys.stderr,
                 respawn: int = 0, respawn_delay: float = RESPAWN_DELAY, on_event=None):
        from ..scenario import process_fault_robot
        self.scn, self.children, self.speed, self.quiet = scn, children, speed, quiet
        self.respawn, self.respawn_delay = respawn, respawn_delay
        self.respawns: list[tuple[float, Child]] = []         # (wall time due, child)
        self.respawned: dict[str, int] = {}                   # name -> times respawned
        self.stream = stream
        self.restart_args = restart_args or (lambda c: [])
        self.on_restart = on_restart or (lambda c: None)
        self.pending: list[tuple[dict, Child]] = []
        for f in sorted(scn.extra.get("process_faults", ()), key=lambda f: f["at"]):
            rid = process_fault_robot(f["target"])
            c = next(c for c in children if (c.role == "plant" if rid is None
                                             else c.role == "robot" and c.robot == rid))
            self.pending.append((f, c))
        self.active: list[tuple[float, dict, Child]] = []     # (scenario end, entry, child)
        self.faults: list[dict] = []
        self.events: list[dict] = []
        self.exits: list[dict] = []                           # unplanned
        self.dead_unplanned: list[Child] = []
        self.on_event = on_event                              # the live view's /faults

    def say(self, text: str) -> None:
        if not self.quiet:
            print(f"formation launch: {text}", file=self.stream, flush=True)

    def event(self, t: float | None, what: str, c: Child, **extra) -> None:
        ev = {"t": _r(t), "what": what, "process": c.name, "pid": c.pid, **extra}
        self.events.append(ev)
        if self.on_event is not None:
            self.on_event(ev)

    def next_due(self) -> float | None:
        due = [f["at"] for f, _ in self.pending] + [end for end, _, _ in self.active]
        return min(due) if due else None

    # --- faults --------------------------------------------------------------------------
    def run_due(self, t: float, now_t) -> None:
        """Apply every fault due at scenario time t (ends of running faults first)."""
        for item in sorted([a for a in self.active if a[0] <= t], key=lambda a: a[0]):
            self.active.remove(item)
            self._end(item[1], item[2], now_t())
        while self.pending and self.pending[0][0]["at"] <= t:
            f, c = self.pending.pop(0)
            self._apply(f, c, now_t)

    def _apply(self, f: dict, c: Child, now_t) -> None:
        entry = {"kind": f["kind"], "target": f["target"], "at": f["at"],
                 "duration": f["duration"], "applied_at": None, "ended_at": None, "pid": c.pid}
        self.faults.append(entry)
        if c.poll() is not None:
            entry["skipped"] = f"{c.name} not running ({exit_desc(c.poll())})"
            self.event(now_t(), f"fault {f['kind']} skipped: not running", c)
            self.say(f"{c.name}: fault {f['kind']} at t={f['at']:g} s skipped: not running")
            return
        sig = signal.SIGSTOP if f["kind"] == "stop" else signal.SIGKILL
        if sig == signal.SIGKILL:
            c.planned_exit = True
        try:
            os.kill(c.pid, sig)
        except ProcessLookupError:
            pass
        t = now_t()
        entry["applied_at"] = _r(t)
        if f["kind"] == "stop":
            c.frozen = True
            self.active.append((t + f["duration"], entry, c))
        elif f["kind"] == "restart":
            self.active.append((t + f["duration"], entry, c))
        self.event(t, f"fault {f['kind']} applied ({sig.name})", c)
        self.say(f"{c.name} (pid {c.pid}): fault {f['kind']} ({sig.name}) at t={t:.3f} s"
                 + (f" for {f['duration']:g} s" if f["duration"] else ""))

    def _end(self, entry: dict, c: Child, t: float | None, run_over: bool = False) -> None:
        if entry["kind"] == "stop":
            try:
                os.kill(c.pid, signal.SIGCONT)
            except ProcessLookupError:
                pass
            c.frozen = False
            entry["ended_at"] = _r(t)
            self.event(t, "fault stop ended (SIGCONT)" + (": the run is over" if run_over else ""), c)
            self.say(f"{c.name} (pid {c.pid}): SIGCONT at t={t:.3f} s")
        elif run_over:
            entry["not_restarted"] = "the run ended first"
        else:                                          # restart: the same command again
            self._restart(c, t, "restarted")
            entry["ended_at"] = _r(t)
            entry["new_pid"] = c.pid

    def _restart(self, c: Child, t: float | None, what: str) -> None:
        """The same command line again (a robot joins from where it stands, the plant
        resumes from its checkpoint: restart_args) -- the restart fault's and --respawn's
        one way of starting a child again."""
        try:
            c.proc.wait(timeout=5.0)                   # dead already: reaped at once
        except subprocess.TimeoutExpired:
            pass
        old = c.pid
        c.exit_seen = True
        c.restart(self.restart_args(c))
        self.event(t, f"{what} (was pid {old})", c)
        self.say(f"{c.name}: {what} at t={t if t is not None else math.nan:.3f} s, pid {c.pid} "
                 f"(was {old})")
        self.on_restart(c)

    # --- --respawn -------------------------------------------------------------------------
    def respawn_pending(self, role: str | None = None) -> bool:
        return any(role is None or c.role == role for _, c in self.respawns)

    def run_respawns(self, t: float | None) -> None:
        """Start again every child whose respawn delay is over."""
        now = time.monotonic()
        for item in [r for r in self.respawns if r[0] <= now]:
            self.respawns.remove(item)
            c = item[1]
            self.respawned[c.name] = self.respawned.get(c.name, 0) + 1
            self._restart(c, t, f"respawned ({self.respawned[c.name]} of {self.respawn})")
            for e in reversed(self.exits):
                if e["process"] == c.name:
                    e["respawned"] = True
                    break

    def finalize(self, t: float | None) -> None:
        """The run is over: continue what is stopped, note what never came."""
        for end, entry, c in sorted(self.active, key=lambda a: a[0]):
            self._end(entry, c, t, run_over=True)
        self.active = []
        for f, c in self.pending:
            self.faults.append({"kind": f["kind"], "target": f["target"], "at": f["at"],
                                "duration": f["duration"], "applied_at": None, "ended_at": None,
                                "pid": None, "skipped": "the run ended first"})
        self.pending = []

    # --- exits and liveliness ------------------------------------------------------------
    def check_exits(self, t: float | None, progress) -> list[Child]:
        """Record children that exited since the last call; returns the unplanned ones."""
        new = []
        for c in self.children:
            code = c.poll()
            if code is None or c.exit_seen:
                continue
            c.exit_seen = True
            if c.robot is not None:
                with progress.lock:
                    progress.modes[c.robot] = "dead"
            if c.planned_exit:
                self.event(t, f"exited ({exit_desc(code)}, planned)", c)
                continue
            new.append(c)
            self.dead_unplanned.append(c)
            self.exits.append({"process": c.name, "pid": c.pid, "status": code if code >= 0 else None,
                               "signal": exit_desc(code) if code < 0 else None, "t": _r(t)})
            self.event(t, f"exited unplanned ({exit_desc(code)})", c)
            self.say(f"{c.name} (pid {c.pid}) exited: {exit_desc(code)}"
                     + (f" at t={t:.2f} s" if t is not None else ""))
            if c.role in ("robot", "plant") and t is not None and not c.stopping:
                if self.respawned.get(c.name, 0) < self.respawn:
                    self.respawns.append((time.monotonic() + self.respawn_delay, c))
                    self.say(f"{c.name}: respawn in {self.respawn_delay:g} s")
                elif self.respawn:
                    self.event(t, f"not respawned: {self.respawn} respawns used", c)
                    self.say(f"{c.name}: not respawned ({self.respawn} respawns used)")
        return new

    def check_liveliness(self, watcher, keyof, t: float | None) -> list[Child]:
        """Log a lost token of a live process once, and once more when it is back.
        Returns the live, not-frozen children whose token has been missing for more than
        LIVELINESS_GRACE (the strict policy, --on-exit stop, ends the run on them)."""
        now = time.monotonic()
        long_lost = []
        for c in self.children:
            key = keyof(c)
            if key is None or c.poll() is not None:
                c.lost_at = None
                c.lost_reported = False
                continue
            if watcher.is_alive(key):
                if not c.token_seen:
                    c.token_seen = True
                    if c.restarted:
                        dt = now - c.started_wall
                        self.event(t, f"ready {dt:.1f} s after its restart", c)
                        self.say(f"{c.name}: ready {dt:.1f} s after its restart")
                if c.lost_at is not None and c.lost_reported:
                    dt = now - c.lost_at
                    self.event(t, f"liveliness back after {dt:.1f} s", c, after=round(dt, 3))
                    self.say(f"{c.name}: liveliness back after {dt:.1f} s")
                c.lost_at = None
                c.lost_reported = False
                continue
            if not c.token_seen:
                continue                        # (re)starting: not ready yet
            if c.lost_at is None:
                c.lost_at = now
                c.lost_t = t
            elif not c.lost_reported and now - c.lost_at >= LOST_CONFIRM:
                c.lost_reported = True
                self.event(c.lost_t, "liveliness lost (process alive)", c)
                self.say(f"{c.name}: liveliness lost (process alive)")
            if c.lost_at is not None and now - c.lost_at > LIVELINESS_GRACE and not c.frozen:
                long_lost.append(c)
        return long_lost
