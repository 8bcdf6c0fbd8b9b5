"""Worlds nobody drew: seeded random scenarios in families, each feasible by construction.

``formation worlds FAMILY --seeds A-B --out DIR`` writes ``DIR/<family>-<seed>.toml``;
``python -m benchmarks.worlds`` runs them.  The same (family, seed) always gives the same
world.  Every world is drawn in a frame where the leader starts at the origin heading
+x toward a goal on the x axis, then turned about the origin by a random angle (so
nothing depends on an axis), and the robots start in their slots at rest.  The duration
is 3x the straight-line time at 0.5 m/s, plus 20 s.

Rules (what makes each feasible):

* ``clutter``: the paper's triangle (l = 2 m, psi = +-3 pi / 4); 6-14 discs of radius
  0.4-1.3 m, surfaces at least 3 m apart, every disc within 7.3 m of the start-goal
  line and its surface at least 3.5 m from the start and the goal.  Going round the
  whole field is always open, and every gap fits the triangle once it contracts to a
  column (1 m wide with the safety margin).
* ``passage``: a 40 m wall of overlapping discs across the start-goal line, with one gap
  1.5-4 m wide (surface to surface) 6 m either side of the line at most.  A column of
  robots (0.4 m bodies, 0.3 m margins) fits through every gap; going round the wall is
  open too.
* ``movers``: the paper's layout (paper-static's start, goal and three discs) plus 2-4
  discs (radius 0.3-0.8 m) moving at 0.1-0.35 m/s that cross the start-goal line about
  when the leader gets there.  No mover passes within 4 m of the goal (robots at rest
  there are not run over) or within 4 m of a robot's start in the first 15 s.
* ``team``: 5-7 robots, a V of two chains (followers of followers) or two files behind
  the leader (l 1.2-1.8 m); 4-8 discs as in ``clutter`` (surfaces at least 3.5 m apart,
  clear of the start and the goal by the formation's reach + 2 m).
* ``crossing``: the team (the paper's triangle, or a V of 5 with l = 1.5 m) starts
  2-8 m short of its goal and comes to rest there; then 1-3 discs (radius 0.3-0.8 m,
  0.1-0.35 m/s, any direction) cross it, each aimed at one robot's place at rest
  (within its radius + 0.2 m of it: standing, that robot is hit) once the team is at
  rest: when the team is due (the straight-line time at 0.45 m/s + 3 s) a mover is
  still 2.7-4.7 m beyond the formation's reach from the place it is aimed at, and no
  mover comes within 2 m of a robot's start before then.  The duration is 40 s after
  the last mover is 1.5 m clear of every robot's place.  A robot at rest must make way
  (formation.core.make_way); the world is feasible as long as each can: cross 1.6 m at
  its cruise speed after a turn, in the mover's 8 s look-ahead.
* ``chains``: a leader with two chains of followers of followers, depth 2-7
  (l = 1.5 m, psi = +-3 pi / 4), no obstacle; the goal 30-50 m away, the leader's first
  heading up to 60 degrees off it (it starts with a turn).
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .generate import to_toml
from .scenario import Scenario, parse

FAMILIES = ("clutter", "passage", "movers", "team", "chains", "crossing")
PAPER_BEARING = 3 * math.pi / 4


def _rot(theta: float):
    c, s = math.cos(theta), math.sin(theta)
    return lambda x, y: (c * x - s * y, s * x + c * y)


def _team(kind: str, n: int, sep: float) -> list[dict]:
    """Robot dicts in the local frame (leader at the origin heading +x), slots at rest."""
    robots = [{"id": 1, "role": "leader", "start": [0.0, 0.0, 0.0]}]
    pos = {1: (0.0, 0.0)}
    if kind == "triangle":
        for rid, side in ((2, -1), (3, 1)):
            robots.append({"id": rid, "role": "follower", "leader": 1,
                           "separation": sep, "bearing": side * PAPER_BEARING})
    elif kind == "v":            # two chains: each robot follows the one ahead on its wing
        ahead = {1: 1, -1: 1}
        for rid in range(2, n + 1):
            side = -1 if rid % 2 == 0 else 1
            robots.append({"id": rid, "role": "follower", "leader": ahead[side],
                           "separation": sep, "bearing": side * PAPER_BEARING})
            ahead[side] = rid
    elif kind == "files":        # two files: the first of each beside-behind, then in line
        ahead = {1: 1, -1: 1}
        for rid in range(2, n + 1):
            side = -1 if rid % 2 == 0 else 1
            first = ahead[side] == 1
            robots.append({"id": rid, "role": "follower", "leader": ahead[side],
                           "separation": sep,
                           "bearing": side * PAPER_BEARING if first else math.pi})
            ahead[side] = rid
    else:
        raise ValueError(kind)
    for r in robots[1:]:         # start in the slot (leader order = id order here)
        lx, ly = pos[r["leader"]]
        pos[r["id"]] = (lx + r["separation"] * math.cos(r["bearing"]),
                        ly + r["separation"] * math.sin(r["bearing"]))
    for r in robots:
        x, y = pos[r["id"]]
        r["start"] = [x, y, 0.0]
    return robots


def _reach(robots: list[dict]) -> float:
    return max(math.hypot(r["start"][0], r["start"][1]) for r in robots)


def _discs(rng, n: int, length: float, half_width: float, gap: float, clear: float,
           rmin: float = 0.4, rmax: float = 1.3) -> list[tuple[float, float, float]]:
    """n discs with x in the middle of the line, |y| + r <= half_width, surfaces at least
    ``gap`` apart and ``clear`` from the start (0, 0) and the goal (length, 0)."""
    out: list[tuple[float, float, float]] = []
    for _ in range(20000):
        if len(out) == n:
            break
        r = rng.uniform(rmin, rmax)
        x = rng.uniform(0.0, length)
        y = rng.uniform(-(half_width - r), half_width - r)
        if math.hypot(x, y) - r < clear or math.hypot(x - length, y) - r < clear:
            continue
        if all(math.hypot(x - a, y - b) - r - c >= gap for a, b, c in out):
            out.append((x, y, r))
    return out


def _movers(rng, length: float, robots: list[dict]) -> list[dict]:
    """2-4 discs crossing the start-goal line (local frame, along x) at 0.1-0.35 m/s about
    when the leader is there, none within 4 m of the goal or of a robot's start early on."""
    out: list[dict] = []
    for _ in range(int(rng.integers(2, 5))):
        for _try in range(1000):
            speed = rng.uniform(0.1, 0.35)
            s = rng.uniform(6.0, length - 6.0)           # where it crosses the line
            tc = s / 0.45 + rng.uniform(-8.0, 8.0)       # about when the leader is there
            ang = math.pi / 2 + rng.uniform(-math.pi / 4, math.pi / 4)
            ang *= 1 if rng.random() < 0.5 else -1
            vx, vy = speed * math.cos(ang), speed * math.sin(ang)
            r = rng.uniform(0.3, 0.8)
            x0, y0 = s - vx * tc, -vy * tc
            ts = np.linspace(0.0, 400.0, 4001)
            px, py = x0 + vx * ts, y0 + vy * ts
            if np.min(np.hypot(px - length, py)) - r < 4.0:
                continue
            early = ts <= 15.0
            if any(np.min(np.hypot(px[early] - rs["start"][0], py[early] - rs["start"][1])) - r < 4.0
                   for rs in robots):
                continue
            out.append({"center": [x0, y0], "radius": r, "velocity": [vx, vy]})
            break
    return out


