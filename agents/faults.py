"""Fault handling of the robot process, kept out of the loop's code (agents/robot.py):

* :class:`LeaderLink`: the leader's Zenoh poses through the scenario's impaired
  ``[link]`` (formation.core.link.Link, seeded ``scn.seed * 1009 + robot id`` as in
  formation/sim.py), into the core's :class:`LeaderEstimate` (seq ordering, prediction to
  "now", staleness stop) and its plausibility gate (formation.core.leader_estimate
  PoseGate, issue 13: a pose the leader cannot have reached, a stamp in the future, a
  seq jump beyond the stream's rate are rejected; a silent accepted stream resyncs).
  Poses are offered from the Zenoh callback thread and moved through the link by the
  loop at each tick (push with the receive time, pop_ready); every rejected kind is
  logged once through :class:`Rejects` (``rej_leader_pose_<kind>``), a resync once.
* :class:`Rejects` (re-exported from protocol.rejects): rejected input counted per source
  and kind, one log line per kind, never an exception.
* :class:`SafeStop`, :class:`VelocityPredictor` (re-exported from the core,
  formation.core.safe_stop): the controlled stop and the torque-driven (v, w) prediction.
* :func:`agent_at`: the control core started from a given pose (a robot restarted mid-run
  joins from where it stands, not from its scenario start pose).
* :func:`wrap_bus`: the CAN bus through :class:`protocol.fault_bus.FaultBus` when the
  scenario has ``[[can_faults]]`` for this robot.
"""
from __future__ import annotations

import collections
import dataclasses
import math

from formation.core.agent import Agent, State
from formation.core.leader_estimate import ACCEPTED, LeaderEstimate, PoseLimits
from formation.core.link import Link, LinkSpec, link_seed  # noqa: F401 (re-exported)
from formation.core.safe_stop import SafeStop, VelocityPredictor  # noqa: F401 (re-exported)
from protocol.rejects import Rejects  # noqa: F401 (re-exported)


class LeaderLink:
    def __init__(self, scn, robot_id: int, staleness_limit: float, prediction: bool,
                 rejects: "Rejects | None" = None):
        spec = LinkSpec.from_scenario(scn, robot_id)
        self.link = None if spec.ideal else Link(spec, seed=link_seed(scn, robot_id))
        leader = scn.robot_by_id(robot_id).leader
        # the leader's role limits and the control rate (its seq is its tick index)
        self.belief = LeaderEstimate(staleness_limit, prediction,
                                     PoseLimits.for_robot(scn, leader))
        self.own_rejects = rejects is None      # else the robot reports the shared counts
        self.rejects = rejects if rejects is not None else Rejects(f"robot{robot_id}")
        self.inbox: collections.deque = collections.deque()    # (rx time, pose), any thread
        self.newest = None            # newest pose delivered to the estimate (after the link)
        self.delivered = 0

    def offer(self, pose, rx_t: float) -> None:
        """Zenoh thread: one leader pose received at clock time ``rx_t``."""
        self.inbox.append((rx_t, pose))

    def update(self, now: float, t0: float, T: float) -> list:
        """Loop thread, each tick at clock time ``now``: move what arrived through the
        link (scenario time = clock - t0) and feed what the link delivers by now into the
        estimate (sample time = the leader's tick it was estimated at).  Returns the
        delivered poses."""
        got = []
        while self.inbox:
            rx_t, pose = self.inbox.popleft()
            if self.link is None:
                got.append(pose)
            else:
                self.link.push(rx_t - t0, pose)
        if self.link is not None:
            got.extend(self.link.pop_ready(now - t0))
        belief = self.belief
        for p in got:
            kl = math.floor((p.stamp - t0) / T + 1e-9)
            kind = belief.offer(p.seq, kl * T, State(*p.state), now - t0)
            if kind in ACCEPTED:
                self.newest = p
                if kind == "resync":
                    self.rejects.event("leader_pose", "resync", belief.detail)
            else:
                self.rejects.reject("leader_pose", kind, f"robot {p.robot_id}: {belief.detail}")
        self.delivered += len(got)
        return got

    def counters(self) -> dict[str, int]:
        c = {f"leader_{k}": v for k, v in self.belief.counters.items()}
        # the largest share of the plausible reach a genuine (accepted) pose used, in %
        c["leader_reach_max_pct"] = int(round(100 * self.belief.worst_reach))
        if self.own_rejects:
            c.update(self.rejects.snapshot())
        if self.link is not None:
            c.update(link_sent=self.link.sent, link_dropped=self.link.dropped,
                     link_duplicated=self.link.duplicated)
        return c


def agent_at(scn, robot_id: int, pose: tuple[float, float, float], old: Agent | None = None) -> Agent:
    """The robot's control core as if its scenario start pose were ``pose``; a leader
    keeps ``old``'s guide (planned once: planning it again in the control loop takes many
    control periods, long enough for the axes' watchdog to trip and force another rebuild)."""
    robots = tuple(dataclasses.replace(r, start=tuple(float(x) for x in pose))
                   if r.id == robot_id else r for r in scn.robots)
    kw = {}
    if old is not None and old.role == "leader":
        kw["guide"] = old.planner.guide
    return Agent.from_scenario(dataclasses.replace(scn, robots=robots), robot_id, **kw)


def wrap_bus(bus, scn, robot_id: int):
    """The robot's bus, through a FaultBus if the scenario has CAN faults on its channel."""
    from protocol.fault_bus import FaultBus, faults_for
    faults = faults_for(scn, robot_id)
    if not faults:
        return bus
    return FaultBus(bus, faults, seed=link_seed(scn, robot_id) + 7919)
