"""Lock-step simulator: every robot's Agent and the Plant in one process, deterministic.

Per control tick k (t = k / rate_hz): each agent reads the true state of itself (and of its
leader and neighbours), computes wheel torques; then the plant integrates all robots over
the tick.  Followers are stepped after their leaders (chain order) with the leader's state
at the same instant.  The run ends at ``duration`` or once every robot has been at rest at
its goal or slot for ``SETTLE`` seconds (formation.core.end_rule).

``skip(k, robot_id)`` (optional) models a robot that misses tick k, as an overrunning or
frozen robot process does: it computes nothing and publishes no pose; the plant keeps
applying its last torque until the axis watchdog ([plant] watchdog_timeout) expires, and
from then on brakes the wheels (formation.core.dynamics.watchdog_brake), as the plant
process's axes do.  With ``skip`` every follower hears its leader through a
LeaderEstimate (staleness, prediction), so a frozen leader's followers stop as they do
in the processes.  ``configure(agent)`` (optional) adjusts each Agent before the run,
e.g. ``Agent.use_chain_frame``.  Each follower is handed its leader's ``frame_out`` of
the same tick (the processes: the leader pose's frame, predicted to the tick).
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass

import numpy as np

from .core.agent import Agent, State
from .core.dynamics import Plant, watchdog_brake, wheel_speeds
from .core.end_rule import SETTLE, EndRule  # noqa: F401  (SETTLE: formation.sim.SETTLE)
from .core.planner import HEARD_WITHIN
from .core.leader_estimate import LeaderEstimate, PoseLimits
from .core.link import Link, LinkSpec, link_seed
from .core.slot import SENSE_RANGE
from .core.world import World, obstacle_rows
from .report import rows_from_grid

CMD_FIELDS = ("tau_right", "tau_left", "x_ref", "y_ref", "theta_ref", "s1", "s2")
STATE_FIELDS = ("x", "y", "theta", "v", "w")          # the plant's state columns


def near_range(scn) -> float:
    """How far (per axis) a robot a follower's safety filter may need to look at can be:
    two bodies, the margin and the filter's sensing range, plus 0.5 m to spare."""
    return 2 * scn.robot["body_radius"] + scn.follower["safety_margin"] + SENSE_RANGE + 0.5


def _neighbours(xy: np.ndarray, pts: list, reach: float) -> list[list]:
    """For each robot, the positions of the others within ``reach`` (per axis), in robot
    order."""
    n = len(pts)
    if n <= 8:
        return [pts[:i] + pts[i + 1:] for i in range(n)]
    x, y = xy[:, 0], xy[:, 1]
    close = (np.abs(x[:, None] - x[None, :]) < reach) & (np.abs(y[:, None] - y[None, :]) < reach)
    np.fill_diagonal(close, False)
    cols = np.nonzero(close)[1].tolist()        # row by row, each row's columns ascending
    out: list[list] = []
    k = 0
    for count in close.sum(axis=1).tolist():
        out.append([pts[j] for j in cols[k:k + count]])
        k += count
    return out


@dataclass
class Result:
    cols: dict[str, np.ndarray]
    wall_time: float
    sim_time: float
    ticks: int
    halted: dict = None           # robot id -> why its agent halted (envelope), if it did
    resumes: dict = None          # robot id -> steps its agent restarted after a gap
    slots: np.ndarray = None      # (T, N, 2) followers' commanded slots (NaN: leader, skipped)


class _Team:
    """The robots' side of one tick: each agent (chain order) hears its leader, steps or
    misses the tick (``skip``), and gives its row of torques, reference and surfaces."""

    def __init__(self, scn, ids: list, agents: dict, params, skip) -> None:
        self.index = index = {rid: i for i, rid in enumerate(ids)}
        self.ids = ids
        order = [(index[r.id], r, index.get(r.leader)) for r in scn.chain_order()]
        self.agents = agents
        n = len(ids)
        links, beliefs = _leader_links(scn, skip)
        self.steps = [(i, agents[r.id], li, links.get(r.id), beliefs.get(r.id), r.id)
                      for i, r, li in order]
        self.skip = skip
        self.last_out: list = [None] * n              # for skipped ticks: what stays applied
        self.last_done = [False] * n
        self.last_run = [0.0] * n                     # time of each robot's last executed tick
        self.ran = [True] * n                         # executed this tick (published its pose)
        self.params = params
        self.wd_timeout = scn.plant["watchdog_timeout"]
        self.wd_brake = scn.plant["watchdog_brake"]

    def tick(self, k: int, t: float, states: list, obstacles, neighbours: list,
             slot_rec: np.ndarray) -> tuple[list, bool]:
        """Every robot's output row at tick k, and whether every robot is done."""
        skip, ran, last_run, last_out, last_done = (self.skip, self.ran, self.last_run,
                                                   self.last_out, self.last_done)
        out = [None] * len(ran)
        all_done = True
        for i, agent, li, link, belief, rid in self.steps:
            leader = states[li] if li is not None else None
            if link is not None or belief is not None:
                leader = _heard(k, t, leader, link, belief, ran[li])
            if skip is not None and last_out[i] is not None and skip(k, rid):
                ran[i] = False
                out[i] = self.held(i, t, states[i])
                all_done &= last_done[i]
                continue
            ran[i] = True
            last_run[i] = t
            fl = None
            if agent.follower_slots and agent.role == "leader":   # the ones it hears from
                fl = self.followers_heard(agent, t, states)
            frame = self.agents[self.ids[li]].frame_out if li is not None else None
            cmd = agent.step(t, states[i], leader, obstacles, neighbours[i], fl, frame)
            ref = cmd.ref
            out[i] = (cmd.tau_right, cmd.tau_left, ref.x, ref.y, ref.theta, cmd.s1, cmd.s2)
            all_done &= cmd.done
            if agent.role == "follower":
                slot_rec[k, i] = agent.planner.slot_xy
            if skip is not None:
                last_out[i], last_done[i] = out[i], cmd.done
        return out, all_done

    def held(self, i: int, t: float, state: State) -> tuple:
        """Robot i missed the tick: its last torque stays applied until the axes' watchdog
        expires, then they brake."""
        if t - self.last_run[i] > self.wd_timeout:  # the axes' watchdog expired: they brake
            om_r, om_l = wheel_speeds(state.v, state.w, self.params)
            return (watchdog_brake(om_r, self.wd_brake), watchdog_brake(om_l, self.wd_brake),
                    *self.last_out[i][2:])
        return self.last_out[i]          # missed tick: the torque stays applied

    def followers_heard(self, agent, t: float, states: list) -> dict:
        """A leader's followers it heard from lately (and whose agents did not halt)."""
        index, last_run, agents = self.index, self.last_run, self.agents
        return {f: states[index[f]] for f in agent.follower_slots
                if t - last_run[index[f]] <= HEARD_WITHIN and agents[f].halted is None}


