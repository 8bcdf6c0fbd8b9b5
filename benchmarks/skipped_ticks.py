"""Skipped control ticks, measured in the lock-step simulator.

    python -m benchmarks.skipped_ticks [SCENARIO] [--duration S]

A robot process that overruns skips deadlines, and the plant holds its last torque until
the next command.  Here (``formation.sim.run(skip=...)``) every robot either skips each
tick with probability p or computes only every m-th tick, and the followers' formation
error rms (formation.metrics: distance to the l-psi slot of the leader's true pose,
eq. 22) and the largest speed are printed for the sliding-mode controller as built
(feedback scaled by nominal_dt / dt on a late tick, formation.core.sliding_mode) against
the same controller without that scaling, in the same run.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from formation import sim
from formation.metrics import compute_metrics
from formation.scenario import ScenarioError, load

ROOT = Path(__file__).resolve().parents[1]
CASES = (("every tick", 0.0, 1), ("skip p=0.1", 0.1, 1), ("skip p=0.3", 0.3, 1),
         ("every 2nd", 0.0, 2), ("every 3rd", 0.0, 3), ("every 4th", 0.0, 4))


def _controller_only(agent) -> None:
    """This benchmark measures the controller under skipped ticks, so the overload
    monitor (which would stop an agent that misses this many) and the hold guard (which
    bounds the swing of an unscaled controller near the speed limit,
    formation.core.hold_guard) are switched off."""
    agent.overload.min_late = 1 << 30
    agent.smc.guard = None


def _unscaled(agent) -> None:
    _controller_only(agent)
    agent.smc.nominal_dt = None


def run(scn, p: float = 0.0, every: int = 1, seed: int = 1, duration: float = 60.0,
        scaled: bool = True) -> dict:
    """Formation error rms per follower (m) and the largest |v| of any robot (m/s)."""
    rng = np.random.default_rng(seed)

    def skip(k, rid):
        return bool(k % every) or (p > 0.0 and rng.random() < p)

    r = sim.run(scn, max_time=duration, skip=skip,
                configure=_controller_only if scaled else _unscaled)
    m = compute_metrics(scn, r.cols, r.wall_time)
    rms = {int(rid): v["formation_error_rms"] for rid, v in m["robots"].items() if v["role"] == "follower"}
    return {"formation_rms": rms, "v_max": float(np.abs(r.cols["v"]).max())}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.skipped_ticks")
    ap.add_argument("scenario", nargs="?", default=str(ROOT / "scenarios" / "paper-static.toml"))
    ap.add_argument("--duration", type=float, default=60.0)
    args = ap.parse_args(argv)
    try:
        scn = load(args.scenario)
    except ScenarioError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"{scn.name}, {args.duration:g} s, max_speed {scn.planner['max_speed']} m/s")
    print(f"{'ticks':<12} {'formation rms (m), scaled':>27} {'unscaled':>18} {'ratio':>6} "
          f"{'v max scaled / unscaled':>24}")
    for label, p, every in CASES:
        a = run(scn, p, every, duration=args.duration)
        b = run(scn, p, every, duration=args.duration, scaled=False)
        ra, rb = max(a["formation_rms"].values()), max(b["formation_rms"].values())
        print(f"{label:<12} {ra:>27.4f} {rb:>18.4f} {rb / ra:>5.1f}x "
              f"{a['v_max']:>14.2f} / {b['v_max']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
