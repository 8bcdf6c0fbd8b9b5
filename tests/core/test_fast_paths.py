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


def _trail_point_plain(pts, x, y, theta, dist):
    """Trail.point as it was written first: the heading of every segment walked."""
    import math
    px, py, left, heading = x, y, dist, theta
    for qx, qy in reversed(pts):
        seg = math.hypot(px - qx, py - qy)
        if seg < 1e-9:
            continue
        heading = math.atan2(py - qy, px - qx)
        if seg >= left:
            f = left / seg
            return px + f * (qx - px), py + f * (qy - py), heading
        left -= seg
        px, py = qx, qy
    return px - left * math.cos(heading), py - left * math.sin(heading), heading


def test_trail_point_takes_one_heading_and_gives_the_plain_walks_point():
    from formation.core.trail import Trail
    rng = np.random.default_rng(11)
    for _ in range(300):
        tr = Trail()
        x, y, th = rng.uniform(-5, 5, 3)
        for _ in range(int(rng.integers(0, 120))):
            th += rng.normal(0, 0.2)
            x, y = x + 0.06 * np.cos(th), y + 0.06 * np.sin(th)
            tr.add(float(x), float(y))
            if rng.random() < 0.05:
                tr.pts.append(tr.pts[-1])                  # a repeated point (no heading)
        qx, qy, qth = (float(v) for v in rng.uniform(-5, 5, 3))
        for dist in (0.0, float(rng.uniform(0, 3)), float(rng.uniform(3, 12))):
            assert tr.point(qx, qy, qth, dist) == _trail_point_plain(tr.pts, qx, qy, qth, dist)
