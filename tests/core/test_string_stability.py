"""String stability of chains (issue 12): a follower's error must not grow down its chain.

With eq. (22) as it stands (each slot turned by its own leader's heading) a follower's
heading swing turns the slot behind it by the lever of the l-psi offset, so swings grow
from link to link.  ``Agent.use_chain_frame`` turns every slot of a chain with the root
leader's heading (handed down the chain as ``frame``) and has the leader turn on wide
arcs in free space; the error is then measured in that frame
(formation.metrics.frame_errors).
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from formation import sim, worlds
from formation.core.agent import State
from formation.core.slot import FollowerPlanner
from formation.metrics import chain_depths, frame_errors
from formation.report import grid_from_rows
from formation.scenario import parse

BAR = 1.5                     # error at every depth at most 1.5x depth 1's


def two_chains_of_seven(obstacle=(20.0, 10.0)):
    """A leader and two chains of seven (l 1.5 m, psi +-3 pi / 4) from rest on a straight
    line; one far disc whose repulsion bends the leader's path a little."""
    robots = worlds._team("v", 15, 1.5)
    robots[0]["goal"] = [30.0, 0.0]
    data = {"scenario": {"name": "two-chains-of-seven", "duration": 45.0, "seed": 0},
            "robots": robots, "obstacles": [{"center": list(obstacle), "radius": 0.5}]}
    return parse(data, "<two chains of seven>")


def rms_by_depth(scn, chain_frame: bool, max_time=None) -> dict[int, float]:
    """Worst follower's rms error in the chain frame, per depth."""
    r = sim.run(scn, max_time=max_time, configure=lambda a: a.use_chain_frame(chain_frame))
    grid = grid_from_rows(r.cols, [s.id for s in scn.robots])
    depth = chain_depths(scn)
    out: dict[int, float] = {}
    for rid, e in frame_errors(scn, grid).items():
        out[depth[rid]] = max(out.get(depth[rid], 0.0), float(np.sqrt(np.mean(e * e))))
    return dict(sorted(out.items()))


def test_a_frame_equal_to_the_leaders_own_is_eq22():
    """Without a chain frame the slot is eq. (22)'s, to the last bit."""
    p = FollowerPlanner((0.0, 0.0, 0.0), 1.5, 3 * math.pi / 4,
                        {"k_slot": 1.0, "safety_margin": 0.3, "max_speed": 1.0,
                         "max_turn_rate": 2.0, "max_accel": 1.0}, 0.2, castor_offset=0.05)
    leader = State(1.0, 2.0, 0.7, 0.4, -0.3)
    assert p.slot_motion(leader) == p.slot_motion(leader, (leader.theta, leader.w))
    assert p.slot_motion(leader, (0.2, 0.1)) != p.slot_motion(leader)


def test_two_chains_of_seven_from_rest_are_string_stable():
    scn = two_chains_of_seven()
    rms = rms_by_depth(scn, chain_frame=True)
    assert len(rms) == 7
    assert all(e <= BAR * rms[1] for e in rms.values()), rms


@pytest.mark.parametrize("seed", [3, 5, 46])
def test_chains_that_start_with_a_turn_are_string_stable(seed):
    """The leader starts off its goal's bearing, a turn from rest: chains-3 (depth 4),
    chains-5 (depth 3; eq. 22 as it stands: 0.005 / 0.09 / 0.22 m), chains-46 (depth 7,
    where an arc of 3x the reach does not reach the goal: the widest that does)."""
    rms = rms_by_depth(worlds.world("chains", seed), chain_frame=True, max_time=40.0)
    assert all(e <= BAR * rms[1] for e in rms.values()), rms
