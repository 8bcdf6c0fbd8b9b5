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


def test_neighbour_prefilter_changes_no_safety_filter_output():
    """The simulator hands each robot only the others within ``reach`` per axis (its
    near_range): a follower's filtered velocity from that list is the one from every
    other robot, bit for bit (a robot left out must be one the filter ignores)."""
    from formation.sim import near_range
    from formation.scenario import load
    from pathlib import Path
    scn = load(Path(__file__).resolve().parents[2] / "scenarios" / "paper-static.toml")
    reach = near_range(scn)
    rng = np.random.default_rng(5)
    cfg = {k: d for k, (_, d) in SECTIONS["follower"].items()}
    for n in (3, 9, 40):
        for _ in range(5):
            xy = np.cumsum(rng.uniform(-0.8, 0.8, (n, 2)), axis=0)
            pts = xy.tolist()
            near = _neighbours(xy, pts, reach)
            for i in range(n):
                f = FollowerPlanner((*pts[i], 0.3), 1.0, 2.3, cfg, 0.2)
                motion = (*rng.uniform(-1.5, 1.5, 4), 0.0)
                a = f.desired_velocity(motion, [], near[i])
                b = f.desired_velocity(motion, [], pts[:i] + pts[i + 1:])
                assert a == b, (n, i)
