"""Simulator speed: real-time factor of the lock-step simulator (``formation simulate``).

    python -m benchmarks.sim_speed [--sizes 3,10,50,200] [--duration 30]

Prints the paper scenario's real-time factor and that of generated V formations of N
robots, with the cost per robot-tick, so growth with N is visible.  The baseline of the
same run is the bare plant integration (no control), which bounds what the loop can do.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from formation import sim
from formation.core.dynamics import Plant
from formation.generate import v_formation
from formation.scenario import load

ROOT = Path(__file__).resolve().parents[1]


def plant_only_rtf(scn, seconds: float) -> float:
    plant = Plant.from_scenario(scn)
    dt = 1.0 / scn.control["rate_hz"]
    tau = np.zeros((plant.n, 2))
    steps = int(seconds / dt)
    t0 = time.perf_counter()
    for k in range(steps):
        plant.step(tau, dt, k * dt)
    return steps * dt / (time.perf_counter() - t0)


def measure(scn, duration: float) -> dict:
    result = sim.run(scn, max_time=duration)
    n = len(scn.robots)
    return {"robots": n, "sim_time": result.sim_time, "wall_time": result.wall_time,
            "real_time_factor": result.sim_time / result.wall_time,
            "us_per_robot_tick": 1e6 * result.wall_time / (result.ticks * n),
            "plant_only_rtf": plant_only_rtf(scn, min(duration, 10.0))}


def run(sizes=(3, 10, 50, 200), duration: float = 30.0) -> dict:
    rows = {"paper-static": measure(load(ROOT / "scenarios" / "paper-static.toml"), 120.0)}
    for n in sizes:
        rows[f"v-formation-{n}"] = measure(v_formation(n, duration=duration), duration)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="3,10,50,200")
    ap.add_argument("--duration", type=float, default=30.0, help="simulated seconds per size")
    ap.add_argument("--json", help="also write the rows to this JSON file")
    args = ap.parse_args(argv)
    rows = run(tuple(int(s) for s in args.sizes.split(",")), args.duration)
    print(f"{'scenario':<18} {'robots':>6} {'sim s':>7} {'wall s':>7} {'RTF':>8} "
          f"{'us/robot-tick':>14} {'plant-only RTF':>15}")
    for name, r in rows.items():
        print(f"{name:<18} {r['robots']:>6} {r['sim_time']:>7.1f} {r['wall_time']:>7.2f} "
              f"{r['real_time_factor']:>7.1f}x {r['us_per_robot_tick']:>14.1f} "
              f"{r['plant_only_rtf']:>14.0f}x")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
