"""The core against the paper's equations, with hand-checked values."""
import math

import numpy as np
import pytest
from hypothesis import given, strategies as st

from formation.core.dynamics import (Plant, body_velocity, input_matrix,
                                     input_matrix_inverse, wheel_speeds)
from formation.core.kanayama import kanayama, tracking_error, wrap
from formation.core.params import RobotParams
from formation.core.sliding_mode import SlidingModeController, sat, sgn
from formation.core.slot import FollowerPlanner, slot_point, slot_velocity

P = RobotParams()   # Table 1: m 4, I 2.5, R 0.15, r 0.03


def test_input_matrix_eq37_table1():
    # E = 1/(m r I) [[I, I], [R m, -R m]]  ->  [[1/(m r), 1/(m r)], [R/(I r), -R/(I r)]]
    E = input_matrix(P)
    assert E == pytest.approx(np.array([[8.3333333, 8.3333333], [2.0, -2.0]]))
    # E^-1 as printed under eq. (43): (r / 2R) [[R m, I], [R m, -I]]
    Einv = input_matrix_inverse(P)
    assert Einv == pytest.approx(np.array([[0.06, 0.25], [0.06, -0.25]]))
    assert E @ Einv == pytest.approx(np.eye(2))


def test_wheel_speeds_round_trip():
    wr, wl = wheel_speeds(0.3, 0.0, P)
    assert (wr, wl) == pytest.approx((10.0, 10.0))
    wr, wl = wheel_speeds(0.0, 1.0, P)            # spin: +-R w / r = +-5 rad/s
    assert (wr, wl) == pytest.approx((5.0, -5.0))
    assert body_velocity(*wheel_speeds(0.21, -0.7, P), P) == pytest.approx((0.21, -0.7))


def test_plant_straight_line_and_spin_exact():
    plant = Plant(P, [[0.0, 0.0, 0.0]])
    for k in range(100):                          # tau_r = tau_l = 0.12 -> v' = 2 m/s^2
        plant.step([[0.12, 0.12]], 0.01, k * 0.01)
    x, y, th, v, w = plant.state[0]
    assert v == pytest.approx(2.0)
    assert x == pytest.approx(1.0)                # x = a t^2 / 2
    assert y == pytest.approx(0.0, abs=1e-12) and w == pytest.approx(0.0, abs=1e-12)
    plant = Plant(P, [[0.0, 0.0, 0.0]])
    for k in range(50):                           # tau = (0.5, -0.5) -> w' = 2 rad/s^2
        plant.step([[0.5, -0.5]], 0.01, k * 0.01)
    assert plant.state[0, 4] == pytest.approx(1.0)
    assert plant.state[0, 2] == pytest.approx(0.25)
    assert plant.state[0, 3] == pytest.approx(0.0, abs=1e-12)


def test_plant_saturates_true_torque():
    plant = Plant(P, [[0.0, 0.0, 0.0]])
    plant.step([[5.0, 5.0]], 0.1)
    assert plant.applied.tolist() == [[1.0, 1.0]]
    assert plant.state[0, 3] == pytest.approx(2 * 8.3333333 * 0.1)


def test_disturbance_is_bounded_and_seeded():
    a = Plant(P, [[0, 0, 0]] * 4, disturbance=0.3, seed=7).disturbance
    b = Plant(P, [[0, 0, 0]] * 4, disturbance=0.3, seed=7).disturbance
    ts = np.linspace(0, 100, 2001)
    da = np.array([a(t) for t in ts])
    assert np.abs(da).max() <= 0.3 + 1e-12 and np.abs(da).max() > 0.2
    assert np.array_equal(da, np.array([b(t) for t in ts]))


def test_tracking_error_eq17():
    # robot at (1, 1) heading 90 deg; reference at (1, 2) heading 0: ahead by 1 m
    e1, e2, e3 = tracking_error(1.0, 2.0, 0.0, 1.0, 1.0, math.pi / 2)
    assert (e1, e2, e3) == pytest.approx((1.0, 0.0, -math.pi / 2))
    e1, e2, _ = tracking_error(0.0, 1.0, 0.0, 0.0, 0.0, 0.0)   # reference to the left
    assert (e1, e2) == pytest.approx((0.0, 1.0))