def _crossers(rng, length: float, robots: list[dict]) -> tuple[list[dict], float]:
    """1-3 discs each aimed at one robot's place at rest at the goal (local frame), and
    the latest time one is still within 1.5 m of a place."""
    places = [(length + r["start"][0], r["start"][1]) for r in robots]
    due = length / 0.45 + 3.0
    reach = _reach(robots)
    out: list[dict] = []
    latest = due
    for _ in range(int(rng.integers(1, 4))):
        for _try in range(1000):
            px, py = places[int(rng.integers(len(places)))]
            r = rng.uniform(0.3, 0.8)
            speed = rng.uniform(0.1, 0.35)
            ang = rng.uniform(-math.pi, math.pi)
            vx, vy = speed * math.cos(ang), speed * math.sin(ang)
            off = rng.uniform(-(r + 0.2), r + 0.2)
            # when the team is due, still beyond the leader's field of it (the formation's
            # reach + 2.5 m influence): a mover that crosses the goal while the team
            # arrives is another case (it herds the leader, see the README)
            th = due + (r + reach + 2.7 + rng.uniform(0.0, 2.0)) / speed
            hx, hy = px - off * math.sin(ang), py + off * math.cos(ang)  # across its way
            x0, y0 = hx - vx * th, hy - vy * th
            ts = np.linspace(0.0, due, 200)
            mx, my = x0 + vx * ts, y0 + vy * ts
            if any(np.min(np.hypot(mx - rs["start"][0], my - rs["start"][1])) - r < 2.0
                   for rs in robots):
                continue
            out.append({"center": [x0, y0], "radius": r, "velocity": [vx, vy]})
            # until it is 1.5 m clear of every place (its way may cross more than one)
            ts = np.linspace(0.0, th + (r + reach + 4.0) / speed, 400)
            mx, my = x0 + vx * ts, y0 + vy * ts
            near = np.zeros(len(ts), dtype=bool)
            for qx, qy in places:
                near |= np.hypot(mx - qx, my - qy) < r + 1.5
            latest = max(latest, float(ts[near][-1]) if near.any() else th)
            break
    return out, latest


