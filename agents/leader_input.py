"""A follower's leader input: its leader's poses through the link into the core's estimate,
and the leader's liveliness.

Each leader pose (the leader's estimate at its tick) is offered on the Zenoh thread as it
arrives; each tick moves what arrived through the scenario's impaired [link] into the
core's LeaderEstimate (seq order, prediction to our tick, staleness, plausibility) and
asks the leader's liveliness token.  What the tick gets is a :class:`LeaderView`: the
leader's state now, or None and why not (the core then runs its controlled stop), and the
frame our slot turns with (the leader pose's ``frame``, turned on to our tick as the
estimate turns the leader's heading).
"""
from __future__ import annotations

from typing import NamedTuple

from agents import faults
from formation.core.agent import State
from formation.core.leader_estimate import predict


class LeaderView(NamedTuple):
    state: State | None      # the leader at our tick, None: no usable leader
    why: str                 # why there is none ("" when there is, or for a leader)
    newest: object           # newest pose the estimate accepted (protocol.messages.Pose) or None
    frame: tuple[float, float] | None = None   # (heading, turn rate) at our tick, None with no state


NO_LEADER = LeaderView(None, "", None)


class LeaderInput:
    def __init__(self, scn, robot_id: int, rejects, counters: dict, watch=None,
                 alive_key: str | None = None):
        spec = scn.robot_by_id(robot_id)
        self.leader_id = spec.leader if spec.role == "follower" else None
        self.link = faults.LeaderLink(scn, robot_id, scn.follower["staleness_limit"],
                                      scn.follower["prediction"], rejects=rejects)
        self.belief = self.link.belief
        self.watch = watch            # protocol.zenoh_config.AliveWatcher of the leader's token
        self.alive_key = alive_key
        self.counters = counters
        counters.setdefault("leader_missing", 0)     # ticks without a usable leader

    def offer(self, pose, now: float) -> None:
        """Zenoh thread: a leader pose received at clock time ``now`` (every one goes to
        the link; the core's leader estimate gates it)."""
        self.link.offer(pose, now)

    def read(self, now: float, t: float, t0: float, T: float) -> LeaderView:
        """The tick's leader at scenario time t (clock time ``now``)."""
        if self.leader_id is None:
            return NO_LEADER
        self.link.update(now, t0, T)
        newest = self.link.newest
        state, why = None, ""
        if not self.watch.is_alive(self.alive_key):
            why = "leader lost (liveliness)"
        else:
            state = self.belief.estimate(t)
            if state is None:
                why = "leader stale" if self.belief.state is not None else "leader pose missing"
        if state is None:
            self.counters["leader_missing"] += 1
            return LeaderView(None, why, newest)
        return LeaderView(state, why, newest, self.frame(newest, t))

    def frame(self, newest, t: float) -> tuple[float, float]:
        """The newest pose's frame at scenario time t: its heading turned at its rate over
        the estimate's age (the leader's tick to ours), exactly as the estimate's heading
        (formation.core.leader_estimate.predict, wrapped), or as sent without prediction;
        a depth-1 follower's frame is then its leader's estimated (theta, w)."""
        fth, fom = newest.frame
        belief = self.belief
        if belief.prediction:
            fth = predict(State(0.0, 0.0, fth, 0.0, fom), t - belief.stamp).theta
        return (fth, fom)
