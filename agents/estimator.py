"""Own-state estimate of a robot from what reaches it over CAN.

v, w come from the two wheel encoder estimates (body_velocity of the wheel speeds);
x, y, theta from a complementary filter: wheel odometry propagates the pose every tick
(midpoint rule on the mean of the previous and current v, w) and each fresh localisation
fix pulls it back with gain ``alpha``.  The pose frame is quantised (1 mm, 0.022 deg);
odometry is float32-exact, so the filter removes most of the quantisation (and of
[plant] pose_noise) without drifting.  ``alpha = 1`` uses the raw fix.
"""
from __future__ import annotations

import math


def wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class PoseFilter:
    def __init__(self, alpha: float = 0.1):
        if not 0.0 < alpha <= 1.0:
            raise ValueError("alpha must be in (0, 1]")
        self.alpha = alpha
        self.x = self.y = self.theta = 0.0
        self.v = self.w = 0.0
        self.initialised = False

    def predict(self, v: float, w: float, dt: float) -> None:
        """Odometry step over dt with the new wheel-derived (v, w)."""
        if self.initialised and dt > 0.0:
            vm = 0.5 * (self.v + v)
            wm = 0.5 * (self.w + w)
            thm = self.theta + 0.5 * wm * dt
            self.x += vm * dt * math.cos(thm)
            self.y += vm * dt * math.sin(thm)
            self.theta = wrap(self.theta + wm * dt)
        self.v, self.w = v, w

    def correct(self, x: float, y: float, theta: float) -> None:
        """Blend in one localisation fix."""
        if not self.initialised:
            self.x, self.y, self.theta = x, y, theta
            self.initialised = True
            return
        a = self.alpha
        self.x += a * (x - self.x)
        self.y += a * (y - self.y)
        self.theta = wrap(self.theta + a * wrap(theta - self.theta))
