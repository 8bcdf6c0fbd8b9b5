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


def to_toml(scn: Scenario) -> str:
    """A scenario (e.g. from :func:`v_formation`) as a TOML document that
    :func:`formation.scenario.load` reads back to an equal scenario (every section written
    out in full; None values omitted, as absent keys)."""
    def val(v) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float)):
            if isinstance(v, float) and not math.isfinite(v):
                raise ValueError(f"non-finite value {v!r}")
            return repr(v)
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(val(x) for x in v) + "]"
        raise TypeError(f"cannot write {type(v).__name__} to TOML")

    def table(d: dict) -> list[str]:
        return [f"{k} = {val(v)}" for k, v in d.items() if v is not None]

    sections = {"scenario": {"name": scn.name, "duration": scn.duration, "seed": scn.seed},
                "robot": scn.robot, "plant": scn.plant, "control": scn.control,
                "planner": scn.planner, "follower": scn.follower,
                **{k: v for k, v in scn.extra.items() if isinstance(v, dict)}}
    lines: list[str] = []
    for name, d in sections.items():
        lines += [f"[{name}]", *table(d), ""]
    arrays = {"robots": [vars(r) for r in scn.robots],
              "obstacles": [vars(o) for o in scn.obstacles],
              **{k: list(v) for k, v in scn.extra.items() if isinstance(v, tuple)}}
    for name, items in arrays.items():
        for it in items:
            lines += [f"[[{name}]]", *table(dict(it)), ""]
    return "\n".join(lines)


def cut(path, duration: float, out_dir) -> "Path":
    """The scenario file ``path`` ending at ``duration`` s, written as ``out_dir/<its name>``
    (the tests' shorter runs of a scene)."""
    import dataclasses
    from pathlib import Path

    from .scenario import load
    p = Path(out_dir) / Path(path).name
    p.write_text(to_toml(dataclasses.replace(load(path), duration=float(duration))))
    return p
