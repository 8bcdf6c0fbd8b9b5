"""Scenario-level behaviour of the lock-step simulator against the issue's targets.

The paper reports leader RMSE (x, y, theta) = (0.0989, 0.062, 0.0064); we require
<= 0.01 m, 0.01 m, 0.0064 rad, zero collisions and follower formation error rms <= 0.15 m.
"""
from pathlib import Path

import pytest

from formation import sim
from formation.metrics import chattering_index, compute_metrics
from formation.report import grid_from_rows
from formation.scenario import load

ROOT = Path(__file__).resolve().parents[1]


def variant(name, **sections):
    return load(ROOT / "scenarios" / f"{name}.toml").override(**sections)


def run(scn, configure=None):
    result = sim.run(scn, configure=configure)
    return result, compute_metrics(scn, result.cols, result.wall_time)


def _paper_controller(agent):
    """The paper's sliding-mode controller alone: without the hold guard
    (formation.core.hold_guard), which bounds the bang-bang of sgn near the speed limit."""
    agent.smc.guard = None


@pytest.mark.parametrize("name", ["paper-static", "paper-dynamic-slow", "paper-dynamic-fast",
                                  "trap"])
def test_paper_targets(name):
    _, m = run(variant(name))
    leader = m["robots"]["1"]
    assert leader["reached_goal"]
    assert m["collisions"] == 0
    assert leader["rmse_x"] <= 0.01 and leader["rmse_y"] <= 0.01
    assert leader["rmse_theta"] <= 0.0064
    followers = [r for r in m["robots"].values() if r["role"] == "follower"]
    assert followers and all(f["formation_error_rms"] <= 0.15 for f in followers)


def field_only(agent):
    """The paper's planner alone: no guide for local minima (formation.core.guide)."""
    if agent.role == "leader":
        agent.planner.guide = None


def test_trap_stalls_without_vortex():
    scn = variant("trap", planner={"vortex": False})
    result = sim.run(scn, configure=field_only)
    m = compute_metrics(scn, result.cols, result.wall_time)
    assert not m["robots"]["1"]["reached_goal"]
    assert result.sim_time == pytest.approx(load(ROOT / "scenarios/trap.toml").duration)
    grid = grid_from_rows(result.cols)
    x_leader = grid["x"][:, grid.col(1)]
    assert x_leader.max() < 10.0 - 0.8          # never got past the wall
    assert abs(x_leader[-1] - x_leader[-2000]) < 0.01   # and stands still: stalled


def test_robust_to_plant_mismatch_and_disturbance():
    """Mass and inertia 25 % above nominal plus a bounded disturbance: rmse within 2x."""
    _, nominal = run(variant("paper-static"))
    _, perturbed = run(variant("paper-static",
                               plant={"mass": 5.0, "inertia": 3.125, "disturbance": 0.3}))
    n, p = nominal["robots"]["1"], perturbed["robots"]["1"]
    assert perturbed["collisions"] == 0 and p["reached_goal"]
    for key in ("rmse_x", "rmse_y", "rmse_theta"):
        assert p[key] <= 2.0 * n[key], key


def test_sgn_chatters_where_sat_does_not():
    def chatter(switching):
        result, _ = run(variant("paper-static", control={"switching": switching}),
                        configure=_paper_controller)
        g = grid_from_rows(result.cols)
        leader = g.col(1)
        return max(chattering_index(g["tau_right"][:, leader], g.t),
                   chattering_index(g["tau_left"][:, leader], g.t))
    sat, sgn = chatter("sat"), chatter("sgn")
    assert sgn > 20.0            # sign changes per second
    assert sat < 2.0
    assert sgn > 10 * sat


def test_simulation_is_deterministic():
    a, _ = run(variant("paper-dynamic-fast", plant={"disturbance": 0.3}))
    b, _ = run(variant("paper-dynamic-fast", plant={"disturbance": 0.3}))
    assert all((a.cols[k] == b.cols[k]).all() for k in a.cols)


def test_trap_without_vortex_escapes_on_the_guide():
    """The progress monitor sees the field stall in the trap and hands over to the guide."""
    scn = variant("trap", planner={"vortex": False})
    agents = {}
    result = sim.run(scn, configure=lambda a: agents.setdefault(a.id, a))
    m = compute_metrics(scn, result.cols, result.wall_time)
    assert agents[1].planner.escapes >= 1
    assert m["robots"]["1"]["reached_goal"] and m["collisions"] == 0
