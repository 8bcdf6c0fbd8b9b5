"""Controlled stop on the nominal model, and (v, w) predicted from commanded torques.

:class:`SafeStop` brakes (v, w) to zero at STOP_DECEL / STOP_ALPHA with the inverse of
eq. (37) (zero torque is *not* a stop: the plant has no friction).  Used wherever a robot
must come to rest without a usable reference: its own feedback gone or failing E2E, a
halt by the envelope monitor, an overloaded loop.  With encoder estimates it brakes on
the measured (v, w); without them on the model's prediction of the torques it commands.

:class:`VelocityPredictor`: (v, w) from the encoders when they report, otherwise from
the nominal model driven by the torques commanded since (a held-constant (v, w) is wrong
the moment the torque is not zero).
"""
from __future__ import annotations

import math

from .dynamics import input_matrix, input_matrix_inverse

STOP_DECEL = 1.0          # m/s^2 of the safe stop
STOP_ALPHA = 2.0          # rad/s^2
REST = 0.005              # m/s, rad/s: below this the safe stop reports rest


class SafeStop:
    """Wheel torques that bring (v, w) to zero at STOP_DECEL / STOP_ALPHA."""

    def __init__(self, params, rate_hz: float):
        self.E = input_matrix(params).tolist()
        self.Einv = input_matrix_inverse(params).tolist()
        self.lim = params.max_wheel_torque
        self.T = 1.0 / rate_hz
        self.v = self.w = 0.0
        self.active = False

    def start(self, v: float, w: float) -> None:
        self.v, self.w, self.active = float(v), float(w), True

    def step(self, v: float | None = None, w: float | None = None,
             hold: float | None = None) -> tuple[float, float, bool]:
        """One tick: (tau_right, tau_left, at_rest).  Pass the measured (v, w) when the
        encoders still report; without them the model's prediction is used.  ``hold``:
        how long these torques will act if longer than a period (a loop that skips
        ticks), so the last braking step does not overshoot rest."""
        if v is not None:
            self.v, self.w = float(v), float(w)
        T = self.T if hold is None else max(self.T, hold)
        # below the deceleration limit the braking is proportional (deadbeat on the
        # nominal model): no torque step at rest, and no residual drift on frictionless
        # wheels, as a zero torque below a rest band would leave
        a_v = -math.copysign(min(abs(self.v) / T, STOP_DECEL), self.v)
        a_w = -math.copysign(min(abs(self.w) / T, STOP_ALPHA), self.w)
        (m11, m12), (m21, m22) = self.Einv
        tr = max(-self.lim, min(self.lim, m11 * a_v + m12 * a_w))
        tl = max(-self.lim, min(self.lim, m21 * a_v + m22 * a_w))
        # what the nominal model says these torques do over one tick
        (e11, e12), (e21, e22) = self.E
        self.v += (e11 * tr + e12 * tl) * T
        self.w += (e21 * tr + e22 * tl) * T
        return tr, tl, abs(self.v) < REST and abs(self.w) < REST


class VelocityPredictor:
    """(v, w) of the robot from its encoders when they report, otherwise from the nominal
    model driven by the torques it commanded.  The torque sent at time t acts until the
    next command (across skipped ticks too)."""

    def __init__(self, params, rate_hz: float):
        self.E = input_matrix(params)
        self.lim = params.max_wheel_torque
        self.v = self.w = 0.0
        self.t: float | None = None       # time (v, w) refer to
        self.a = (0.0, 0.0)               # (v', w') of the torque in force
        self.stale = 0                    # commands since the last measurement

    def measured(self, v: float, w: float, t: float) -> None:
        self.v, self.w, self.t, self.stale = float(v), float(w), float(t), 0

    def at(self, t: float) -> tuple[float, float]:
        dt = 0.0 if self.t is None else max(0.0, t - self.t)
        return self.v + self.a[0] * dt, self.w + self.a[1] * dt

    def commanded(self, tau_right: float, tau_left: float, t: float) -> None:
        self.v, self.w = self.at(t)
        self.t = float(t)
        tr = max(-self.lim, min(self.lim, tau_right))
        tl = max(-self.lim, min(self.lim, tau_left))
        self.a = (self.E[0, 0] * tr + self.E[0, 1] * tl, self.E[1, 0] * tr + self.E[1, 1] * tl)
        self.stale += 1
