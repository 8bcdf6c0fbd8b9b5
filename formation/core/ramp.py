"""Reference ramps: a speed moved toward its target with bounded acceleration and jerk.

Both planners (formation.core.planner, formation.core.slot) integrate their reference's
forward speed and turn rate toward a desired value every tick.  With only an acceleration
bound, a desired value that swings from one tick to the next (a cap that depends on the
speed it caps, a follower's slot velocity taken from its leader's measured motion, which
carries the leader's own torque ripple) turns into a reference acceleration of +a_max and
-a_max on alternate ticks.  The sliding-mode controller differentiates the reference
(eq. 42) and its boundary layer amplifies the step in e_c, so the wheels then bang between
their torque limits at half the control rate.

So the acceleration itself is rate-limited (``jerk``) on its way away from zero, toward
the target on the time-optimal profile that arrives without overshoot (a^2 / 2 jerk +
a dt / 2 = |e|; the speed never passes its target, so a reference stopping at 0 never
reverses).  Back toward zero it may move at once: a turn whose target fell away stops
accelerating on that tick (rate-limited both ways, the turn lags a target that moves
faster than it can follow, and down a chain of followers the lags add up).  With
``brake_now`` (the forward speed) any fall is at once: a stop or a barrier condition
gets its braking on the tick it asks, as without the ramp, and only rising acceleration
is rate-limited.  A target swinging every tick then moves the acceleration by at most
2 jerk dt (brake_now: it stays on the braking side, rising jerk dt at a time).
"""
from __future__ import annotations

import math

JERK = 10.0              # m/s^3, forward reference jerk (0.1 s from rest to 1 m/s^2)
ANGULAR_JERK = 40.0      # rad/s^3, turn-rate reference jerk (0.05 s to 2 rad/s^2)


def ramp(x: float, a: float, target: float, a_max: float, jerk: float, dt: float,
         brake_now: bool = False) -> tuple[float, float]:
    """One tick of the ramp: (x, a) after dt, x moved toward ``target``."""
    if dt <= 0.0:
        return x, a
    e = target - x
    # the largest acceleration whose ramp down at ``jerk``, tick by tick, still ends
    # within |e| (a^2 / 2 jerk + a dt / 2 <= |e|), and no more than closes e in one tick
    half = 0.5 * dt
    reach = min(a_max, jerk * (math.sqrt(half * half + 2.0 * abs(e) / jerk) - half), abs(e) / dt)
    a_des = reach if e >= 0.0 else -reach
    step = jerk * dt
    if brake_now:                    # rising: at most step; falling (braking): at once
        a = min(a + step, a_des)
    else:                            # toward zero: at once; away from it: at most step
        a = min(max(a, 0.0) + step, max(min(a, 0.0) - step, a_des))
    moved = x + a * dt
    if (target - moved) * e <= 0.0:  # at or past the target (the profile's discrete lag, at
        return target, e / dt        # most jerk dt^2 / 8): stop on it, never beyond
    return moved, a
