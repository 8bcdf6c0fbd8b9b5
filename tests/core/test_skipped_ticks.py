"""Skipped ticks (an overrunning robot holds each torque for 2T, 3T, ...): the sliding-mode
feedback is scaled by nominal_dt / dt so the loop stays as damped as at the nominal rate."""
from pathlib import Path

import pytest

from benchmarks.skipped_ticks import run
from formation.core.params import RobotParams
from formation.core.sliding_mode import SlidingModeController
from formation.scenario import load

ROOT = Path(__file__).resolve().parents[2]


def _smc(nominal_dt):
    return SlidingModeController(RobotParams(), beta=25.0, k_v=4.0, k_w=4.0, epsilon=0.05,
                                 nominal_dt=nominal_dt)


def test_feedback_is_scaled_only_on_late_ticks():
    import numpy as np

    from formation.core.dynamics import input_matrix_inverse
    T = 0.01
    Einv = input_matrix_inverse(RobotParams())
    for dt, f in ((T, 1.0), (1.2 * T, 1.0), (2 * T, 0.5), (4 * T, 0.25)):
        a, b = _smc(T), _smc(None)
        for c in (a, b):
            c.step(0.3, 0.1, 0.3, 0.1, T)                  # the same history
        got = np.array(a.step(0.301, 0.1, 0.3, 0.099, dt)[:2])
        unscaled = np.array(b.step(0.301, 0.1, 0.3, 0.099, dt)[:2])
        assert np.all(np.abs(unscaled) < 1.0)              # (no saturation in this case)
        ff = Einv @ np.array([(0.301 - 0.3) / dt, 0.0])     # the v_c' feedforward of eq. (55)
        assert np.allclose(got - ff, f * (unscaled - ff), rtol=0, atol=1e-12), (dt, got, unscaled)


@pytest.mark.parametrize("every", [2, 4])
def test_followers_stay_damped_when_the_controller_runs_every_nth_tick(every):
    scn = load(ROOT / "scenarios" / "paper-static.toml")
    ok = run(scn, every=every, duration=20.0)
    raw = run(scn, every=every, duration=20.0, scaled=False)
    nominal = run(scn, duration=20.0)
    rms = max(ok["formation_rms"].values())
    assert rms <= 1.6 * max(nominal["formation_rms"].values())
    assert ok["v_max"] <= nominal["v_max"] + 0.05
    # without the scaling it swings (less since the references ramp with bounded jerk:
    # rms 0.108 -> 0.083 m at every 2nd tick, the scaled run's 0.021 unchanged)
    assert max(raw["formation_rms"].values()) > 2.5 * rms
    assert raw["v_max"] > ok["v_max"] + 0.05
