"""Overload monitor: a control loop that cannot hold its rate stops on purpose.

Each step reports the time since the previous one; the ticks it missed are summed over a
sliding WINDOW.  When at least MIN_LATE_STEPS steps were late and the missed ticks reach
MISSED_SHARE of the window's ticks, the loop is overloaded: the agent halts (controlled
stop, formation.core.safe_stop) and reports why.  A single long gap (a freeze, a host
stall) counts at most RESUME_TICKS missed ticks: it is a resume, not an overload, and one
of them never trips the monitor.  Random overruns (10 % of ticks, as a busy machine gives)
stay below the share; a loop that runs only every 2nd tick, or misses a third of them,
does not.
"""
from __future__ import annotations

from collections import deque

WINDOW = 1.0             # s
MISSED_SHARE = 0.25      # of the window's ticks
MIN_LATE_STEPS = 5


class OverloadMonitor:
    def __init__(self, period: float, cap: int, window: float = WINDOW,
                 share: float = MISSED_SHARE, min_late: int = MIN_LATE_STEPS):
        self.T = period
        self.cap = cap
        self.window = window
        self.need = share * window / period
        self.min_late = min_late
        self.late: deque = deque()       # (t, missed ticks) of the late steps in the window
        self.missed = 0

    def step(self, t: float, dt: float) -> str | None:
        """Report one step at t, dt after the previous; the reason once overloaded."""
        missed = min(self.cap, int(dt / self.T + 0.5) - 1)
        if missed > 0:
            self.late.append((t, missed))
            self.missed += missed
        late = self.late
        while late and late[0][0] <= t - self.window:
            self.missed -= late.popleft()[1]
        if len(late) >= self.min_late and self.missed >= self.need:
            return (f"overload: {self.missed} of {int(round(self.window / self.T))} ticks "
                    f"missed in {self.window:g} s")
        return None
