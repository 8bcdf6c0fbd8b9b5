"""Random starvation plans: robots that stop commanding for a while, in the simulator.

    python -m benchmarks.starvation [--seeds 0-19] [--scenes paper-static,team] [--jobs 2]
                                    [--duration 40] [--out results/starvation]

A robot process starved of CPU (or frozen, or whose frames are lost) sends no torque for
a burst of ticks; its axes hold the last command until their watchdog expires
([plant] watchdog_timeout) and then brake.  Each draw starves every robot at its own
random rate over the whole run (``formation campaign``'s ``bursts`` class), so some
bursts end before the watchdog and some after.  The overload monitor
is on, as in the processes.  Scenes: the paper's four and the first world of each
generated family (formation.worlds), or those named with --scenes.

Printed per scene: draws, envelope violations (|v| or |w| of the true state above its
role's limit + 10 %), collisions, halts, and the largest true speed over its limit, with
the hold guard (formation.core.hold_guard) and without it, in the same run.  A draw
that breaks a limit with the guard makes the command exit 1.
"""
from __future__ import annotations

import argparse
import json
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from formation import sim, worlds
from formation.campaign import BURST_MAX, BURST_RATE, log_uniform, bursts
from formation.metrics import compute_metrics
from formation.scenario import load

ROOT = Path(__file__).resolve().parents[1]
PAPER = ("paper-static", "paper-dynamic-slow", "paper-dynamic-fast", "trap")


def plan(scn, seed: int, duration: float):
    """skip(k, robot_id) for formation.sim.run: every robot starved in bursts at its own
    rate (formation.campaign's ``bursts`` class) over the whole run."""
    rng = np.random.default_rng(seed)
    rates = {r.id: log_uniform(rng, *BURST_RATE) for r in scn.robots}
    rate_hz = scn.control["rate_hz"]
    return bursts(rates, 0, int(round(duration * rate_hz)), rng)


def _unguarded(agent) -> None:
    agent.smc.guard = None


def scene(name: str):
    if name in PAPER:
        return load(ROOT / "scenarios" / f"{name}.toml")
    family, _, seed = name.partition("-")
    return worlds.world(family, int(seed or 0))


def draw(name: str, seed: int, duration: float, guarded: bool) -> dict:
    scn = scene(name)
    r = sim.run(scn, max_time=duration, skip=plan(scn, seed, duration),
                configure=None if guarded else _unguarded)
    m = compute_metrics(scn, r.cols, r.wall_time)
    over = 0.0
    for spec in scn.robots:
        sec = scn.planner if spec.role == "leader" else scn.follower
        over = max(over, m["robots"][str(spec.id)]["max_speed"] / sec["max_speed"])
    halts = len(r.halted)
    return {"scene": name, "seed": seed, "guarded": guarded,
            "violations": m["envelope_violations"], "collisions": m["collisions"],
            "halts": halts, "speed_over_limit": over}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.starvation")
    ap.add_argument("--seeds", default="0-19")
    ap.add_argument("--scenes", default=",".join(PAPER + tuple(f"{f}-0" for f in worlds.FAMILIES)))
    ap.add_argument("--duration", type=float, default=40.0)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--out", default=str(ROOT / "results" / "starvation"))
    args = ap.parse_args(argv)
    try:
        seeds = worlds.parse_seeds(args.seeds)
        names = [s.strip() for s in args.scenes.split(",") if s.strip()]
        for n in names:
            scene(n)
    except (ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    jobs = [(n, s, args.duration, g) for n in names for s in seeds for g in (True, False)]
    rows = []
    with ProcessPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        for i, row in enumerate(pool.map(draw, *zip(*jobs)), 1):
            rows.append(row)
            print(f"\r  {i}/{len(jobs)} draws", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    print(f"{len(seeds)} draws per scene, bursts of 1-{BURST_MAX - 1} missed ticks starting "
          f"with p = {BURST_RATE[0]:g}-{BURST_RATE[1]:g} a tick, {args.duration:g} s")
    print(f"{'scene':<20} {'violations guard / none':>24} {'collisions':>12} "
          f"{'halts':>10} {'max v / limit':>16}")
    bad = 0
    for n in names:
        g = [r for r in rows if r["scene"] == n and r["guarded"]]
        u = [r for r in rows if r["scene"] == n and not r["guarded"]]
        vg, vu = sum(r["violations"] for r in g), sum(r["violations"] for r in u)
        cg, cu = sum(r["collisions"] for r in g), sum(r["collisions"] for r in u)
        bad += vg
        hg, hu = sum(r["halts"] for r in g), sum(r["halts"] for r in u)
        print(f"{n:<20} {vg:>12} / {vu:<10} {cg:>5} / {cu:<5} {hg:>4} / {hu:<4} "
              f"{max(r['speed_over_limit'] for r in g):>7.2f} / "
              f"{max(r['speed_over_limit'] for r in u):.2f}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "starvation.json").write_text(json.dumps(rows, indent=1))
    print(f"wrote {out / 'starvation.json'}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
