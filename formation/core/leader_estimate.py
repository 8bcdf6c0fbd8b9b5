"""What a follower believes about its leader, from the pose samples that reach it.

* samples carry the leader's sequence number and source timestamp; an out-of-order or
  duplicate sample (seq not newer than the newest) is discarded and counted;
* the estimate is the newest sample predicted forward to "now" along a unicycle with the
  sample's (v, w) (constant turn rate) -- or the raw sample when prediction is off;
* the estimate is *stale* once the newest sample is older than ``staleness_limit``: the
  follower then comes to a controlled stop, and rejoins when fresh samples return.
"""
from __future__ import annotations

import math

from .agent import State
from .kanayama import wrap


def predict(state: State, dt: float) -> State:
    """Advance a unicycle state by dt at constant v and w (exact arc)."""
    if dt <= 0.0:
        return state
    v, w, th = state.v, state.w, state.theta
    if abs(w) < 1e-6:
        dx, dy = v * dt * math.cos(th), v * dt * math.sin(th)
    else:
        dx = v / w * (math.sin(th + w * dt) - math.sin(th))
        dy = -v / w * (math.cos(th + w * dt) - math.cos(th))
    return State(state.x + dx, state.y + dy, wrap(th + w * dt), v, w)


class LeaderEstimate:
    def __init__(self, staleness_limit: float = 0.5, prediction: bool = True):
        self.staleness_limit = staleness_limit
        self.prediction = prediction
        self.seq: int | None = None
        self.stamp = 0.0
        self.state: State | None = None
        self.counters = {"accepted": 0, "out_of_order": 0, "duplicate": 0}

    def receive(self, seq: int, stamp: float, state: State) -> bool:
        """Offer one sample; returns True if it became the newest."""
        if self.seq is not None and seq <= self.seq:
            self.counters["duplicate" if seq == self.seq else "out_of_order"] += 1
            return False
        self.seq, self.stamp, self.state = seq, stamp, state
        self.counters["accepted"] += 1
        return True

    def age(self, now: float) -> float:
        return math.inf if self.state is None else now - self.stamp

    def stale(self, now: float) -> bool:
        return self.age(now) > self.staleness_limit

    def estimate(self, now: float) -> State | None:
        """The leader's state at ``now``, or None when there is none or it is stale."""
        if self.state is None or self.stale(now):
            return None
        return predict(self.state, now - self.stamp) if self.prediction else self.state
