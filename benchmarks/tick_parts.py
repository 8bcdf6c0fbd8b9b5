"""What the robot's tick costs without its core or its records, against the floor process.

    python -m benchmarks.tick_parts [--size 12] [--duration 30] [--rounds 2]
                                    [--variants full,records,core,core+records] [--json FILE]

Each round runs benchmarks.scale's V formation of ``--size`` robots once per variant
(the order turned by one every round, so no variant always runs first), the floor process
and the bare loop alongside as in benchmarks.scale, and prints per run the CPU per robot
process by thread, the floor's, and their ratio (issue 14's bar: at most 2x at N = 12):

* ``full``: the robot process as it is;
* ``records``: without its records (no per-tick row, MCAP message or pose age);
* ``core``: the core (Agent.step) on one tick in benchmarks/tick_skip's CORE_EVERY, its
  output repeated on the others;
* ``core+records``: both left out: what the robot's I/O alone (CAN feedback and torque,
  estimator, axes, leader input, pose exchange, status) costs.

The parts are left out by benchmarks/tick_skip/sitecustomize.py, loaded at start-up by the
launch's processes (that folder first on their PYTHONPATH) and inert without
``FORMATION_TICK_SKIP``: the product's code has no switch for it.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

from benchmarks import scale

HERE = Path(__file__).resolve().parent
VARIANTS = {"full": "", "records": "records", "core": "core", "core+records": "core,records"}


def run_variant(name: str, size: int, duration: float, out: Path) -> dict:
    saved = {k: os.environ.get(k) for k in ("FORMATION_TICK_SKIP", "PYTHONPATH")}
    try:
        if VARIANTS[name]:
            os.environ["FORMATION_TICK_SKIP"] = VARIANTS[name]
            os.environ["PYTHONPATH"] = os.pathsep.join(
                p for p in (str(HERE / "tick_skip"), saved["PYTHONPATH"]) if p)
        else:
            os.environ.pop("FORMATION_TICK_SKIP", None)
        return scale.run_size(size, duration, out)
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def line(name: str, r: dict) -> str:
    """benchmarks.scale's table row of the run, after the variant, with the bare loop's
    overruns."""
    b = r.get("bare_loop_alongside") or {}
    return f"| {name} {scale.table_lines([r])[2]} {b.get('overruns')} |"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=12, help="robots (a V formation)")
    ap.add_argument("--duration", type=float, default=30.0, help="seconds per run")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--out", help="directory for the launch runs (default: a temporary one)")
    ap.add_argument("--json", help="also write the runs here")
    args = ap.parse_args(argv)
    names = [v.strip() for v in args.variants.split(",") if v.strip()]
    bad = [v for v in names if v not in VARIANTS]
    if bad or not names or args.size < 2 or args.rounds < 1 or not args.duration >= 5.0:
        print(f"python -m benchmarks.tick_parts: error: --variants from {', '.join(VARIANTS)}; --size >= 2, --rounds >= 1, "
              f"--duration >= 5" + (f" (unknown: {', '.join(bad)})" if bad else ""), file=sys.stderr)
        return 2
    base = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="bench-tick-parts-"))
    print(f"N = {args.size}, {args.duration:g} s a run, {args.rounds} round(s); runs in {base}")
    head, rule = scale.table_lines([])
    print(f"| variant {head} bare loop overruns |")
    print(f"| --- {rule} --- |")
    runs: list[dict] = []
    for k in range(args.rounds):
        order = names[k % len(names):] + names[:k % len(names)]
        for name in order:
            r = run_variant(name, args.size, args.duration, base / f"r{k}-{name.replace('+', '-')}")
            runs.append({"variant": name, "round": k, **r})
            print(line(name, r), flush=True)
    print("robot / floor by variant (each run):")
    for name in names:
        ratios = [r.get("cpu_robot_over_floor") for r in runs if r["variant"] == name]
        print(f"  {name:<13} " + " ".join(scale._f(x, "{:.2f}x") for x in ratios))
    if args.json:
        Path(args.json).write_text(json.dumps(runs, indent=2, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
