"""What the robot process builds around the core's estimators from what reaches it.

* :func:`quantised_filter`: the core's PoseFilter (formation.core.pose_filter) set for
  the Pose frame's resolution, read from the DBC, and the localisation noise.
* :func:`wheel_sample`: one burst's encoder estimates (axis turns) as wheel angles and
  speeds for the core's odometry (formation.core.odometry).
* :func:`neighbour_positions`, :class:`NeighbourTable`: the other robots for the safety
  filter, each stream through the core's PoseGate.
"""
from __future__ import annotations

import math
import threading

from formation.core.agent import State
from formation.core.leader_estimate import ACCEPTED, PoseGate, PoseLimits, predict_xy
from formation.core.pose_filter import PoseFilter
from protocol.can_codec import axis_to_wheel
from protocol.e2e import counter_age

TWO_PI = 2.0 * math.pi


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


def wheel_sample(right, left) -> tuple[float, float, float, float]:
    """(right, left) axes' (pos turns, vel turns/s) -> wheel angles (rad) and speeds (rad/s):
    (angle_right, angle_left, speed_right, speed_left)."""
    return (axis_to_wheel("right", right[0]) * TWO_PI, axis_to_wheel("left", left[0]) * TWO_PI,
            axis_to_wheel("right", right[1]) * TWO_PI, axis_to_wheel("left", left[1]) * TWO_PI)


NEIGHBOUR_HORIZON = 1.0     # clock s: the Zenoh lease; older poses are not predicted further


def neighbour_positions(poses, now: float, horizon: float = NEIGHBOUR_HORIZON) -> list:
    """[(x, y), ...] of the other robots at clock time ``now`` for the safety filter (the
    core takes pairs as it takes a (K, 2) array, and iterates them as pairs anyway):
    each robot's newest pose predicted along its unicycle arc at the pose's (v, w) over
    its age (at most ``horizon``).  A robot whose process froze or died coasts on at
    those (v, w) (its axes apply no torque once their watchdog trips), so its last pose,
    held still, would put it where it no longer is."""
    pts = []
    for p in poses:
        dt = min(max(now - p.stamp, 0.0), horizon)
        pts.append(predict_xy(p.x, p.y, p.theta, p.v, p.w, dt) if dt > 0.0 else (p.x, p.y))
    return pts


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


def estimate_own(own, sample, t: float, tick_index: int | None = None) -> State:
    """The estimator step: ``own`` (formation.core.odometry.OwnEstimate) at tick time t
    with the sensor burst committed since the last tick (``sample`` from
    agents.feedback.Feedback.take, None if none came).  With ``tick_index`` (this tick's
    index on the clock grid) the fix's alive counter tells how many ticks old the burst
    is (negative: this tick runs late and already sees the next tick's burst)."""
    if sample is None:
        return own.estimate(t)
    right, left, fix, counter = sample
    age = 0
    if counter is not None and tick_index is not None and own.filter.initialised:
        age = counter_age(counter, tick_index)
    wheels = wheel_sample(right, left) if right is not None else None
    return own.estimate(t, wheels, fix, age, new=True)
