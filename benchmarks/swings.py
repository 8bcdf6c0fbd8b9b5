"""Torque swings: how often the wheels bang between their torque limits, in the simulator.

    python -m benchmarks.swings [--seeds 0-9] [--families clutter,movers] [--jobs 2]
                                [--out results/swings]

A reference whose acceleration swings from tick to tick (a cap that depends on the speed
it caps; a slot velocity taken from a leader's measured ripple) makes the sliding-mode
controller's torques change sign tick by tick (formation.core.ramp).  Per scene (the
paper's four, tests/vm/vm-short.toml and the worlds of formation.worlds for each seed),
printed for the references as they are and, in the same run, with their jerk unbounded
(the baseline: acceleration-bounded only, as before formation.core.ramp):

* sign changes / s: large (|tau| > 0.2 N m) torque sign changes per second of the
  busiest wheel;
* run: the longest stretch of them on consecutive ticks (a limit cycle is a long run;
  the ring after a step in the reference's acceleration is 1 to a few);
* swing: the longest run of the reference's acceleration changing direction every tick.

A scene with a run of RUN ticks or more with the ramps on makes the command exit 1.
"""
from __future__ import annotations

import argparse
import json
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from formation import sim, worlds
from formation.scenario import load

ROOT = Path(__file__).resolve().parents[1]
FILES = ("scenarios/paper-static.toml", "scenarios/paper-dynamic-slow.toml",
         "scenarios/paper-dynamic-fast.toml", "scenarios/trap.toml", "tests/vm/vm-short.toml")
BIG = 0.2                # N m
RUN = 10                 # consecutive ticks of sign changes that count as a limit cycle
UNBOUNDED = 1e9          # jerk of the baseline


def scene(name: str):
    if name.endswith(".toml"):
        return load(ROOT / name)
    family, _, seed = name.rpartition("-")
    return worlds.world(family, int(seed))


def _longest(flags) -> int:
    best = cur = 0
    for f in flags:
        cur = cur + 1 if f else 0
        best = max(best, cur)
    return best


def swing_run(values, dt: float, floor: float = 0.1) -> int:
    """The longest run of ticks on which the reference's acceleration changes direction,
    counting only changes above ``floor`` (m/s^2 or rad/s^2) a tick."""
    j = np.diff(np.diff(np.asarray(values, dtype=float)) / dt)
    return _longest((j[1:] * j[:-1] < 0) & (np.minimum(abs(j[1:]), abs(j[:-1])) > floor))


def measure(name: str, ramped: bool) -> dict:
    """One lock-step run of ``name``: the figures of the module docstring."""
    scn = scene(name)
    refs: dict = {}

    def configure(agent) -> None:
        planner = agent.planner
        if not ramped:
            _unbound(planner)
        step, rec = planner.step, refs.setdefault(agent.id, [])

        def recorded(*args, **kw):
            out = step(*args, **kw)
            rec.append(out[3:5])
            return out
        planner.step = recorded
    r = sim.run(scn, configure=configure)
    c = r.cols
    dt = 1.0 / scn.control["rate_hz"]
    changes = run = 0
    for rid in set(c["robot"].tolist()):
        mine = c["robot"] == rid
        for tau in (c["tau_right"][mine], c["tau_left"][mine]):
            big = np.abs(tau) > BIG
            s = np.sign(tau)
            events = big[1:] & big[:-1] & (s[1:] != s[:-1])
            changes = max(changes, int(events.sum()))
            run = max(run, _longest(events))
    swing = max(max(swing_run(np.asarray(v)[:, 0], dt), swing_run(np.asarray(v)[:, 1], dt))
                for v in refs.values())
    return {"scene": name, "ramped": ramped, "per_s": changes / max(r.sim_time, dt),
            "run": run, "swing": swing}


def _unbound(planner) -> None:
    """The baseline: this planner's ramps with unbounded jerk (acceleration-bounded only)."""
    planner.angular_jerk = UNBOUNDED
    if hasattr(planner, "jerk"):                  # the leader's speed has no jerk bound
        planner.jerk = UNBOUNDED


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.swings")
    ap.add_argument("--seeds", default="0-9")
    ap.add_argument("--families", default=",".join(worlds.FAMILIES))
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--out", default=str(ROOT / "results" / "swings"))
    args = ap.parse_args(argv)
    try:
        seeds = worlds.parse_seeds(args.seeds)
        families = [f.strip() for f in args.families.split(",") if f.strip()]
        unknown = [f for f in families if f not in worlds.FAMILIES]
        if unknown:
            raise ValueError(f"unknown family {unknown[0]!r} (one of {', '.join(worlds.FAMILIES)})")
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    names = list(FILES) + [f"{f}-{s}" for f in families for s in seeds]
    jobs = [(n, ramped) for n in names for ramped in (True, False)]
    rows = []
    with ProcessPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        for i, row in enumerate(pool.map(measure, *zip(*jobs)), 1):
            rows.append(row)
            print(f"\r  {i}/{len(jobs)} runs", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    print(f"{'scene':<36} {'sign changes / s':>18} {'run':>11} {'swing':>11}"
          "   (ramped / jerk unbounded)")
    bad = 0
    for n in names:
        a = next(r for r in rows if r["scene"] == n and r["ramped"])
        b = next(r for r in rows if r["scene"] == n and not r["ramped"])
        bad += a["run"] >= RUN
        print(f"{n:<36} {a['per_s']:>8.2f} / {b['per_s']:<7.2f} {a['run']:>4} / {b['run']:<4} "
              f"{a['swing']:>4} / {b['swing']:<4}")
    for ramped in (True, False):
        mine = [r for r in rows if r["ramped"] == ramped]
        print(f"{'ramped' if ramped else 'jerk unbounded':<16} worst {max(r['per_s'] for r in mine):.2f}"
              f" sign changes / s, longest run {max(r['run'] for r in mine)}, scenes with a "
              f"run >= {RUN}: {sum(r['run'] >= RUN for r in mine)} of {len(mine)}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "swings.json").write_text(json.dumps(rows, indent=1))
    print(f"wrote {out / 'swings.json'}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
