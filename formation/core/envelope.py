"""Envelope monitor: the last line of defence against a controller that diverges.

A robot whose own (estimated) speed or turn rate leaves its role's limits by more than
MARGIN, or whose distance to its own reference grows beyond TRACK_LIMIT, is halted: it
brakes to rest (formation.core.safe_stop) and says why, for the rest of the run.  The
limits are the ones its planner never asks beyond ([planner] for a leader, [follower]
for a follower), so a robot inside them is doing what it was told.  The validator
(formation.metrics) applies the same limits to the true state.
"""
from __future__ import annotations

import math

MARGIN = 0.10            # share above a limit that counts as a violation
TRACK_LIMIT = 0.5        # m from the reference: nominal tracking is ~1e-4 m


def role_limits(scn, role: str) -> tuple[float, float]:
    """(max speed, max turn rate) the planner of this role never asks beyond."""
    sec = scn.planner if role == "leader" else scn.follower
    return float(sec["max_speed"]), float(sec["max_turn_rate"])


class Envelope:
    def __init__(self, max_speed: float, max_turn_rate: float,
                 track_limit: float = TRACK_LIMIT, margin: float = MARGIN):
        self.v_lim = max_speed * (1.0 + margin)
        self.w_lim = max_turn_rate * (1.0 + margin)
        self.track_limit = track_limit

    def check(self, own, ref) -> str | None:
        """None inside the envelope, else why not (one short line)."""
        if not (abs(own.v) <= self.v_lim):          # NaN fails too
            return f"envelope: speed {own.v:.2f} m/s beyond {self.v_lim:.2f}"
        if not (abs(own.w) <= self.w_lim):
            return f"envelope: turn rate {own.w:.2f} rad/s beyond {self.w_lim:.2f}"
        e = math.hypot(ref.x - own.x, ref.y - own.y)
        if not (e <= self.track_limit):
            return f"envelope: {e:.2f} m from its reference (limit {self.track_limit:.2f})"
        return None
