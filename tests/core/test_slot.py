"""Follower reference (formation.core.slot): what a follower does at its slot, when it
races back to it, and near the other robots."""
import math

import numpy as np

from formation.core.agent import State
from formation.core.slot import FollowerPlanner
from formation.scenario import SECTIONS

CFG = {k: d for k, (_, d) in SECTIONS["follower"].items()}
NO_OBSTACLES = (np.zeros((0, 2)), np.zeros(0), np.zeros((0, 2)))


def test_follower_at_rest_in_its_slot_turns_to_its_leaders_heading():
    """A follower's heading places its own followers' slots (eq. 22 is in its frame), so
    one at rest in its slot with its leader at rest takes the leader's heading (the
    formation at rest), whatever heading it arrived with."""
    leader = State(0.0, 0.0, 0.0)
    f = FollowerPlanner((-1.0, 0.0, 1.3), 1.0, math.pi, CFG, 0.2)     # in its slot, turned
    for _ in range(800):
        x, y, th, v, w = f.step(leader, NO_OBSTACLES, None, 0.01)
    assert abs(th) < 0.02, th
    assert math.hypot(x + 1.0, y) < 0.01                              # turned in place


def _closest_head_on(offset: float = 0.0) -> float:
    """Two followers racing at full speed toward slots beyond each other, each filtering
    against the other's position (what it hears): their closest approach minus the
    barrier's reach (2 bodies + margin)."""
    a = FollowerPlanner((0.0, 0.0, 0.0), 1.0, math.pi, CFG, 0.2)
    b = FollowerPlanner((3.0, offset, math.pi), 1.0, math.pi, CFG, 0.2)
    a.v = b.v = CFG["max_speed"]
    lead_a = State(9.0, 0.0, 0.0, 0.5)                 # slots 1 m behind leaders driving on
    lead_b = State(-6.0, offset, math.pi, 0.5)
    reach = 2 * 0.2 + CFG["safety_margin"]
    closest = math.inf
    for k in range(400):
        ax, ay, *_ = a.step(lead_a._replace(x=9.0 + 0.005 * k), NO_OBSTACLES, [(b.x, b.y)], 0.01)
        bx, by, *_ = b.step(lead_b._replace(x=-6.0 - 0.005 * k), NO_OBSTACLES, [(a.x, a.y)], 0.01)
        closest = min(closest, math.hypot(ax - bx, ay - by) - reach)
    return closest


def test_two_followers_racing_toward_each_other_keep_the_margin():
    """Each filter sees the other robot as standing, and the first-order barrier alone
    asks at full speed for more braking than the reference has: both must take their
    share of the closing speed and brake in time."""
    for offset in (0.0, 0.3, 0.6):
        closest = _closest_head_on(offset)
        assert closest > -0.02, (offset, closest)


def test_a_follower_queued_in_the_column_behind_another_is_not_waited_for():
    """A contracted formation goes through a gap as a column in a fixed order; a follower
    that reached the gap second queues behind the other on the leader's trail.  The
    leader does not stop for it (stopped, it would hold the whole column in the gap, the
    queued follower never reaching its place); one that fell off the trail is waited for."""
    from formation import worlds
    from formation.core.agent import Agent
    scn = worlds.world("passage", 1)
    lead = Agent.from_scenario(scn, 1)
    x0, y0, th = 0.0, 0.0, 0.0
    for k in range(200):                                   # 10 m of straight trail
        lead.trail.add(x0 - 10.0 + 0.05 * k, y0)
    own = State(x0, y0, th)
    cols = sorted(lead.follower_columns.items(), key=lambda kv: kv[1])
    (first, c1), (second, c2) = cols
    queued = {first: State(-c2 - 1.1, 0.05, th), second: State(-c2, 0.0, th)}
    assert lead.follower_lag(own, queued) < 0.2
    assert lead.follower_lag(own, {first: State(-c2 - 1.1, 1.4, th)}) > 1.3     # stopped beside it
    off = {first: State(-c2 - 1.1, 2.5, th), second: State(-c2, 0.0, th)}
    assert lead.follower_lag(own, off) > 2.0