def _turn(robots: list[dict], obstacles: list[dict], heading: float, turn: float,
          length: float) -> None:
    """The team turned to the leader's first heading, then the world turned as a whole
    (the goal at ``length`` along the local x axis); coordinates rounded to 1e-6."""
    spin = _rot(heading)
    for r in robots:
        x, y = spin(r["start"][0], r["start"][1])
        r["start"] = [x, y, heading]
    to = _rot(turn)
    for r in robots:
        x, y = to(r["start"][0], r["start"][1])
        r["start"] = [round(x, 6), round(y, 6), round(math.remainder(r["start"][2] + turn, 2 * math.pi), 6)]
    gx, gy = to(length, 0.0)
    robots[0]["goal"] = [round(gx, 6), round(gy, 6)]
    for o in obstacles:
        x, y = to(*o["center"])
        o["center"] = [round(x, 6), round(y, 6)]
        o["radius"] = round(o["radius"], 6)
        if "velocity" in o:
            o["velocity"] = [round(v, 6) for v in to(*o["velocity"])]


def world(family: str, seed: int) -> Scenario:
    """The world ``family``-``seed`` (see the module docstring for the rules)."""
    if family not in FAMILIES:
        raise ValueError(f"unknown family {family!r} (one of {', '.join(FAMILIES)})")
    rng = np.random.default_rng([FAMILIES.index(family), int(seed)])
    turn = rng.uniform(-math.pi, math.pi)
    heading = 0.0                      # leader's first heading, relative to the goal line
    obstacles: list[dict] = []
    if family in ("clutter", "passage", "movers"):
        robots = _team("triangle", 3, 2.0)
    if family == "clutter":
        length = rng.uniform(24.0, 34.0)
        for x, y, r in _discs(rng, int(rng.integers(6, 15)), length, 7.3, 3.0, 3.5):
            obstacles.append({"center": [x, y], "radius": r})
    elif family == "passage":
        length = rng.uniform(22.0, 32.0)
        wx = length * rng.uniform(0.4, 0.6)
        width = rng.uniform(1.5, 4.0)
        gy = rng.uniform(-6.0, 6.0)
        r, step = 0.5, 0.8                 # overlapping discs: no leak between them
        ys = [gy + width / 2 + r + k * step for k in range(int(60 / step))]
        ys += [gy - width / 2 - r - k * step for k in range(int(60 / step))]
        obstacles += [{"center": [wx, y], "radius": r} for y in ys if abs(y) <= 20.0]
    elif family == "movers":
        # paper-static in the local frame: start (5, 5) -> goal (25, 25), 45 degrees
        length = 20.0 * math.sqrt(2)
        back = _rot(-math.pi / 4)
        for c in ((21.0, 14.0), (12.0, 12.0), (14.0, 21.0)):
            x, y = back(c[0] - 5.0, c[1] - 5.0)
            obstacles.append({"center": [x, y], "radius": 1.0})
        obstacles += _movers(rng, length, robots)
    elif family == "team":
        n = int(rng.integers(5, 8))
        robots = _team("v" if rng.random() < 0.5 else "files", n, rng.uniform(1.2, 1.8))
        length = rng.uniform(24.0, 34.0)
        for x, y, r in _discs(rng, int(rng.integers(4, 9)), length, 7.3, 3.5, _reach(robots) + 2.0):
            obstacles.append({"center": [x, y], "radius": r})
    elif family == "crossing":
        robots = _team("triangle", 3, 2.0) if rng.random() < 0.5 else _team("v", 5, 1.5)
        length = rng.uniform(2.0, 8.0)
        obstacles, latest = _crossers(rng, length, robots)
    elif family == "chains":
        depth = int(rng.integers(2, 8))
        robots = _team("v", 1 + 2 * depth, 1.5)
        length = rng.uniform(30.0, 50.0)
        heading = rng.uniform(-math.pi / 3, math.pi / 3)
    _turn(robots, obstacles, heading, turn, length)
    duration = round(3.0 * length / 0.5 + 20.0, 1)
    if family == "crossing":
        duration = round(latest + 40.0, 1)
    data = {"scenario": {"name": f"{family}-{seed}", "duration": duration, "seed": int(seed)},
            "robots": robots, "obstacles": obstacles}
    return parse(data, f"<world {family}-{seed}>")


