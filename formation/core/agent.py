"""Agent: one robot's whole control core, free of I/O.

leader:   LeaderPlanner (APF + vortex)  -> reference
follower: FollowerPlanner (l-psi slot + safety filter) -> reference
both:     Kanayama (eq. 17-20) -> v_c;  SlidingModeController (eq. 38-44, 55) -> wheel torques

The simulator and the robot process call the same ``Agent.step``; only what feeds it
(true state in lock-step, or CAN feedback and Zenoh samples) differs.
"""
from __future__ import annotations

import math
from typing import NamedTuple

from .kanayama import kanayama, tracking_error
from .params import RobotParams
from .planner import LeaderPlanner
from .sliding_mode import SlidingModeController
from .slot import FollowerPlanner

REST_SPEED = 0.02        # m/s and rad/s below which a robot counts as at rest
SLOT_TOLERANCE = 0.1     # m, a follower this close to its slot (and at rest) is done


class State(NamedTuple):
    x: float
    y: float
    theta: float
    v: float = 0.0
    w: float = 0.0


class Command(NamedTuple):
    tau_right: float
    tau_left: float
    ref: State
    s1: float
    s2: float
    done: bool


def formation_offsets(scn, robot_id: int) -> list[tuple[float, float]]:
    """Slot offsets of every robot that follows ``robot_id`` (directly or down a chain),
    in its frame, with the formation at rest (each follower heading like its leader)."""
    out: list[tuple[float, float]] = []

    def walk(rid: int, ox: float, oy: float) -> None:
        for r in scn.robots:
            if r.role == "follower" and r.leader == rid:
                x = ox + r.separation * math.cos(r.bearing)
                y = oy + r.separation * math.sin(r.bearing)
                out.append((x, y))
                walk(r.id, x, y)

    walk(robot_id, 0.0, 0.0)
    return out


class Agent:
    def __init__(self, spec, params: RobotParams, control: dict, planner_cfg: dict,
                 follower_cfg: dict, leader_clearance: float = 0.0,
                 leader_reach: float = 0.0):
        self.id = spec.id
        self.role = spec.role
        self.params = params
        self.control = control
        if spec.role == "leader":
            self.planner = LeaderPlanner(spec.start, spec.goal, planner_cfg,
                                         clearance=params.body_radius + leader_clearance,
                                         reach=leader_reach,
                                         follower_speed=follower_cfg["max_speed"],
                                         follower_accel=follower_cfg["max_accel"],
                                         body=params.body_radius,
                                         robot_margin=follower_cfg["safety_margin"])
            self.goal_tolerance = planner_cfg["goal_tolerance"]
        else:
            self.planner = FollowerPlanner(spec.start, spec.separation, spec.bearing,
                                           follower_cfg, params.body_radius,
                                           params.castor_offset, reach=leader_reach)
        self.gains = (control["k1"], control["k2"], control["k3"])     # Kanayama, eq. (20)
        self.smc = SlidingModeController(params, control["beta"], control["k_v"],
                                         control["k_w"], control["epsilon"],
                                         control["switching"], control["anti_windup"],
                                         nominal_dt=1.0 / control["rate_hz"])
        self.last_t: float | None = None

    @classmethod
    def from_scenario(cls, scn, robot_id: int) -> "Agent":
        spec = scn.robot_by_id(robot_id)
        # a leader keeps room for its formation (the lateral reach of every slot below it)
        # and turns no faster than the farthest of those slots can be followed
        offsets = formation_offsets(scn, spec.id)
        lateral = max((abs(dy) for _, dy in offsets), default=0.0)
        reach = max((math.hypot(dx, dy) for dx, dy in offsets), default=0.0)
        return cls(spec, RobotParams.nominal(scn), scn.control, scn.planner, scn.follower,
                   leader_clearance=lateral if spec.role == "leader" else 0.0,
                   leader_reach=reach)

    def step(self, t: float, own: State, leader: State | None = None,
             obstacles=None, neighbours=None) -> Command:
        """One control tick at time t.  A follower given ``leader=None`` (lost or stale)
        brings its reference to a controlled stop and rejoins once a leader is given."""
        dt = 0.0 if self.last_t is None else max(0.0, t - self.last_t)
        self.last_t = t
        x, y, th, v, w = own
        planner = self.planner
        if self.role == "leader":
            xr, yr, thr, vr, wr = planner.step(obstacles, dt, neighbours)
            done = (planner.arrived and abs(v) < REST_SPEED and abs(w) < REST_SPEED
                    and math.hypot(x - planner.gx, y - planner.gy) <= self.goal_tolerance)
        else:
            if leader is None:            # no usable leader pose: controlled stop
                xr, yr, thr, vr, wr = planner.hold(dt)
                done = False
            else:
                xr, yr, thr, vr, wr = planner.step(leader, obstacles, neighbours, dt)
                sx, sy = planner.slot_xy
                done = (abs(v) < REST_SPEED and abs(w) < REST_SPEED
                        and abs(leader.v) < REST_SPEED
                        and math.hypot(x - sx, y - sy) <= SLOT_TOLERANCE)
        k1, k2, k3 = self.gains
        e1, e2, e3 = tracking_error(xr, yr, thr, x, y, th)                 # (17)
        v_c, w_c = kanayama(e1, e2, e3, vr, wr, k1, k2, k3)                # (20)
        tau_r, tau_l, s1, s2 = self.smc.step(v_c, w_c, v, w, dt)          # (55)
        return Command(tau_r, tau_l, State(xr, yr, thr, vr, wr), s1, s2, done)
