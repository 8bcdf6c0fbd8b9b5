"""Agent: one robot's whole control core, free of I/O.

leader:   LeaderPlanner (APF + vortex)  -> reference
follower: FollowerPlanner (l-psi slot + safety filter) -> reference
both:     Kanayama (eq. 17-20) -> v_c;  SlidingModeController (eq. 38-44, 55) -> wheel torques,
          each safe to hold until the axes' watchdog expires (formation.core.hold_guard)

The simulator and the robot process call the same ``Agent.step``; only what feeds it
(true state in lock-step, or CAN feedback and Zenoh samples) differs.

Resume after a gap.  A step more than RESUME_TICKS periods after the previous one (the
process was frozen, the host stalled, the loop skipped many deadlines) is a restart: what
integrated across the gap is no longer about the present (the reference ran on while the
robot coasted or braked, the PI surface of eq. (40) summed an error over the whole gap),
so the reference restarts from the robot's own state and the sliding-mode controller
from rest, and the step runs with one nominal period.  The robot then rejoins its slot
or its path from where it stands.

Halt.  The envelope monitor (formation.core.envelope) and the overload monitor
(formation.core.overload: sustained missed ticks) check every step; on a trip the agent
brakes to rest (formation.core.safe_stop) for the rest of the run, and ``halted`` says
why.  ``halt(reason, own)`` does the same on a caller's request.
"""
from __future__ import annotations

import math
from typing import NamedTuple

from .envelope import Envelope, role_limits
from .guide import NavigationField
from .hold_guard import HoldGuard
from .kanayama import kanayama, tracking_error
from .overload import OverloadMonitor
from .params import RobotParams
from .planner import WAIT_FROM, LeaderPlanner
from .safe_stop import SafeStop
from .sliding_mode import SlidingModeController
from .slot import (COLUMN_SPACING, FollowerPlanner, Trail, column_distances, segment_gap,
                   slot_point)
from .world import obstacle_rows

REST_SPEED = 0.02        # m/s and rad/s below which a robot counts as at rest
SLOT_TOLERANCE = 0.1     # m, a follower this close to its slot (and at rest) is done
RESUME_TICKS = 5         # a step this many periods late restarts reference and surface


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


PLAN = object()          # Agent.from_scenario: plan the leader's guide


def leader_guide(scn, spec, lateral: float):
    """The leader's guide over the scenario's static obstacles (formation.core.guide):
    kept ``narrow`` (a column of robots: body + safety margin + 0.1 m) from every disc,
    ``wide`` (the whole formation: body + its lateral reach + margin) where there is room;
    None if no way is open."""
    body, margin = scn.robot["body_radius"], scn.follower["safety_margin"]
    discs = [(o.center[0], o.center[1], o.radius) for o in scn.obstacles
             if o.velocity[0] == 0.0 and o.velocity[1] == 0.0]
    nav = NavigationField(spec.start[:2], spec.goal, discs, narrow=body + margin + 0.1,
                          wide=body + lateral + margin)
    return nav if nav.reachable else None


