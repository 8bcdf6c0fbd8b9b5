"""Robustness and chattering of the sliding-mode controller, measured in the simulator.

    python -m benchmarks.robustness [SCENARIO]

Prints the leader's rmse for the nominal plant and for mass and inertia 25 % above
nominal with a bounded disturbance of 0.3 on (v', w'), and the torque chattering index
(sign changes per second) with sat and with sgn switching.
"""
from __future__ import annotations

import sys
from pathlib import Path

from formation import sim
from formation.metrics import chattering_index, compute_metrics
from formation.report import grid_from_rows
from formation.scenario import load

ROOT = Path(__file__).resolve().parents[1]


def leader_run(scn):
    r = sim.run(scn)
    m = compute_metrics(scn, r.cols, r.wall_time)
    g = grid_from_rows(r.cols)
    c = g.col(scn.leaders[0].id)
    chat = max(chattering_index(g["tau_right"][:, c], g.t),
               chattering_index(g["tau_left"][:, c], g.t))
    return m["robots"][str(scn.leaders[0].id)], chat


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    scn = load(argv[0] if argv else ROOT / "scenarios" / "paper-static.toml")
    nom = scn.robot
    perturbed = {"mass": 1.25 * nom["mass"], "inertia": 1.25 * nom["inertia"],
                 "disturbance": 0.3}
    rows = {
        "nominal, sat": scn,
        "+25 % m, I, disturbance 0.3, sat": scn.override(plant=perturbed),
        "nominal, sgn": scn.override(control={"switching": "sgn"}),
        "+25 % m, I, disturbance 0.3, sgn": scn.override(plant=perturbed,
                                                     control={"switching": "sgn"}),
    }
    results = {name: leader_run(s) for name, s in rows.items()}
    base = results["nominal, sat"][0]
    print(f"{'leader of ' + scn.name:<36} {'rmse_x':>9} {'rmse_y':>9} {'rmse_th':>9} "
          f"{'x/nominal':>9} {'th/nominal':>10} {'chatter/s':>10}")
    for name, (r, chat) in results.items():
        print(f"{name:<36} {r['rmse_x']:>9.2e} {r['rmse_y']:>9.2e} {r['rmse_theta']:>9.2e} "
              f"{r['rmse_x'] / base['rmse_x']:>9.2f} {r['rmse_theta'] / base['rmse_theta']:>10.2f} "
              f"{chat:>10.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
