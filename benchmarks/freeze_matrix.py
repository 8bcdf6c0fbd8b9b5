"""Freeze every robot of a scenario, one at a time, for each of several durations, through
`formation launch` (SIGSTOP, SIGCONT after the duration, as a [[process_faults]] plan).

    python -m benchmarks.freeze_matrix [SCENARIO] [--at S] [--durations 0.5,1,2,3,5,10]
                                        [--robots 1,2,3] [--out DIR]

Prints per run: the exit status, collisions, envelope violations, the worst |v| and |w|
against the robot's limits (true state), and the worst time a follower took to be back
within 0.1 m of its slot after SIGCONT (formation.campaign.judge, the campaign's
verdict); writes DIR/freeze_matrix.json.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from formation.campaign import run_launch
from formation.scenario import ScenarioError, load

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.freeze_matrix")
    ap.add_argument("scenario", nargs="?", default=str(ROOT / "scenarios" / "paper-static.toml"))
    ap.add_argument("--at", type=float, default=15.0)
    ap.add_argument("--durations", default="0.5,1,2,3,5,10")
    ap.add_argument("--robots", default=None)
    ap.add_argument("--out", default="results/freeze-matrix")
    args = ap.parse_args(argv)
    try:
        scn = load(args.scenario)
        durations = [float(x) for x in args.durations.split(",")]
        robots = ([int(x) for x in args.robots.split(",")] if args.robots
                  else [r.id for r in scn.robots])
    except (ScenarioError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out = Path(args.out)
    rows = []
    print(f"{'robot':>5} {'freeze':>7} {'rc':>3} {'coll':>5} {'env':>4} {'v/lim':>6} "
          f"{'back_s':>7} {'ok':>4}")
    for rid in robots:
        for d in durations:
            plan = {"run": len(rows), "class": "stop", "target": rid, "at": args.at,
                    "duration": d, "end": args.at + d}
            r = run_launch(args.scenario, plan, out / f"robot{rid}-{d:g}s", None, 1.0)
            rows.append(r)
            back = r.get("worst_back_in_slot")
            print(f"{rid:>5} {d:>6g}s {r.get('rc'):>3} {r.get('collisions', '-'):>5} "
                  f"{r.get('envelope_violations', '-'):>4} {r.get('worst_limit_ratio', 0):>6.2f} "
                  f"{'-' if back is None else f'{back:.2f}':>7} {'yes' if r['ok'] else 'NO':>4}",
                  flush=True)
    out.mkdir(parents=True, exist_ok=True)
    (out / "freeze_matrix.json").write_text(json.dumps(rows, indent=1) + "\n")
    bad = sum(not r["ok"] for r in rows)
    print(f"{len(rows) - bad} of {len(rows)} freezes passed -> {out / 'freeze_matrix.json'}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
