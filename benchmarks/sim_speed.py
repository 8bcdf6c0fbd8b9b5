"""Simulator speed: real-time factor of the lock-step simulator (``formation simulate``).

    python -m benchmarks.sim_speed [--sizes 3,10,50,200] [--duration 30] [--split]

Prints the paper scenario's real-time factor and that of generated V formations of N
robots, with the cost per robot-tick, so growth with N is visible.  The baseline of the
same run is the bare plant integration (no control), which bounds what the loop can do;
``sim/plant`` is the simulator's cost per robot-tick over the plant's (issue 14's bar: at
most 2x at 3 and at 50 robots).  ``--split`` also times every ``Agent.step`` (the core)
and prints the rest of the simulator's cost per robot-tick (its plant, estimates, links,
checks and records) over the plant's: what is left if the core cost nothing.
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


class CoreTimer:
    """Agent.step timed while in use (``with CoreTimer() as ct``: ``ct.seconds`` inside
    the core); the wrapper's own call is counted with the core, so the rest is not
    understated."""

    def __enter__(self) -> "CoreTimer":
        from formation.core.agent import Agent
        self.seconds, self._cls, self._step = 0.0, Agent, Agent.step
        step, clock = self._step, time.perf_counter

        def timed(agent, *args, **kwargs):
            t0 = clock()
            try:
                return step(agent, *args, **kwargs)
            finally:
                self.seconds += clock() - t0
        Agent.step = timed
        return self

    def __exit__(self, *exc) -> None:
        self._cls.step = self._step


def measure(scn, duration: float, split: bool = False) -> dict:
    n = len(scn.robots)
    if split:
        with CoreTimer() as ct:
            result = sim.run(scn, max_time=duration)
    else:
        result = sim.run(scn, max_time=duration)
    rtf_plant = plant_only_rtf(scn, min(duration, 10.0))
    per = 1e6 / (result.ticks * n)
    plant_us = 1e6 / (rtf_plant * scn.control["rate_hz"] * n)
    row = {"robots": n, "sim_time": result.sim_time, "wall_time": result.wall_time,
           "real_time_factor": result.sim_time / result.wall_time,
           "us_per_robot_tick": per * result.wall_time,
           "plant_only_rtf": rtf_plant, "plant_us_per_robot_tick": plant_us,
           "sim_over_plant": per * result.wall_time / plant_us}
    if split:
        row["core_us_per_robot_tick"] = per * ct.seconds
        row["rest_us_per_robot_tick"] = per * (result.wall_time - ct.seconds)
        row["rest_over_plant"] = row["rest_us_per_robot_tick"] / plant_us
    return row


def run(sizes=(3, 10, 50, 200), duration: float = 30.0, split: bool = False) -> dict:
    rows = {"paper-static": measure(load(ROOT / "scenarios" / "paper-static.toml"), 120.0, split)}
    for n in sizes:
        rows[f"v-formation-{n}"] = measure(v_formation(n, duration=duration), duration, split)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.sim_speed", description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="3,10,50,200")
    ap.add_argument("--duration", type=float, default=30.0, help="simulated seconds per size")
    ap.add_argument("--json", help="also write the rows to this JSON file")
    ap.add_argument("--split", action="store_true",
                    help="time the core apart: the rest of the simulator's cost over the plant's")
    args = ap.parse_args(argv)
    try:
        sizes = tuple(int(s) for s in args.sizes.split(","))
    except ValueError:
        ap.error(f"--sizes: comma-separated robot counts, got {args.sizes!r}")
    if any(n < 2 for n in sizes) or not args.duration > 0:
        ap.error("--sizes: at least 2 robots each; --duration > 0")
    rows = run(sizes, args.duration, args.split)
    extra = f" {'core us':>8} {'rest us':>8} {'rest/plant':>10}" if args.split else ""
    print(f"{'scenario':<18} {'robots':>6} {'sim s':>7} {'wall s':>7} {'RTF':>8} "
          f"{'us/robot-tick':>14} {'plant-only RTF':>15} {'plant us':>9} {'sim/plant':>9}" + extra)
    for name, r in rows.items():
        extra = (f" {r['core_us_per_robot_tick']:>8.1f} {r['rest_us_per_robot_tick']:>8.1f} "
                 f"{r['rest_over_plant']:>9.1f}x" if args.split else "")
        print(f"{name:<18} {r['robots']:>6} {r['sim_time']:>7.1f} {r['wall_time']:>7.2f} "
              f"{r['real_time_factor']:>7.1f}x {r['us_per_robot_tick']:>14.1f} "
              f"{r['plant_only_rtf']:>14.0f}x {r['plant_us_per_robot_tick']:>9.2f} "
              f"{r['sim_over_plant']:>8.1f}x" + extra)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
