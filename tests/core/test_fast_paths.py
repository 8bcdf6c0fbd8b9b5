"""The hot-path forms of the core give the results of the plain forms, bit for bit."""
from __future__ import annotations

import numpy as np

from formation.core.slot import FollowerPlanner
from formation.core.world import World, obstacle_rows
from formation.scenario import SECTIONS
from formation.sim import _neighbours


def test_obstacle_rows_are_the_arrays_as_floats():
    obs = World([[1.0, 2.0], [3.0, -4.0]], [0.5, 1.5], [[0.0, 0.0], [0.25, -0.5]]).at(2.0)
    rows = obstacle_rows(obs)
    assert rows == [(1.0, 2.0, 0.5, 0.0, 0.0), (3.5, -5.0, 1.5, 0.25, -0.5)]
    assert obstacle_rows(rows) is rows
    assert obstacle_rows(World([], [], []).at(0.0)) == []


def test_safety_filter_same_for_arrays_and_lists():
    rng = np.random.default_rng(3)
    cfg = {k: d for k, (_, d) in SECTIONS["follower"].items()}
    for _ in range(200):
        f = FollowerPlanner(rng.uniform(-2, 2, 3), 1.0, 2.3, cfg, 0.2)
        centers, radii = rng.uniform(-3, 3, (4, 2)), rng.uniform(0.1, 1.0, 4)
        obs = (centers, radii, rng.uniform(-0.5, 0.5, (4, 2)))
        nb = rng.uniform(-3, 3, (6, 2))
        motion = (*rng.uniform(-2, 2, 4), 0.0)
        a = f.desired_velocity(motion, obs, nb)
        fa = f.filtered
        b = f.desired_velocity(motion, obstacle_rows(obs), nb.tolist())
        assert a == b and f.filtered == fa


def test_neighbour_prefilter_matches_brute_force():
    rng = np.random.default_rng(5)
    for n in (3, 9, 40):
        xy = np.cumsum(rng.uniform(-0.8, 0.8, (n, 2)), axis=0)
        pts = xy.tolist()
        reach = 2.0
        want = [[pts[j] for j in range(n) if j != i and abs(pts[j][0] - pts[i][0]) < reach
                 and abs(pts[j][1] - pts[i][1]) < reach] for i in range(n)]
        if n <= 8:                                   # few robots: all the others
            want = [pts[:i] + pts[i + 1:] for i in range(n)]
        assert _neighbours(xy, pts, reach) == want
