"""Every torque command is safe to hold until the axes' watchdog expires.

A robot that stops commanding (starved, frozen, its frames lost) leaves its last torque
in force for up to [plant] watchdog_timeout: no command may turn that hold into a speed
above the role's limits, whatever the controller was asked.
"""
from pathlib import Path

import pytest
from hypothesis import given, settings, strategies as st

from benchmarks.starvation import draw
from formation.core.agent import Agent
from formation.core.dynamics import input_matrix
from formation.core.envelope import MARGIN, role_limits
from formation.core.hold_guard import MODEL_MARGIN, HoldGuard
from formation.core.params import RobotParams
from formation.scenario import load

ROOT = Path(__file__).resolve().parents[2]
PAPER = load(ROOT / "scenarios" / "paper-static.toml")


def _held(params, tau_r, tau_l, v, w, hold, faster=1.0 + MODEL_MARGIN):
    """(v, w) after ``hold`` s of the torques on a robot that accelerates ``faster``
    times the nominal model's (eq. 37), the worst the guard allows for."""
    E = input_matrix(params)
    a1 = E[0, 0] * tau_r + E[0, 1] * tau_l
    a2 = E[1, 0] * tau_r + E[1, 1] * tau_l
    return v + faster * a1 * hold, w + faster * a2 * hold


@pytest.mark.parametrize("rid", [1, 2])
@settings(max_examples=300, deadline=None)
@given(v_share=st.floats(-1.0, 1.0), w_share=st.floats(-1.0, 1.0),
       dv=st.floats(-5.0, 5.0), dw=st.floats(-10.0, 10.0), surface=st.floats(-2.0, 2.0),
       dt=st.sampled_from([0.01, 0.02, 0.05]))
def test_no_command_of_the_controller_runs_away_when_held(rid, v_share, w_share, dv, dw,
                                                          surface, dt):
    """The agent's sliding-mode output, for any speed within the limits and any demand
    (a reference far off, a wound-up surface, a late tick), held for the watchdog timeout
    plus a tick, keeps the robot within its envelope limits."""
    agent = Agent.from_scenario(PAPER, rid)
    v_max, w_max = role_limits(PAPER, agent.role)
    v, w = v_share * v_max, w_share * w_max
    agent.smc.int_v, agent.smc.int_w = surface, -surface
    agent.smc.step(v, w, v, w, 0.01)
    tau_r, tau_l, _, _ = agent.smc.step(v + dv, w + dw, v, w, dt)
    hold = PAPER.plant["watchdog_timeout"] + agent.T
    v2, w2 = _held(agent.params, tau_r, tau_l, v, w, hold)
    assert abs(v2) <= v_max * (1 + MARGIN) + 1e-9, (v, dv, tau_r, tau_l, v2)
    assert abs(w2) <= w_max * (1 + MARGIN) + 1e-9, (w, dw, tau_r, tau_l, w2)


@settings(max_examples=300, deadline=None)
@given(v=st.floats(-0.55, 0.55), w=st.floats(-1.65, 1.65),
       tau_r=st.floats(-1.0, 1.0), tau_l=st.floats(-1.0, 1.0))
def test_fit_keeps_any_wheel_torque_pair_within_the_bounds(v, w, tau_r, tau_l):
    """After the per-wheel clip, the scaled pair is within the bounds (0 is inside them
    whenever the robot is within its limits) and never larger than the pair it got."""
    p = RobotParams()
    g = HoldGuard(p, 0.55, 1.65, 0.11)
    fr, fl = g.fit(tau_r, tau_l, v, w)
    assert abs(fr) <= abs(tau_r) + 1e-12 and abs(fl) <= abs(tau_l) + 1e-12
    v2, w2 = _held(p, fr, fl, v, w, 0.11)
    assert abs(v2) <= 0.55 + 1e-9 and abs(w2) <= 1.65 + 1e-9


@pytest.mark.parametrize("scene,seeds", [("chains-0", (0, 1)), ("team-0", (5, 6)),
                                         ("paper-static", (9,))])
def test_random_starvation_plans_break_no_limit(scene, seeds):
    """Robots that miss bursts of 1-15 ticks at random (formation campaign's ``bursts``:
    the axes hold the last torque, then their watchdog brakes) in the simulator: no
    envelope violation of the true state (test_the_plans_break_limits_without_the_guard:
    the same kind of plans are strong enough to tell)."""
    for seed in seeds:
        got = draw(scene, seed, 40.0, guarded=True)
        assert got["violations"] == 0, got
        assert got["speed_over_limit"] <= 1.0 + MARGIN, got


@pytest.mark.parametrize("scene,seed", [("team-0", 6), ("paper-static", 9)])
def test_the_plans_break_limits_without_the_guard(scene, seed):
    """Without the guard these draws do break the limits.  (chains-0's do not, in the chain
    frame, seeds 0-11: its followers hold no reach turn caps to fight, so it is checked
    above for the guarded run only.  With the jerk-limited references (formation.core.ramp)
    fewer plans break them unguarded: of seeds 0-11, team-0's 5, 6, 7, 10; paper-static's 5, 9.)"""
    assert draw(scene, seed, 40.0, guarded=False)["violations"] >= 1
