"""A robot's own state at its tick from its wheel encoders and localisation fixes.

:class:`OwnEstimate` runs the robot's :class:`formation.core.pose_filter.PoseFilter`:
odometry from the encoder positions (exact wheel travel since the last sample), then the
localisation fix of the same sensor burst.  A burst that is older than the tick (``age``
ticks, from the fix's alive counter) is extrapolated to the tick at its (v, w), and so
is the estimate when no burst came.  Without encoder samples for two ticks or more, (v, w)
come from :class:`formation.core.safe_stop.VelocityPredictor` (the torques commanded
since the last one).

Wheel travel beyond ENCODER_JUMP between two bursts is not motion but restarted counts
(a rebooted axis, e.g. a restarted plant): the odometry is re-based there and the fixes
place the robot.

Pure: numbers in, numbers out (tests/stack/test_tick_parts.py).
"""
from __future__ import annotations

from .agent import State
from .dynamics import body_velocity
from .safe_stop import VelocityPredictor

ENCODER_JUMP = 0.5          # m or rad of wheel travel between two bursts: not motion, a reset


class OwnEstimate:
    def __init__(self, pose_filter, params, rate_hz: float, counters: dict | None = None):
        self.filter = pose_filter
        self.params = params
        self.T = 1.0 / rate_hz
        self.vel_pred = VelocityPredictor(params, rate_hz)
        self.counters = counters if counters is not None else {}
        for name in ("stale_fix_ticks", "stale_encoder_ticks", "old_bursts"):
            self.counters.setdefault(name, 0)
        self.enc_base: tuple[float, float] | None = None
        self.enc_t: float | None = None     # tick time of the newest encoder sample used
        self.sample_t: float | None = None  # tick time the newest burst refers to

    def estimate(self, t: float, wheels=None, fix=None, age: int = 0, new: bool = False) -> State:
        """Own state at tick time t.  ``new``: a burst came since the last call, with
        ``wheels`` = (angle_right, angle_left, speed_right, speed_left) in rad, rad/s (None:
        no encoder estimates in it), ``fix`` = (x, y, theta) or None, ``age`` ticks old."""
        f = self.filter
        if new:
            if age:
                self.counters["old_bursts"] += 1
            if wheels is not None:
                self._odometry(t, *wheels)
            else:
                self.counters["stale_encoder_ticks"] += 1
            if fix is not None:
                f.correct(*fix)
            self.sample_t = t - age * self.T
        else:
            self.counters["stale_fix_ticks"] += 1
        lag = t - self.sample_t if self.sample_t is not None else 0.0
        if self.vel_pred.stale >= 2 and lag > 0.0:
            # no encoders for a while (feedback silent, the robot braking): the mean of the
            # last measured and the torque-predicted (v, w), exact for a constant
            # deceleration; at the last measured speed the pose ran on and snapped back
            # when the fixes returned
            v_p, w_p = self.vel_pred.at(t)
            x, y, th = f.extrapolated(lag, 0.5 * (f.v + v_p), 0.5 * (f.w + w_p))
        else:
            x, y, th = f.extrapolated(lag)
        return State(x, y, th, f.v, f.w)

    def _odometry(self, t: float, pr: float, pl: float, wr: float, wl: float) -> None:
        f = self.filter
        v, w = body_velocity(wr, wl, self.params)
        if self.enc_base is not None:
            ds, dth = body_velocity(pr - self.enc_base[0], pl - self.enc_base[1], self.params)
            if abs(ds) > ENCODER_JUMP or abs(dth) > ENCODER_JUMP:
                self.counters["encoder_jumps"] = self.counters.get("encoder_jumps", 0) + 1
                f.v, f.w = v, w
            else:
                f.advance(ds, dth, v, w)
        else:
            f.v, f.w = v, w
        self.enc_base = (pr, pl)
        self.enc_t = t

    def velocities(self, t: float, own: State) -> State:
        """The tick's (v, w): the encoders' when this tick measured them (recorded for the
        predictor), else the torque-driven prediction once they have been missing for two
        ticks."""
        if self.enc_t == t:
            self.vel_pred.measured(own.v, own.w, self.sample_t)
        elif self.vel_pred.stale >= 2:
            v_p, w_p = self.vel_pred.at(t)
            own = own._replace(v=v_p, w=w_p)
        return own

    def commanded(self, tau_right: float, tau_left: float, t: float) -> None:
        """The torques sent at tick time t (they drive the prediction until the next)."""
        self.vel_pred.commanded(tau_right, tau_left, t)

    def fresh(self, t: float) -> bool:
        """This tick measured the encoders."""
        return self.enc_t == t
