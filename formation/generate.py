"""Generated scenarios: an N-robot V formation (two chains behind one leader).

Used by the benchmarks for scale; the same dict could be written out as TOML.
"""
from __future__ import annotations

import math

from .scenario import Scenario, parse


def v_formation(n: int, separation: float = 1.0, duration: float = 60.0,
                obstacles: bool = True) -> Scenario:
    """Leader at the origin heading +x toward (40, 0); followers in two chains (left and
    right wings), each robot following the one ahead of it at ``separation``, bearing
    +-135 degrees."""
    if n < 1:
        raise ValueError("n >= 1")
    bearing = 3 * math.pi / 4
    robots = [{"id": 1, "role": "leader", "start": [0.0, 0.0, 0.0], "goal": [40.0, 0.0]}]
    ahead = {1: 1, -1: 1}
    pos = {1: (0.0, 0.0)}
    for k in range(2, n + 1):
        side = 1 if k % 2 == 0 else -1
        lead = ahead[side]
        lx, ly = pos[lead]
        x = lx + separation * math.cos(side * bearing)
        y = ly + separation * math.sin(side * bearing)
        robots.append({"id": k, "role": "follower", "leader": lead, "start": [x, y, 0.0],
                       "separation": separation, "bearing": side * bearing})
        pos[k] = (x, y)
        ahead[side] = k
    data = {
        "scenario": {"name": f"v-formation-{n}", "duration": duration, "seed": 0},
        "robots": robots,
        "obstacles": [{"center": [25.0, 12.0], "radius": 1.0},
                      {"center": [25.0, -12.0], "radius": 1.0}] if obstacles else [],
    }
    return parse(data, f"<v-formation-{n}>")
