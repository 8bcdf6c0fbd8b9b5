"""Sliding-mode torque controller with a PI sliding surface (paper eq. 38-44, 48, 55).

    e_c = v_c - v                               (38)
    S   = e_c + beta * integral(e_c)            (40)
    tau = E^-1 [v_c' + beta e_c + k sat(S, eps)]   (55)   (sgn(S) instead of sat: eq. 44)

E^-1 is the nominal one (eq. 48).  Anti-windup by conditional integration: on a tick
where a wheel torque saturates, or the hold guard (formation.core.hold_guard) bounds the
accelerations, the integral of e_c is frozen.

Skipped ticks.  Each torque is held until the next tick, so inside the boundary layer one
tick corrects e_c by about dt (beta + k / eps): 1.05 of it at 100 Hz with the default
gains, stable only while below 2.  A robot that misses ticks (an overrun skips deadlines)
holds each torque for 2T, 3T..., which overshoots and swings.  So for dt > 1.25
``nominal_dt`` the feedback part (beta e_c + k sat) is scaled by nominal_dt / dt, the same
correction per tick as at the nominal rate (README, "Choices where the paper is silent",
and ``python -m benchmarks.skipped_ticks`` for the figures).  At the nominal rate nothing
changes.

The hold that matters is the *next* one, which is unknown; the scaling uses the longest
recent gap (``slow``: the gap of this tick, or the previous ``slow`` decaying toward the
period by SLOW_DECAY a tick, ~0.2 s), so a loop that misses ticks at random is damped
for the long holds it keeps meeting, not only after them.
"""
from __future__ import annotations

from .dynamics import input_matrix_inverse
from .params import RobotParams

SLOW_DECAY = 0.9         # per tick: how fast the remembered longest gap returns to T


def sat(s: float, eps: float) -> float:
    """sat(s, eps) of eq. (55): s/eps inside the boundary layer, sign(s) outside."""
    if s >= eps:
        return 1.0
    if s <= -eps:
        return -1.0
    return s / eps


def sgn(s: float, eps: float = 0.0) -> float:
    return 1.0 if s > 0 else (-1.0 if s < 0 else 0.0)


class SlidingModeController:
    def __init__(self, params: RobotParams, beta: float, k_v: float, k_w: float,
                 epsilon: float, switching: str = "sat", anti_windup: bool = True,
                 nominal_dt: float | None = None, guard=None):
        self.guard = guard                          # formation.core.hold_guard, or None
        self.Einv = input_matrix_inverse(params).tolist()
        (self._m11, self._m12), (self._m21, self._m22) = self.Einv
        self.tau_max = params.max_wheel_torque
        self.beta, self.k_v, self.k_w, self.eps = beta, k_v, k_w, epsilon
        self.switch = sat if switching == "sat" else sgn
        self.anti_windup = anti_windup
        self.nominal_dt = nominal_dt
        self.reset()

    def reset(self) -> None:
        self.int_v = 0.0
        self.int_w = 0.0
        self.prev_vc: tuple[float, float] | None = None
        self.slow = self.nominal_dt or 0.0        # longest recent gap (see the docstring)

    def step(self, v_c: float, w_c: float, v: float, w: float, dt: float,
             late: float | None = None):
        """One control tick: returns (tau_right, tau_left, s1, s2).  ``late``: the time
        since the previous tick when it differs from ``dt`` (a tick after a resume
        integrates one period but follows a gap): it sets the skipped-tick scaling."""
        if self.prev_vc is None or dt <= 0.0:
            dv_c = dw_c = 0.0                       # v_c' by backward difference (eq. 42)
        else:
            dv_c = (v_c - self.prev_vc[0]) / dt
            dw_c = (w_c - self.prev_vc[1]) / dt
        self.prev_vc = (v_c, w_c)
        e1, e2 = v_c - v, w_c - w                   # (38)
        iv, iw = self.int_v + e1 * dt, self.int_w + e2 * dt
        b, eps, switch = self.beta, self.eps, self.switch
        s1, s2 = e1 + b * iv, e2 + b * iw           # (40)
        T0 = self.nominal_dt
        gap = dt if late is None else late
        if T0 is not None:
            gap = self.slow = max(gap, T0 + (self.slow - T0) * SLOW_DECAY)
        if T0 is not None and gap > 1.25 * T0:      # ticks were skipped (see above)
            f = T0 / gap
            a1 = dv_c + f * (b * e1 + self.k_v * switch(s1, eps))
            a2 = dw_c + f * (b * e2 + self.k_w * switch(s2, eps))
        else:
            a1 = dv_c + b * e1 + self.k_v * switch(s1, eps)
            a2 = dw_c + b * e2 + self.k_w * switch(s2, eps)
        guard = self.guard
        held = False
        if guard is not None:
            a1, a2, held = guard.clip(a1, a2, v, w)
        tau_r = self._m11 * a1 + self._m12 * a2     # (55)
        tau_l = self._m21 * a1 + self._m22 * a2
        lim = self.tau_max
        saturated = held or abs(tau_r) > lim or abs(tau_l) > lim
        if not (saturated and self.anti_windup):
            self.int_v, self.int_w = iv, iw
        tau_r = min(lim, max(-lim, tau_r))
        tau_l = min(lim, max(-lim, tau_l))
        if guard is not None:
            tau_r, tau_l = guard.fit(tau_r, tau_l, v, w)
        return tau_r, tau_l, s1, s2
