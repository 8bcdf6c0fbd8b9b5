"""Skipped control ticks, measured in the lock-step simulator.

    python -m benchmarks.skipped_ticks [SCENARIO] [--duration S]

A robot process that overruns skips deadlines, and the plant holds its last torque until
the next command.  Here every robot either skips each tick with probability p (its torque
stays applied) or computes only every m-th tick, and the followers' formation error
(distance to the l-psi slot of the leader's true pose, eq. 22) and the largest speed are
printed for the sliding-mode controller as built (feedback scaled by nominal_dt / dt on a
late tick, formation.core.sliding_mode) against the same controller without that scaling,
in the same run.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from formation import sim
from formation.core.agent import Agent, State
from formation.core.dynamics import Plant
from formation.core.world import Obstacles, obstacle_rows
from formation.metrics import slot_positions
from formation.scenario import ScenarioError, load

ROOT = Path(__file__).resolve().parents[1]
CASES = (("every tick", 0.0, 1), ("skip p=0.1", 0.1, 1), ("skip p=0.3", 0.3, 1),
         ("every 2nd", 0.0, 2), ("every 3rd", 0.0, 3), ("every 4th", 0.0, 4))


def run(scn, p: float = 0.0, every: int = 1, seed: int = 1, duration: float = 60.0,
        scaled: bool = True) -> dict:
    """Formation error rms per follower (m) and the largest |v| of any robot (m/s)."""
    rate = scn.control["rate_hz"]
    dt = 1.0 / rate
    ids = [r.id for r in scn.robots]
    index = {rid: i for i, rid in enumerate(ids)}
    order = [(index[r.id], r, index.get(r.leader)) for r in scn.chain_order()]
    agents = {r.id: Agent.from_scenario(scn, r.id) for r in scn.robots}
    if not scaled:
        for a in agents.values():
            a.smc.nominal_dt = None
    plant = Plant.from_scenario(scn)
    world = Obstacles.from_scenario(scn)
    near = 2 * scn.robot["body_radius"] + scn.follower["safety_margin"] + sim.SENSE_RANGE + 0.5
    rng = np.random.default_rng(seed)
    tau = np.zeros((len(ids), 2))
    err = {r.id: [] for r in scn.robots if r.leader is not None}
    vmax = 0.0
    for k in range(int(round(min(duration, scn.duration) * rate))):
        t = k * dt
        obstacles = obstacle_rows(world.at(t))
        s = plant.state
        rows = s.tolist()
        states = list(map(State._make, rows))
        nb = sim._neighbours(s[:, :2], [r[:2] for r in rows], near)
        for i, r, li in order:
            if k % every or (k > 0 and rng.random() < p):
                continue                                  # skipped: the torque stays
            cmd = agents[r.id].step(t, states[i], states[li] if li is not None else None,
                                    obstacles, nb[i])
            tau[i] = cmd.tau_right, cmd.tau_left
        for i, r, li in order:
            if li is not None:
                sx, sy = slot_positions(*s[li, :3], r.separation, r.bearing,
                                        scn.robot["castor_offset"])
                err[r.id].append(float(np.hypot(s[i, 0] - sx, s[i, 1] - sy)))
        vmax = max(vmax, float(np.abs(s[:, 3]).max()))
        plant.step(tau, dt, t)
    return {"formation_rms": {rid: float(np.sqrt(np.mean(np.square(e)))) for rid, e in err.items()},
            "v_max": vmax}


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
