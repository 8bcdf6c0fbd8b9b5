"""formation.core.guide: the navigation function the leader falls back on in a local minimum."""
import math

import numpy as np
import pytest

from formation.core.guide import NavigationField


def descend(nav, x, y, steps=400):
    pts = [(x, y)]
    for _ in range(steps):
        x, y = nav.carrot(x, y, 0.5)
        pts.append((x, y))
        if math.dist((x, y), nav.goal) < 1e-9:
            break
    return pts


def wall(gap_y, width, x=10.0, r=0.5, step=0.8):
    ys = [gap_y + width / 2 + r + k * step for k in range(40)]
    ys += [gap_y - width / 2 - r - k * step for k in range(40)]
    return [(x, y, r) for y in ys]


@pytest.mark.parametrize("width", [1.5, 2.0, 3.0])
@pytest.mark.parametrize("gap_y", [-4.0, 0.0, 3.3])
def test_descent_goes_through_the_gap_and_keeps_clear(width, gap_y):
    discs = wall(gap_y, width)
    nav = NavigationField((0.0, 0.0), (20.0, 0.0), discs, narrow=0.6, wide=1.9)
    assert nav.reachable
    pts = descend(nav, 0.0, 0.0)
    assert math.dist(pts[-1], (20.0, 0.0)) < 1e-9
    crossing = [p for p in pts if abs(p[0] - 10.0) < 0.3]
    assert crossing and all(abs(p[1] - gap_y) < width / 2 for p in crossing)
    for px, py in pts:
        assert min(math.hypot(px - cx, py - cy) - r for cx, cy, r in discs) >= 0.6 - 0.25


def test_a_closed_wall_is_unreachable():
    discs = [(10.0, y, 0.5) for y in np.arange(-30.0, 30.0, 0.8)]
    nav = NavigationField((0.0, 0.0), (20.0, 0.0), discs, narrow=0.6, wide=1.9)
    assert not nav.reachable


def test_cost_to_go_falls_along_the_descent():
    rng = np.random.default_rng(3)
    discs = [(rng.uniform(3, 17), rng.uniform(-6, 6), rng.uniform(0.4, 1.3)) for _ in range(10)]
    nav = NavigationField((0.0, 0.0), (20.0, 0.0), discs, narrow=0.6, wide=1.9)
    pts = descend(nav, 0.0, 0.0)
    vals = [nav.value(*p) for p in pts]
    assert all(b <= a + 1e-9 for a, b in zip(vals, vals[1:]))
