"""Hold guard: every torque command is safe for as long as the axes may hold it.

An axis applies the last torque it received until the next one comes or its watchdog
expires ([plant] watchdog_timeout), and only then brakes.  A robot process that stops
commanding for any reason (starved of CPU, frozen, its frames lost) therefore leaves its
last command in force for up to that timeout.  At the Table 1 parameters one wheel's
full torque is 8 m/s^2 of forward acceleration (both: 16.7 m/s^2), so a 0.1 s hold of a
large command adds more than 1 m/s: the envelope monitor (formation.core.envelope) that
would catch it runs in the very loop that is not running.

So the output stage of the sliding-mode controller (eq. 55) bounds the accelerations it
asks for, not only the torques: (v', w') is clipped so that held for ``horizon`` s (the
watchdog timeout plus one control period, the age of the speed it starts from) the
robot stays inside ``(v_lim, w_lim)``::

    (-v_lim - v) / H  <=  gain * v'  <=  (v_lim - v) / H        (the same for w)

with ``gain`` = 1 + ``model_margin``, room for a true robot that accelerates faster than
the nominal model (eq. 37) says.  By default it is small: the controller trusts its nominal
model here as everywhere (a heavier true robot only makes the guard stricter), and the
margin keeps a held command strictly inside the limits.  The limits are the role's envelope limits plus half the
envelope's margin, so a robot inside them is never halted by its own guard, and the
guard binds only near a limit or on a demand that a held command would turn into a
runaway.  After the per-wheel torque clip (which can move (v', w') back out of the
bounds) a torque pair outside them is scaled toward zero, which is inside them whenever
the robot is within its limits.
"""
from __future__ import annotations

MODEL_MARGIN = 0.05      # share the true robot may accelerate faster than nominal


class HoldGuard:
    def __init__(self, params, v_lim: float, w_lim: float, horizon: float,
                 model_margin: float = MODEL_MARGIN):
        m, inertia, big_r, r = (params.mass, params.inertia, params.half_wheelbase,
                                params.wheel_radius)
        self.v_lim, self.w_lim = float(v_lim), float(w_lim)
        self.horizon = float(horizon)
        self._inv = 1.0 / ((1.0 + model_margin) * self.horizon)   # 1 / (gain H)
        self._ev = 1.0 / (m * r)                        # v' per N m of tau_r + tau_l (eq. 37)
        self._ew = big_r / (inertia * r)                # w' per N m of tau_r - tau_l

    def bounds(self, v: float, w: float) -> tuple[float, float, float, float]:
        """(v' low, v' high, w' low, w' high) that a command held for the horizon keeps."""
        k = self._inv
        return ((-self.v_lim - v) * k, (self.v_lim - v) * k,
                (-self.w_lim - w) * k, (self.w_lim - w) * k)

    def clip(self, a1: float, a2: float, v: float, w: float) -> tuple[float, float, bool]:
        """(v', w') clipped to the bounds, and whether that changed them."""
        lo1, hi1, lo2, hi2 = self.bounds(v, w)
        c1 = hi1 if a1 > hi1 else (lo1 if a1 < lo1 else a1)
        c2 = hi2 if a2 > hi2 else (lo2 if a2 < lo2 else a2)
        return c1, c2, (c1 != a1 or c2 != a2)

    def fit(self, tau_r: float, tau_l: float, v: float, w: float) -> tuple[float, float]:
        """Torques (already within the wheel limit) scaled toward zero until their
        accelerations are within the bounds; unchanged when they already are."""
        a1 = self._ev * (tau_r + tau_l)
        a2 = self._ew * (tau_r - tau_l)
        lo1, hi1, lo2, hi2 = self.bounds(v, w)
        s = 1.0
        for a, lo, hi in ((a1, lo1, hi1), (a2, lo2, hi2)):
            if a > hi and hi >= 0.0:
                s = min(s, hi / a)
            elif a < lo and lo <= 0.0:
                s = min(s, lo / a)
        if s < 1.0:
            return tau_r * s, tau_l * s
        return tau_r, tau_l
