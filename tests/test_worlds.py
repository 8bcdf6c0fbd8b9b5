"""Worlds nobody drew (formation.worlds): a few draws per family in the tests; the whole
suite is `python -m benchmarks.worlds`."""
import dataclasses
import math
import subprocess
import sys

import pytest

from benchmarks.worlds import cause
from formation import sim, worlds
from formation.metrics import compute_metrics
from formation.scenario import load, parse


@pytest.mark.parametrize("family", worlds.FAMILIES)
def test_worlds_are_repeatable_and_feasible_by_construction(family):
    for seed in range(20):
        a, b = worlds.world(family, seed), worlds.world(family, seed)
        assert a == b
        lead = a.leaders[0]
        body = a.robot["body_radius"]
        for r in a.robots:                   # every robot starts clear of every disc
            for o in a.obstacles:
                if not any(o.velocity):
                    assert math.dist(r.start[:2], o.center) - o.radius - body > 0.5
        for o in a.obstacles:                # and the goal is clear
            if not any(o.velocity):
                assert math.dist(lead.goal, o.center) - o.radius > 2.0


def test_crossing_movers_are_aimed_at_a_place_at_rest_and_clear_of_the_starts():
    """The crossing family's rule (formation.worlds): each mover passes within its radius
    + 0.2 m of one robot's place at the goal, and keeps 2 m from every robot's start until
    the team is due."""
    for seed in range(20):
        scn = worlds.world("crossing", seed)
        lead = scn.leaders[0]
        places = [(lead.goal[0] + r.start[0] - lead.start[0],
                   lead.goal[1] + r.start[1] - lead.start[1]) for r in scn.robots]
        due = math.dist(lead.start[:2], lead.goal) / 0.45 + 3.0
        assert 1 <= len(scn.obstacles) <= 3
        for o in scn.obstacles:
            vx, vy = o.velocity
            ts = [k * 0.05 for k in range(int(scn.duration / 0.05))]
            path = [(o.center[0] + vx * t, o.center[1] + vy * t) for t in ts]
            assert min(math.dist(p, q) for p in path for q in places) <= o.radius + 0.2 + 0.01
            for r in scn.robots:
                early = [p for p, t in zip(path, ts) if t <= due]
                assert min(math.dist(p, r.start[:2]) for p in early) - o.radius >= 2.0 - 0.01


def test_worlds_cli_writes_scenarios_that_load(tmp_path):
    out = subprocess.run([sys.executable, "-m", "formation.cli", "worlds", "passage",
                          "--seeds", "3-4", "--out", str(tmp_path)],
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    back = load(tmp_path / "passage-4.toml")
    assert dataclasses.replace(back, path=None) == dataclasses.replace(worlds.world("passage", 4), path=None)


def test_worlds_cli_bad_seeds_is_one_line(tmp_path):
    out = subprocess.run([sys.executable, "-m", "formation.cli", "worlds", "clutter",
                          "--seeds", "9-2", "--out", str(tmp_path)], capture_output=True, text=True)
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1


# draws the old planner failed (leader looping or stalled in front of a wall): the
# progress monitor, the guide and the contracting slots pass them
@pytest.mark.parametrize("family,seed", [("clutter", 3), ("clutter", 6), ("passage", 1),
                                         ("passage", 5), ("passage", 8), ("movers", 2)])
def test_world_succeeds(family, seed):
    _succeeds(family, seed)


# team draws that failed with followers of followers: two robots racing back to their
# slots ran into each other (team-7), and followers stopped out of their slots after a
# leader that curled round its goal turned the formation round (team-33: the chained
# slots, in their leaders' frames, landed on the other robots)
@pytest.mark.parametrize("family,seed", [("team", 7), ("team", 33)])
def test_team_world_succeeds(family, seed):
    _succeeds(family, seed)


# a gap the triangle takes as a column: the follower with the nearer column place came
# to the gap second, queued behind the other, and the leader stopped for it beyond the
# gap, holding the column in it for good
@pytest.mark.parametrize("family,seed", [("passage", 46)])
def test_column_queue_world_succeeds(family, seed):
    _succeeds(family, seed)


# the field stopped where the straight way to the goal was open to the formation but
# within its influence of the discs round it; the guide handed back there and the field
# fell into the same minimum again (clutter-39, clutter-42, team-6)
@pytest.mark.parametrize("family,seed", [("clutter", 39), ("clutter", 42), ("team", 6)])
def test_field_minimum_on_an_open_way_world_succeeds(family, seed):
    _succeeds(family, seed)


# the only two failures of seeds 0-99 of every family and crossing 100-299: a follower
# on a disc's margin with a robot ahead of it (team-92), and one whose way home ran past
# its own follower (crossing-234): the safety filter's in-order pushes left u heading
# into the first condition, the speed bound along that heading was 0, and the robot stood
# there for good (tests/core/test_barrier_filter.py)
@pytest.mark.parametrize("family,seed", [("team", 92), ("crossing", 234)])
def test_conflicting_barrier_conditions_world_succeeds(family, seed):
    _succeeds(family, seed)


def _succeeds(family, seed):
    scn = worlds.world(family, seed)
    r = sim.run(scn)
    m = compute_metrics(scn, r.cols, r.wall_time)
    assert cause(scn, r.cols, m) is None, (scn.name, m["outcomes"])
    assert m["collisions"] == 0


def test_closed_wall_ends_in_an_honest_stop():
    """No way to the goal: the leader stops once the field makes no progress, and says so
    (outcome no_progress), instead of wandering until the time runs out."""
    robots = [{"id": 1, "role": "leader", "start": [0.0, 0.0, 0.0], "goal": [20.0, 0.0]},
              {"id": 2, "role": "follower", "leader": 1, "start": [-1.414, -1.414, 0.0],
               "separation": 2.0, "bearing": -3 * math.pi / 4},
              {"id": 3, "role": "follower", "leader": 1, "start": [-1.414, 1.414, 0.0],
               "separation": 2.0, "bearing": 3 * math.pi / 4}]
    wall = [{"center": [10.0, -30.0 + 0.8 * k], "radius": 0.5} for k in range(76)]
    scn = parse({"scenario": {"name": "closed", "duration": 150.0}, "robots": robots,
                 "obstacles": wall}, "<closed>")
    agents = {}
    r = sim.run(scn, configure=lambda a: agents.setdefault(a.id, a))
    m = compute_metrics(scn, r.cols, r.wall_time)
    assert agents[1].planner.outcome == "no_progress"     # the planner gave up, and says so
    assert m["outcomes"]["1"] == "no_progress"
    assert m["collisions"] == 0