def test_kanayama_eq20():
    v, w = kanayama(0.1, 0.2, 0.3, 0.5, 0.1, k1=3.0, k2=25.0, k3=8.0)
    assert v == pytest.approx(0.5 * math.cos(0.3) + 0.3)
    assert w == pytest.approx(0.1 + 25.0 * 0.5 * 0.2 + 8.0 * 0.5 * math.sin(0.3))
    assert kanayama(0, 0, 0, 0.4, -0.2, 1, 1, 1) == pytest.approx((0.4, -0.2))


@given(st.floats(-50, 50))
def test_wrap_range(a):
    w = wrap(a)
    assert -math.pi <= w < math.pi
    assert math.isclose(math.cos(w), math.cos(a), abs_tol=1e-9)


def test_sat_eq55():
    assert sat(0.02, 0.05) == pytest.approx(0.4)
    assert sat(0.5, 0.05) == 1.0 and sat(-0.5, 0.05) == -1.0
    assert sgn(1e-9) == 1.0 and sgn(-1e-9) == -1.0 and sgn(0.0) == 0.0


def test_sliding_mode_first_tick_eq40_eq55():
    smc = SlidingModeController(P, beta=15.0, k_v=4.0, k_w=8.0, epsilon=0.05)
    # e_c = (0.001, 0.0005); S = e_c + beta * e_c * dt
    tr, tl, s1, s2 = smc.step(0.101, 0.0005, 0.10, 0.0, 0.01)
    assert (s1, s2) == pytest.approx((0.001 + 15 * 0.00001, 0.0005 + 15 * 0.000005))
    a1 = 0.0 + 15 * 0.001 + 4.0 * s1 / 0.05     # v_c' = 0 on the first tick
    a2 = 0.0 + 15 * 0.0005 + 8.0 * s2 / 0.05
    assert abs(tr) < 1.0 and abs(tl) < 1.0          # inside the torque limit
    assert tr == pytest.approx(0.06 * a1 + 0.25 * a2)
    assert tl == pytest.approx(0.06 * a1 - 0.25 * a2)


def test_sliding_mode_zero_error_gives_feedforward_only():
    smc = SlidingModeController(P, 15.0, 4.0, 8.0, 0.05)
    smc.step(0.2, 0.0, 0.2, 0.0, 0.01)
    tr, tl, s1, s2 = smc.step(0.21, 0.0, 0.21, 0.0, 0.01)   # v_c' = 1 m/s^2
    assert (s1, s2) == pytest.approx((0.0, 0.0))
    assert (tr, tl) == pytest.approx((0.06, 0.06))          # E^-1 [1, 0]


def test_anti_windup_freezes_integral_when_saturated():
    smc = SlidingModeController(P, 15.0, 4.0, 8.0, 0.05, anti_windup=True)
    for _ in range(50):
        tr, tl, *_ = smc.step(5.0, 0.0, 0.0, 0.0, 0.01)      # huge error: saturates
    assert abs(tr) == 1.0 and smc.int_v == 0.0
    wind = SlidingModeController(P, 15.0, 4.0, 8.0, 0.05, anti_windup=False)
    for _ in range(50):
        wind.step(5.0, 0.0, 0.0, 0.0, 0.01)
    assert wind.int_v == pytest.approx(2.5)


def test_slot_eq22_paper_start():
    # the paper's start: leader (5, 5, 45 deg), follower l = 2, psi = -135 deg at (5, 3)
    x, y = slot_point(5.0, 5.0, math.pi / 4, 2.0, -3 * math.pi / 4)
    assert (x, y) == pytest.approx((5.0, 3.0))
    x, y = slot_point(5.0, 5.0, math.pi / 4, 2.0, 3 * math.pi / 4)
    assert (x, y) == pytest.approx((3.0, 5.0))
    # castor offset d moves the slot back along the leader's heading
    x, y = slot_point(0.0, 0.0, 0.0, 1.0, math.pi, d=0.1)
    assert (x, y) == pytest.approx((-1.1, 0.0))


