"""The robot's pose filter: wheel odometry corrected by localisation fixes.

v, w come from the two wheel encoder estimates (body_velocity of the wheel speeds);
x, y, theta from a complementary filter: wheel odometry propagates the pose from the
encoder *positions* (exact wheel travel since the last sample, midpoint heading; or, by
``predict``, from v, w over dt) and each fresh localisation fix corrects it.

The pose frame is quantised (1 mm, 0.022 deg): a fix says "the pose is within half a
step of z", a deterministic error that does not average out when the robot moves along
one axis (x hardly changes while it drives along y).  So the correction is
set-membership: only the part of the innovation beyond half a quantisation step
(``deadband``) is used, fully (``gain`` 1) when the fixes are noise-free, or with the
complementary gain ``alpha`` when the localisation is noisy ([plant] pose_noise > 0).
Odometry carries the estimate inside the band.  ``deadband = 0`` gives the plain
complementary filter; ``alpha = 1, deadband = 0`` uses the raw fix.
"""
from __future__ import annotations

import math

from .angles import wrap


def _dead(e: float, band: float) -> float:
    if e > band:
        return e - band
    if e < -band:
        return e + band
    return 0.0


class PoseFilter:
    def __init__(self, alpha: float = 0.1, deadband: tuple[float, float] = (0.0, 0.0)):
        if not 0.0 < alpha <= 1.0:
            raise ValueError("alpha must be in (0, 1]")
        self.alpha = alpha
        self.band_xy, self.band_theta = deadband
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

    def advance(self, ds: float, dtheta: float, v: float, w: float) -> None:
        """Odometry step from wheel travel: ds (m) and dtheta (rad) since the last step
        (exact distances from the encoder positions; midpoint heading)."""
        if self.initialised:
            thm = self.theta + 0.5 * dtheta
            self.x += ds * math.cos(thm)
            self.y += ds * math.sin(thm)
            self.theta = wrap(self.theta + dtheta)
        self.v, self.w = v, w

    def extrapolated(self, dt: float, v: float | None = None,
                     w: float | None = None) -> tuple[float, float, float]:
        """The pose dt s ahead (dt < 0: back) at the current v, w (or the given mean
        ones), for a sample older (or newer) than the tick."""
        if dt == 0.0:
            return self.x, self.y, self.theta
        v = self.v if v is None else v
        w = self.w if w is None else w
        thm = self.theta + 0.5 * w * dt
        return (self.x + v * dt * math.cos(thm), self.y + v * dt * math.sin(thm),
                wrap(self.theta + w * dt))

    def correct(self, x: float, y: float, theta: float) -> None:
        """Blend in one localisation fix."""
        if not self.initialised:
            self.x, self.y, self.theta = x, y, theta
            self.initialised = True
            return
        a, b = self.alpha, self.band_xy
        self.x += a * _dead(x - self.x, b)
        self.y += a * _dead(y - self.y, b)
        self.theta = wrap(self.theta + a * _dead(wrap(theta - self.theta), self.band_theta))
