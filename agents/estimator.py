"""Own-state estimate of a robot from what reaches it over CAN.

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
import threading

import numpy as np

from formation.core.agent import State
from formation.core.angles import wrap
from formation.core.leader_estimate import ACCEPTED, PoseGate, PoseLimits, predict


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


def quantised_filter(pose_noise: float, alpha_noisy: float = 0.02) -> PoseFilter:
    """The robot's filter for the Pose frame's resolution (from the DBC) and the
    localisation noise: set-membership (gain 1 beyond half a step) without noise, the
    complementary gain beyond the band with noise."""
    from protocol.can_codec import DB
    m = DB.get_message_by_name("Pose")
    q_xy = m.get_signal_by_name("X").scale
    q_th = m.get_signal_by_name("Theta").scale
    alpha = 1.0 if pose_noise == 0.0 else alpha_noisy
    return PoseFilter(alpha, (0.5 * q_xy, 0.5 * q_th))


NEIGHBOUR_HORIZON = 1.0     # clock s: the Zenoh lease; older poses are not predicted further


def neighbour_positions(poses, now: float, horizon: float = NEIGHBOUR_HORIZON):
    """(n, 2) positions of the other robots at clock time ``now`` for the safety filter:
    each robot's newest pose predicted along its unicycle arc at the pose's (v, w) over
    its age (at most ``horizon``).  A robot whose process froze or died coasts on at
    those (v, w) (its axes apply no torque once their watchdog trips), so its last pose,
    held still, would put it where it no longer is."""
    out = np.zeros((len(poses), 2))
    for i, p in enumerate(poses):
        q = predict(State(p.x, p.y, p.theta, p.v, p.w), min(max(now - p.stamp, 0.0), horizon))
        out[i] = q.x, q.y
    return out


class NeighbourTable(dict):
    """Robot id -> its newest *plausible* Pose, for the safety filter (neighbour_positions).

    Every robot's stream goes through its own :class:`formation.core.leader_estimate.PoseGate`
    (the leader estimate's checks: the robot's role limits, stamps in clock seconds against
    the receiver's clock, seq within the control rate, the same resync rule), so a forged
    pose of any robot cannot teleport it here (issue 13).  ``offer`` runs on the Zenoh
    callback threads; the loop reads the dict."""

    def __init__(self, scn=None):
        super().__init__()
        self.scn = scn
        self.gates: dict[int, PoseGate] = {}
        self.resyncs = 0
        self.lock = threading.Lock()

    def gate(self, robot_id: int) -> PoseGate:
        g = self.gates.get(robot_id)
        if g is None:
            limits = PoseLimits.for_robot(self.scn, robot_id) if self.scn is not None else None
            g = self.gates[robot_id] = PoseGate(limits)
        return g

    def offer(self, pose, now: float, rejects=None) -> bool:
        """One pose received at clock time ``now``; True if it is now the robot's entry.
        A rejected one is counted and logged once per kind through ``rejects``
        (agents.faults.Rejects, ``rej_neighbour_pose_<kind>``)."""
        with self.lock:
            g = self.gate(pose.robot_id)
            kind = g.offer(pose.seq, pose.stamp, State(*pose.state), now)
            if kind in ACCEPTED:
                self[pose.robot_id] = pose
                if kind == "resync":
                    self.resyncs += 1
            detail = g.detail
        if kind == "resync" and rejects is not None:
            rejects.event("neighbour_pose", "resync", f"robot {pose.robot_id}: {detail}")
        elif kind not in ACCEPTED and rejects is not None:
            rejects.reject("neighbour_pose", kind, f"robot {pose.robot_id}: {detail}")
        return kind in ACCEPTED