class Agent:
    def __init__(self, spec, params: RobotParams, control: dict, planner_cfg: dict,
                 follower_cfg: dict, leader_clearance: float = 0.0,
                 leader_reach: float = 0.0, limits: tuple[float, float] | None = None,
                 hold: float | None = None):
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
        self.T = 1.0 / control["rate_hz"]
        if limits is None:
            sec = planner_cfg if spec.role == "leader" else follower_cfg
            limits = (sec["max_speed"], sec["max_turn_rate"])
        self.envelope = Envelope(*limits)
        guard = None
        if hold is not None:        # the axes hold a command up to their watchdog timeout
            guard = HoldGuard(params, self.envelope.v_lim, self.envelope.w_lim, hold + self.T)
        self.smc = SlidingModeController(params, control["beta"], control["k_v"],
                                         control["k_w"], control["epsilon"],
                                         control["switching"], control["anti_windup"],
                                         nominal_dt=self.T, guard=guard)
        self.last_t: float | None = None
        self.safe_stop = SafeStop(params, control["rate_hz"])
        self.overload = OverloadMonitor(self.T, cap=RESUME_TICKS)
        self.halted: str | None = None     # why the agent brakes to rest for good
        self.resumes = 0                   # steps that restarted after a gap
        self.follower_slots: dict[int, tuple[float, float]] = {}   # id -> (l, psi), direct
        self.castor = params.castor_offset
        self.follower_columns: dict[int, float] = {}  # id -> column distance (contraction)
        self.trail = Trail()               # own positions, for the followers' column places
        self.chain_frame = False           # hand our slot's frame on to our followers (step)
        self.frame_out = None              # that frame, (heading, turn rate), or None

    @classmethod
    def from_scenario(cls, scn, robot_id: int, guide=PLAN) -> "Agent":
        """``guide``: a leader's guide to reuse (a NavigationField, or None for "no way"),
        instead of planning it here: planning takes about 0.2 s, which a robot that
        rebuilds its core inside its control loop (agents.faults.agent_at) cannot spend."""
        spec = scn.robot_by_id(robot_id)
        # a leader keeps room for its formation (the lateral reach of every slot below it)
        # and turns no faster than the farthest of those slots can be followed
        offsets = formation_offsets(scn, spec.id)
        lateral = max((abs(dy) for _, dy in offsets), default=0.0)
        reach = max((math.hypot(dx, dy) for dx, dy in offsets), default=0.0)
        agent = cls(spec, RobotParams.nominal(scn), scn.control, scn.planner, scn.follower,
                    leader_clearance=lateral if spec.role == "leader" else 0.0,
                    leader_reach=reach, limits=role_limits(scn, spec.role),
                    hold=scn.plant["watchdog_timeout"])
        agent.follower_slots = {r.id: (r.separation, r.bearing) for r in scn.robots
                                if r.role == "follower" and r.leader == spec.id}
        if spec.role == "leader":
            agent.planner.set_guide(leader_guide(scn, spec, lateral) if guide is PLAN else guide)
        if scn.obstacles:
            cols = column_distances(scn)
            if spec.role == "follower":
                agent.planner.column = cols[spec.id]
                agent.planner.set_siblings([(r.separation, r.bearing) for r in scn.robots
                                            if r.role == "follower" and r.leader == spec.leader])
            agent.follower_columns = {f: cols[f] for f in agent.follower_slots}
        agent.use_chain_frame(bool(scn.follower.get("chain_frame", True)))
        return agent

    def use_chain_frame(self, on: bool = True) -> None:
        """Every robot of the team at once: a follower hands its slot's frame on to its
        followers (``step``'s ``frame``), so its own heading turns no slot behind it and it
        need not limit its turning for them (FollowerPlanner ``reach``); a leader turns
        on wide arcs in free space (LeaderPlanner ``wide_arcs``)."""
        self.chain_frame = on
        if self.role == "follower":
            if on:
                self.planner.free_turning()
        else:
            self.planner.wide_arcs = on

    def follower_lag(self, own: State, followers) -> float:
        """The largest distance of a direct follower (``followers``: id -> State, only
        the ones heard from and running) from its slot of our pose (eq. 22), or from the
        way between that slot and its column place (a contracted formation,
        formation.core.slot), whichever is nearer; or, nearer than WAIT_FROM to our trail
        between its column place and one place behind the last of our followers', from
        that trail: queued in the column behind another follower that came first, it
        follows, and a leader that stopped for it would hold the whole column in the gap
        (one stopped beside the trail, farther, is still waited for)."""
        lag = 0.0
        queue = max(self.follower_columns.values(), default=0.0) + COLUMN_SPACING
        for rid, f in followers.items():
            ls = self.follower_slots.get(rid)
            if ls is not None and f is not None:
                sx, sy = slot_point(own.x, own.y, own.theta, ls[0], ls[1], self.castor)
                col = self.follower_columns.get(rid)
                if col is None:
                    gap = math.hypot(f.x - sx, f.y - sy)
                else:
                    cx, cy, _ = self.trail.point(own.x, own.y, own.theta, col)
                    gap = segment_gap(sx, sy, cx, cy, f.x, f.y)
                    if gap > WAIT_FROM:            # in the column, behind its place?
                        queued = self.trail.distance_to(own.x, own.y, own.theta, col, queue,
                                                        f.x, f.y)
                        if queued < WAIT_FROM:
                            gap = queued
                lag = max(lag, gap)
        return lag

    def resume(self, own: State) -> None:
        """Restart after a gap: the reference from the robot's own state, the
        sliding-mode controller from rest (see the module docstring)."""
        self.planner.reset_to(own)
        self.smc.reset()
        self.resumes += 1

    def halt(self, reason: str, own: State) -> None:
        """Brake to rest for the rest of the run; ``reason`` is reported."""
        if self.halted is None:
            self.halted = reason
            self.safe_stop.start(own.v, own.w)

    def _halt_step(self, own: State, dt: float) -> Command:
        tr, tl, _ = self.safe_stop.step(own.v, own.w, hold=dt)
        return Command(tr, tl, State(own.x, own.y, own.theta, 0.0, 0.0), 0.0, 0.0, False)

    def _in_a_movers_way(self, x: float, y: float, rows) -> bool:
        """Making way for a mover, or standing where one will pass (at any time): not done,
        so the run does not end with a robot at rest in a mover's way."""
        mw = self.planner.make_way
        return mw.active or (rows is not None and mw.ever_hit(x, y, rows))

    def step(self, t: float, own: State, leader: State | None = None,
             obstacles=None, neighbours=None, followers=None, frame=None) -> Command:
        """One control tick at time t.  A follower given ``leader=None`` (lost or stale)
        brings its reference to a controlled stop and rejoins once a leader is given.  A leader
        given ``followers`` (id -> State of its direct followers that are running) waits for
        one that fell behind its slot (formation.core.planner WAIT_FROM).  ``frame``: the
        (heading, turn rate) our slot's l-psi offset turns with, our leader's ``frame_out``
        (None: the leader's own heading, eq. 22); with ``chain_frame`` the frame we used is
        kept in ``frame_out`` for our own followers, so a chain's slots all turn with its
        root leader (string stability: a follower's own heading swings never reach the
        slots behind it)."""
        dt = 0.0 if self.last_t is None else max(0.0, t - self.last_t)
        self.last_t = t
        if self.halted is None:
            why = self.overload.step(t, dt)
            if why is not None:
                self.halt(why, own)
        if self.halted is not None:
            return self._halt_step(own, dt)
        late = None
        if dt > RESUME_TICKS * self.T:
            self.resume(own)
            dt, late = self.T, dt
        x, y, th, v, w = own
        planner = self.planner
        if obstacles is not None:
            obstacles = obstacle_rows(obstacles)     # once for the tick: the planners and
                                                     # _in_a_movers_way take the rows as they are
        if self.follower_columns:
            self.trail.add(x, y)
        if self.role == "leader":
            lag = self.follower_lag(own, followers) if followers else 0.0
            xr, yr, thr, vr, wr = planner.step(obstacles, dt, neighbours, lag)
            if self.chain_frame and (planner.arrived or planner.mode == "stopped"):
                # the formation at rest keeps its heading while the leader makes way for a
                # mover (it turns at its own limits, formation.core.make_way): its slots
                # move with the leader's position only, not swung round by its turns
                self.frame_out = (planner.rest_heading, 0.0)
            done = (planner.arrived and abs(v) < REST_SPEED and abs(w) < REST_SPEED
                    and math.hypot(x - planner.gx, y - planner.gy) <= self.goal_tolerance
                    and not self._in_a_movers_way(x, y, obstacles))
        else:
            if leader is None:            # no usable leader pose: controlled stop
                xr, yr, thr, vr, wr = planner.hold(dt)
                done = False
            else:
                if frame is None:
                    frame = (leader.theta, leader.w)
                if self.chain_frame:
                    self.frame_out = frame
                xr, yr, thr, vr, wr = planner.step(leader, obstacles, neighbours, dt, frame)
                sx, sy = planner.slot_xy
                done = (abs(v) < REST_SPEED and abs(w) < REST_SPEED
                        and abs(leader.v) < REST_SPEED
                        and math.hypot(x - sx, y - sy) <= SLOT_TOLERANCE
                        and not self._in_a_movers_way(x, y, obstacles))
        ref = State(xr, yr, thr, vr, wr)
        why = self.envelope.check(own, ref)
        if why is not None:
            self.halt(why, own)
            return self._halt_step(own, dt)
        k1, k2, k3 = self.gains
        e1, e2, e3 = tracking_error(xr, yr, thr, x, y, th)                 # (17)
        v_c, w_c = kanayama(e1, e2, e3, vr, wr, k1, k2, k3)                # (20)
        tau_r, tau_l, s1, s2 = self.smc.step(v_c, w_c, v, w, dt, late)    # (55)
        return Command(tau_r, tau_l, ref, s1, s2, done)