@given(st.floats(-3, 3), st.floats(0, 1), st.floats(-1, 1), st.floats(0.5, 3),
       st.floats(-3, 3))
def test_slot_velocity_is_derivative_of_eq22(th, v, w, l, psi):
    h = 1e-6
    x0, y0 = slot_point(0.0, 0.0, th, l, psi)
    x1, y1 = slot_point(v * math.cos(th) * h, v * math.sin(th) * h, th + w * h, l, psi)
    vx, vy = slot_velocity(th, v, w, l, psi)
    assert vx == pytest.approx((x1 - x0) / h, abs=1e-4)
    assert vy == pytest.approx((y1 - y0) / h, abs=1e-4)


def test_slot_motion_matches_eq22_and_circle():
    # leader on a circle (v = 0.5, w = 0.1); a slot straight behind (psi = pi) turns at w too
    from formation.core.agent import State
    from formation.scenario import SECTIONS
    cfg = {k: d for k, (_, d) in SECTIONS["follower"].items()}
    f = FollowerPlanner((0, 0, 0), 1.0, math.pi, cfg, 0.2)
    leader = State(0.2, -0.4, 0.3, 0.5, 0.1)
    sx, sy, vx, vy, rate = f.slot_motion(leader)
    assert rate == pytest.approx(0.1)
    assert (sx, sy) == pytest.approx(slot_point(0.2, -0.4, 0.3, 1.0, math.pi))
    assert (vx, vy) == pytest.approx(slot_velocity(0.3, 0.5, 0.1, 1.0, math.pi))


def test_plant_scalar_and_vector_paths_agree():
    """The plain-Python path (few robots) and the numpy path integrate identically."""
    import formation.core.dynamics as dyn
    rng = np.random.default_rng(3)
    starts = rng.uniform(-5, 5, size=(6, 3))
    a = Plant(P, starts, disturbance=0.3, seed=1)
    b = Plant(P, starts, disturbance=0.3, seed=1)
    old = dyn.SCALAR_MAX_ROBOTS
    try:
        for k in range(300):
            tau = rng.uniform(-1.2, 1.2, size=(6, 2))
            dyn.SCALAR_MAX_ROBOTS = 8
            a.step(tau, 0.01, k * 0.01)
            dyn.SCALAR_MAX_ROBOTS = 0
            b.step(tau, 0.01, k * 0.01)
    finally:
        dyn.SCALAR_MAX_ROBOTS = old
    assert np.allclose(a.state, b.state, atol=1e-9)


def test_follower_reference_does_not_drive_into_a_robot_beside_its_way():
    """A robot stands just off the reference's path while the reference turns toward its
    slot behind it.  The reference is a unicycle that turns toward the filtered u only
    gradually, so its own motion along its heading (not only u) must meet the barrier
    condition.  (This case, found by a random search over starts whose approach already
    met the barrier, went 0.26 m inside the margin when only u was filtered.)"""
    from formation.core.agent import State
    from formation.scenario import SECTIONS
    cfg = {k: d for k, (_, d) in SECTIONS["follower"].items()}
    f = FollowerPlanner((0.0, 0.0, 0.0), 1.0, math.pi, cfg, 0.2)
    f.v = 0.193
    ox, oy = 0.854, 0.101                        # the other robot, standing
    lx, ly, lth, lv = 2.662, -1.963, -2.776, 0.003
    reach = 2 * 0.2 + cfg["safety_margin"]
    closest = math.inf
    for k in range(300):
        leader = State(lx + lv * math.cos(lth) * 0.01 * k, ly + lv * math.sin(lth) * 0.01 * k, lth, lv, 0.0)
        x, y, *_ = f.step(leader, (np.zeros((0, 2)), np.zeros(0), np.zeros((0, 2))), [(ox, oy)], 0.01)
        closest = min(closest, math.hypot(x - ox, y - oy) - reach)
    assert closest > -0.05, closest             # (the margin is what absorbs the rest)