def _leader_links(scn, skip) -> tuple[dict, dict]:
    """Every follower hears its leader's pose through an impaired link (ideal by default):
    follower id -> Link (not ideal), and -> LeaderEstimate (not ideal, or with ``skip``)."""
    links, beliefs = {}, {}
    for r in scn.robots:
        if r.role == "follower":
            spec = LinkSpec.from_scenario(scn, r.id)
            if not spec.ideal:
                links[r.id] = Link(spec, seed=link_seed(scn, r.id))
            if not spec.ideal or skip is not None:
                beliefs[r.id] = LeaderEstimate(scn.follower["staleness_limit"],
                                               scn.follower["prediction"],
                                               PoseLimits.for_robot(scn, r.leader))
    return links, beliefs


def _heard(k: int, t: float, leader: State, link, belief, published: bool):
    """What a follower knows of its leader at t: the leader's pose (if it published one this
    tick) through the link into the estimate, the estimate predicted to t."""
    if link is not None:
        if published:
            link.push(t, (k, t, leader))
        for seq, stamp, sample in link.pop_ready(t):
            belief.receive(seq, stamp, sample)
        return belief.estimate(t)
    if published:
        belief.receive(k, t, leader)
    return belief.estimate(t)


def run(scn, progress: bool = False, max_time: float | None = None, skip=None,
        configure=None) -> Result:
    rate = scn.control["rate_hz"]
    dt = 1.0 / rate
    duration = scn.duration if max_time is None else min(max_time, scn.duration)
    n_ticks = int(round(duration * rate)) + 1
    ids = [r.id for r in scn.robots]
    agents = {r.id: Agent.from_scenario(scn, r.id) for r in scn.robots}
    if configure is not None:
        for agent in agents.values():
            configure(agent)
    plant = Plant.from_scenario(scn)
    world = World.from_scenario(scn)
    n = len(ids)
    cmd_rec = np.zeros((n_ticks, n, len(CMD_FIELDS)))
    slot_rec = np.full((n_ticks, n, 2), np.nan)   # followers' commanded (contracted) slots
    state_rec = np.zeros((n_ticks, n, len(STATE_FIELDS)))
    reach = near_range(scn)
    team = _Team(scn, ids, agents, plant.params, skip)
    end = EndRule(rate)
    t0 = time.perf_counter()
    last_print = t0
    k = 0
    for k in range(n_ticks):
        t = k * dt
        obstacles = obstacle_rows(world.at(t))     # converted once for all the agents
        s = plant.state
        rows = s.tolist()
        states = list(map(State._make, rows))
        neighbours = _neighbours(s[:, :2], [r[:2] for r in rows], reach)
        out, all_done = team.tick(k, t, states, obstacles, neighbours, slot_rec)
        cmd_rec[k] = out
        state_rec[k] = s
        if end.update(k, all_done):
            break
        tau = cmd_rec[k, :, :2]
        plant.step(tau, dt, t)
        if progress and (k & 255) == 0:
            now = time.perf_counter()
            if now - last_print > 0.5:
                last_print = now
                print(f"\r  simulated {t:6.1f} / {duration:.0f} s", end="", file=sys.stderr,
                      flush=True)
    wall = time.perf_counter() - t0
    if progress:
        print("\r" + " " * 40 + "\r", end="", file=sys.stderr, flush=True)
    return _result(k + 1, dt, ids, agents, cmd_rec, state_rec, slot_rec, wall)


def _result(ticks: int, dt: float, ids: list, agents: dict, cmd_rec, state_rec, slot_rec,
            wall: float) -> Result:
    """The run's first ``ticks`` rows as trajectory columns, with the agents' halts and
    resumes."""
    times = np.arange(ticks) * dt
    fields = {c: cmd_rec[:ticks, :, j] for j, c in enumerate(CMD_FIELDS)}
    fields.update({c: state_rec[:ticks, :, j] for j, c in enumerate(STATE_FIELDS)})
    cols = rows_from_grid(times, ids, fields)
    return Result(cols=cols, wall_time=wall, sim_time=float(times[-1]), ticks=ticks,
                  halted={rid: a.halted for rid, a in agents.items() if a.halted},
                  resumes={rid: a.resumes for rid, a in agents.items()},
                  slots=slot_rec[:ticks])
