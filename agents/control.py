"""The robot's update step: the core's Agent.step, or the safe stop while its feedback holds.

A hold (the robot's own feedback gone or failing E2E, or its axes not armed) brakes to
rest on the nominal model (formation.core.safe_stop, on the measured (v, w) while the
encoders still report), zero torque at rest.  Back from a hold, the core restarts from
where the robot stands: rebuilt at rest there if the brake had brought it to rest (it may
have moved unseen, e.g. coasted while the plant was down), else resumed (the reference
and the sliding surface restart from where the brake left the robot).  A follower without
a usable leader runs the core's controlled stop; an envelope or overload halt of the core
is for the rest of the run.

The chain frame (formation.core.agent ``Agent.use_chain_frame``) is as the core's
``Agent.from_scenario`` decides it; a core rebuilt in the run (a join, back from a hold at
rest) keeps that decision, and only with it on does the tick hand the core the frame of
its leader's pose (else ``frame=None``: eq. 22 on the leader's own heading).
"""
from __future__ import annotations

import math
from typing import NamedTuple

from agents import faults
from formation import runtime
from formation.core.agent import Agent, State


class Output(NamedTuple):
    tau_right: float
    tau_left: float
    mode: str
    reason: str
    cmd: object = None            # formation.core.agent.Command of a stepped tick, else None
    ferr: float = math.nan        # our own view of our slot error (eq. 22), m


class Control:
    def __init__(self, scn, robot_id: int, params, rate_hz: float, counters: dict):
        self.scn = scn
        self.rid = robot_id
        self.T = 1.0 / rate_hz
        self.agent = Agent.from_scenario(scn, robot_id)
        self.chain_frame = self.agent.chain_frame
        self.safe_stop = faults.SafeStop(params, rate_hz)
        self.counters = counters
        counters.setdefault("hold_ticks", 0)
        spec = scn.robot_by_id(robot_id)
        self.slot = (None if spec.role != "follower" else
                     (spec.separation, spec.bearing, float(scn.robot.get("castor_offset", 0.0))))
        self.held = False                 # the last tick was a feedback hold (safe stop)
        self.held_rest = False            # ... and the safe stop had brought it to rest

    def join_at(self, pose: tuple[float, float, float]) -> None:
        """The core started from ``pose`` (a robot restarted mid-run joins from where it
        stands, not from its scenario start pose)."""
        self.agent = self._chained(faults.agent_at(self.scn, self.rid, pose, self.agent))

    def use_chain_frame(self, on: bool = True) -> None:
        """This robot's core and every core rebuilt in the run with the chain frame ``on``
        (all robots of a team together: a follower turns its slot with what its leader
        sends)."""
        self.chain_frame = on
        self.agent.use_chain_frame(on)

    def _chained(self, agent: Agent) -> Agent:
        if agent.chain_frame != self.chain_frame:
            agent.use_chain_frame(self.chain_frame)
        return agent

    def hold(self, reason: str, own: State, fresh: bool) -> Output:
        """A feedback hold's tick; ``fresh``: this tick measured the encoders."""
        self.counters["hold_ticks"] += 1
        if not self.held:
            self.safe_stop.start(own.v, own.w)
            self.held = True
        tr, tl, self.held_rest = self.safe_stop.step(own.v if fresh else None,
                                                     own.w if fresh else None)
        return Output(tr, tl, "hold", reason)

    def step(self, t: float, own: State, leader, obstacles, neighbours, followers) -> Output:
        """A stepped tick of the core; ``leader`` an agents.leader_input.LeaderView."""
        if self.held:
            self._back_from_hold(t, own)
        frame = leader.frame if self.agent.chain_frame else None
        cmd = self.agent.step(t, own, leader.state, obstacles, neighbours, followers, frame)
        mode = "done" if cmd.done else ("hold" if leader.why else "run")
        reason = leader.why
        halted = self.agent.halted
        if halted is not None:
            mode = "overload" if halted.startswith("overload") else "halted"
            if not self.counters.get("halts"):
                self.counters["halts"] = 1
                runtime.log(f"robot{self.rid}", f"controlled stop: {halted}")
            reason = halted
        return Output(cmd.tau_right, cmd.tau_left, mode, reason, cmd,
                      self.slot_error(own, leader.state, frame))

    def _back_from_hold(self, t: float, own: State) -> None:
        self.held = False
        if self.held_rest:
            old = self.agent
            self.agent = self._chained(
                faults.agent_at(self.scn, self.rid, (own.x, own.y, own.theta), old))
            self.agent.resumes = old.resumes
            if old.halted is not None:
                self.agent.halt(old.halted, own)
            self.counters["reseeds"] = self.counters.get("reseeds", 0) + 1
        else:
            self.agent.resume(own)
            self.agent.last_t = t - self.T

    def slot_error(self, own: State, leader: State | None, frame=None) -> float:
        """Our distance to our slot (eq. 22), the offset turned by ``frame``'s heading when
        there is one (the chain frame, as formation.metrics.frame_errors measures it)."""
        if leader is None or self.slot is None:
            return math.nan
        sep, psi, d = self.slot
        th = leader.theta if frame is None else frame[0]
        return math.hypot(own.x - leader.x + d * math.cos(th) - sep * math.cos(psi + th),
                          own.y - leader.y + d * math.sin(th) - sep * math.sin(psi + th))