def parse_seeds(text: str) -> list[int]:
    """'7' -> [7]; '0-49' -> [0, ..., 49]; '1,4,9-11' -> [1, 4, 9, 10, 11]."""
    out: list[int] = []
    for part in text.split(","):
        part = part.strip()
        a, sep, b = part.partition("-")
        if not a.isdigit() or (sep and not b.isdigit()):
            raise ValueError(f"seeds: {text!r} is not like 7, 0-49 or 1,4,9-11")
        lo, hi = int(a), int(b) if sep else int(a)
        if hi < lo:
            raise ValueError(f"seeds: {part!r} runs backwards")
        out += range(lo, hi + 1)
    return out


def write(family: str, seeds, out: Path) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for s in seeds:
        p = out / f"{family}-{s}.toml"
        p.write_text(to_toml(world(family, s)))
        paths.append(p)
    return paths


def cmd_worlds(args) -> int:
    from protocol.errors import UsageError

    from .cli import output_dir
    families = FAMILIES if args.family == "all" else (args.family,)
    if args.family != "all" and args.family not in FAMILIES:
        raise UsageError(f"worlds: unknown family {args.family!r} (one of {', '.join(FAMILIES)}, all)")
    try:
        seeds = parse_seeds(args.seeds)
    except ValueError as e:
        raise UsageError(str(e)) from None
    out = output_dir(args.out, Path("worlds"))
    n = 0
    for fam in families:
        n += len(write(fam, seeds, out))
    print(f"formation worlds: {n} scenario(s) in {out}/")
    return 0


def register_cli(sub) -> None:
    p = sub.add_parser("worlds", help="write seeded random worlds (scenario files) of a family")
    p.add_argument("family", help=f"{' | '.join(FAMILIES)} | all")
    p.add_argument("--seeds", default="0-9", help="e.g. 7, 0-49 or 1,4,9-11 (default 0-9)")
    p.add_argument("--out", default=None, help="directory (default worlds/)")
    p.set_defaults(func=cmd_worlds)
