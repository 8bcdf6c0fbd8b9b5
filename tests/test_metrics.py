"""Hand-checked metric values on tiny synthetic trajectories; CSV round trip; summary table."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from formation.metrics import (chattering_index, compute_metrics, formation_errors,
                               tracking_errors, wrap_angle)
from formation.report import (FLOAT_COLUMNS, TRAJECTORY_COLUMNS, grid_from_rows,
                              read_trajectory_csv, rows_from_grid, summary_table,
                              write_trajectory_csv)
from formation.scenario import parse

DT = 0.1
BODY = 0.2


def scenario(robots=None, obstacles=(), **sections):
    if robots is None:
        robots = [
            {"id": 1, "role": "leader", "start": [0.0, 0.0, 0.0], "goal": [10.0, 0.0]},
            {"id": 2, "role": "follower", "leader": 1, "start": [-2.0, 0.0, 0.0],
             "separation": 2.0, "bearing": math.pi},
        ]
    data = {"scenario": {"name": "tiny", "duration": 10.0},
            "robot": {"body_radius": BODY, **sections.pop("robot", {})},
            "planner": {"goal_tolerance": 0.3},
            "robots": robots, "obstacles": list(obstacles)}
    data.update(sections)
    return parse(data)


def trajectory(t, poses, refs=None, **extra):
    """poses: {id: (x, y, theta) arrays}; refs default to the poses (zero tracking error)."""
    ids = list(poses)
    T = len(t)
    f = {c: np.zeros((T, len(ids))) for c in FLOAT_COLUMNS}
    for k, rid in enumerate(ids):
        x, y, th = (np.broadcast_to(np.asarray(a, float), (T,)) for a in poses[rid])
        rx, ry, rth = (refs or {}).get(rid, (x, y, th))
        f["x"][:, k], f["y"][:, k], f["theta"][:, k] = x, y, th
        f["x_ref"][:, k], f["y_ref"][:, k], f["theta_ref"][:, k] = rx, ry, rth
    for name, per_robot in extra.items():
        for k, rid in enumerate(ids):
            if rid in per_robot:
                f[name][:, k] = per_robot[rid]
    return rows_from_grid(t, ids, f)


def straight_line(t, offset=(0.0, 0.0)):
    """Leader along +x at 1 m/s; follower exactly 2 m behind (bearing pi), plus an offset."""
    x1 = t.copy()
    return {1: (x1, 0.0 * t, 0.0 * t),
            2: (x1 - 2.0 + offset[0], 0.0 * t + offset[1], 0.0 * t)}


T_AXIS = np.arange(0, 10.0 + 1e-9, DT)


# --- formation error --------------------------------------------------------------------
def test_follower_exactly_in_slot_has_zero_formation_error():
    m = compute_metrics(scenario(), trajectory(T_AXIS, straight_line(T_AXIS)), 1.0)
    f = m["robots"]["2"]
    assert f["role"] == "follower"
    assert f["formation_error_rms"] == pytest.approx(0.0, abs=1e-12)
    assert f["formation_error_max"] == pytest.approx(0.0, abs=1e-12)


def test_follower_offset_by_10cm_has_formation_error_0_1():
    m = compute_metrics(scenario(), trajectory(T_AXIS, straight_line(T_AXIS, (0.06, 0.08))), 1.0)
    assert m["robots"]["2"]["formation_error_rms"] == pytest.approx(0.1, abs=1e-9)
    assert m["robots"]["2"]["formation_error_max"] == pytest.approx(0.1, abs=1e-9)


def test_slot_rotates_with_leader_heading_and_uses_castor_offset():
    # leader at origin facing +y; bearing pi/2 (to the leader's left) -> slot at (-l, 0) for d = 0;
    # with castor offset d the slot moves by -d*(cos th, sin th) = (0, -d).
    t = np.arange(5) * DT
    robots = [{"id": 1, "role": "leader", "start": [0.0, 0.0, math.pi / 2], "goal": [0.0, 9.0]},
              {"id": 5, "role": "follower", "leader": 1, "start": [-1.5, -0.5, 0.0],
               "separation": 1.5, "bearing": math.pi / 2}]
    scn = scenario(robots, robot={"castor_offset": 0.5})
    cols = trajectory(t, {1: (0.0, 0.0, math.pi / 2), 5: (-1.5, -0.5, 0.0)})
    assert compute_metrics(scn, cols, 1.0)["robots"]["5"]["formation_error_max"] == \
        pytest.approx(0.0, abs=1e-12)
    cols = trajectory(t, {1: (0.0, 0.0, math.pi / 2), 5: (-1.5, 0.0, 0.0)})
    assert compute_metrics(scn, cols, 1.0)["robots"]["5"]["formation_error_max"] == \
        pytest.approx(0.5, abs=1e-12)


def test_chain_follower_uses_its_own_leader_true_pose():
    # 3 follows 2 follows 1, each 1 m behind; robot 2 is 0.3 m off its slot (sideways),
    # robot 3 sits exactly 1 m behind robot 2's TRUE pose -> error 0 for 3, 0.3 for 2.
    robots = [{"id": 1, "role": "leader", "start": [0.0, 0.0, 0.0], "goal": [10.0, 0.0]},
              {"id": 2, "role": "follower", "leader": 1, "start": [-1.0, 0.3, 0.0],
               "separation": 1.0, "bearing": math.pi},
              {"id": 3, "role": "follower", "leader": 2, "start": [-2.0, 0.3, 0.0],
               "separation": 1.0, "bearing": math.pi}]
    t = T_AXIS
    cols = trajectory(t, {1: (t, 0.0, 0.0), 2: (t - 1.0, 0.3, 0.0), 3: (t - 2.0, 0.3, 0.0)})
    m = compute_metrics(scenario(robots), cols, 1.0)
    assert m["robots"]["2"]["formation_error_rms"] == pytest.approx(0.3, abs=1e-12)
    assert m["robots"]["3"]["formation_error_rms"] == pytest.approx(0.0, abs=1e-12)


def test_formation_error_rms_and_max_differ_for_a_transient():
    # offset 0.4 m for the first 10 of 101 ticks, then in slot
    t = T_AXIS
    dy = np.where(np.arange(len(t)) < 10, 0.4, 0.0)
    poses = straight_line(t)
    poses[2] = (poses[2][0], dy, poses[2][2])
    m = compute_metrics(scenario(), trajectory(t, poses), 1.0)["robots"]["2"]
    assert m["formation_error_max"] == pytest.approx(0.4)
    assert m["formation_error_rms"] == pytest.approx(math.sqrt(10 * 0.16 / len(t)))


# --- tracking (eq. 56) -------------------------------------------------------------------
def test_rmse_is_reference_minus_actual_over_all_ticks():
    t = np.arange(4) * DT
    x = np.array([0.0, 1.0, 2.0, 3.0])
    poses = {1: (x, 0.0, 0.0), 2: (x - 2.0, 0.0, 0.0)}
    refs = {1: (x + np.array([0.1, -0.1, 0.1, -0.1]), np.array([0.0, 0.0, 0.0, 0.4]), 0.0)}
    m = compute_metrics(scenario(), trajectory(t, poses, refs), 1.0)["robots"]["1"]
    assert m["rmse_x"] == pytest.approx(0.1)
    assert m["rmse_y"] == pytest.approx(0.2)           # sqrt(0.16 / 4)
    assert m["rmse_theta"] == pytest.approx(0.0)


def test_theta_error_is_wrapped():
    t = np.arange(3) * DT
    poses = {1: (0.0, 0.0, -3.1), 2: (-2.0, 0.0, -3.1)}
    refs = {1: (0.0, 0.0, 3.1)}
    m = compute_metrics(scenario(), trajectory(t, poses, refs), 1.0)["robots"]["1"]
    assert m["rmse_theta"] == pytest.approx(2 * math.pi - 6.2, abs=1e-9)   # ~0.083, not 6.2
    assert wrap_angle(math.pi) == pytest.approx(math.pi)
    assert wrap_angle(-math.pi) == pytest.approx(math.pi)                  # (-pi, pi]
    assert wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)


def test_tracking_errors_are_in_the_robot_frame():
    # robot at origin facing +y, reference 1 m ahead (+y) -> e1 = 1 (along), e2 = 0
    e1, e2, e3 = tracking_errors(0.0, 1.0, math.pi / 2, 0.0, 0.0, math.pi / 2)
    assert (float(e1), float(e2), float(e3)) == pytest.approx((1.0, 0.0, 0.0), abs=1e-12)
    # reference 1 m to the robot's left (-x when facing +y) -> e2 = 1
    e1, e2, _ = tracking_errors(-1.0, 0.0, math.pi / 2, 0.0, 0.0, math.pi / 2)
    assert (float(e1), float(e2)) == pytest.approx((0.0, 1.0), abs=1e-12)


def test_torque_rms_over_both_wheels():
    t = np.arange(4) * DT
    m = compute_metrics(scenario(), trajectory(t, straight_line(t),
                                               tau_right={1: 0.3}, tau_left={1: -0.4}), 1.0)
    assert m["robots"]["1"]["torque_rms"] == pytest.approx(math.sqrt((0.09 + 0.16) / 2))
    assert m["robots"]["2"]["torque_rms"] == 0.0


# --- clearance and collisions ------------------------------------------------------------
def test_passing_through_an_obstacle_is_one_collision_event_not_n_ticks():
    # leader drives along y = 0 through a 0.5 m obstacle at (5, 0): overlapping for many ticks
    scn = scenario(obstacles=[{"center": [5.0, 0.0], "radius": 0.5}])
    m = compute_metrics(scn, trajectory(T_AXIS, straight_line(T_AXIS)), 1.0)
    assert m["collisions_obstacle"] == 2              # leader once, follower (2 m behind) once
    assert m["collisions_robot"] == 0
    assert m["collisions"] == 2
    assert m["robots"]["1"]["min_obstacle_clearance"] == pytest.approx(-0.7)   # centre inside
    assert m["min_obstacle_clearance"] == pytest.approx(-0.7)


def test_clearance_is_surface_distance_and_no_collision_when_clear():
    scn = scenario(obstacles=[{"center": [5.0, 1.0], "radius": 0.5}])
    m = compute_metrics(scn, trajectory(T_AXIS, straight_line(T_AXIS)), 1.0)
    assert m["collisions"] == 0
    assert m["robots"]["1"]["min_obstacle_clearance"] == pytest.approx(1.0 - 0.5 - BODY)
    assert m["min_robot_distance"] == pytest.approx(2.0 - 2 * BODY)
    assert m["min_robot_center_distance"] == pytest.approx(2.0)


def test_moving_obstacle_uses_center_plus_velocity_times_t():
    # static robots; obstacle starts at (3, 0) and moves to (3, 0) + (-0.5, 0) * 10 = (-2, 0):
    # it crosses the leader at x = 0 around t = 6 s. Static it would never touch.
    t = T_AXIS
    poses = {1: (0.0, 0.0, 0.0), 2: (0.0, 5.0, 0.0)}
    moving = scenario(obstacles=[{"center": [3.0, 0.0], "radius": 0.3, "velocity": [-0.5, 0.0]}])
    m = compute_metrics(moving, trajectory(t, poses), 1.0)
    assert m["collisions_obstacle"] == 1
    assert m["robots"]["1"]["min_obstacle_clearance"] == pytest.approx(-0.5)
    static = scenario(obstacles=[{"center": [3.0, 0.0], "radius": 0.3}])
    assert compute_metrics(static, trajectory(t, poses), 1.0)["collisions"] == 0


def test_robot_robot_contact_events_counted_per_entry():
    # follower bumps into the leader twice (two separate overlap intervals)
    t = np.arange(20) * DT
    gap = np.full(len(t), 1.0)
    gap[3:6] = 0.3                # overlap (centre distance < 0.4)
    gap[10:12] = 0.35
    poses = {1: (0.0, 0.0, 0.0), 2: (-gap, 0.0, 0.0)}
    m = compute_metrics(scenario(), trajectory(t, poses), 1.0)
    assert m["collisions_robot"] == 2
    assert m["collisions"] == 2
    assert m["min_robot_center_distance"] == pytest.approx(0.3)
    assert m["min_robot_distance"] == pytest.approx(0.3 - 2 * BODY)


def test_overlap_at_the_first_tick_counts_as_an_event():
    t = np.arange(5) * DT
    poses = {1: (0.0, 0.0, 0.0), 2: (-0.1, 0.0, 0.0)}
    assert compute_metrics(scenario(), trajectory(t, poses), 1.0)["collisions_robot"] == 1


# --- goal ---------------------------------------------------------------------------------
def test_time_to_goal_is_first_tick_within_tolerance():
    m = compute_metrics(scenario(), trajectory(T_AXIS, straight_line(T_AXIS)), 2.0)
    lead = m["robots"]["1"]
    assert lead["reached_goal"] is True
    assert lead["time_to_goal"] == pytest.approx(9.7)          # x = 9.7 is 0.3 m from (10, 0)
    assert m["sim_time"] == pytest.approx(10.0)
    assert m["wall_time"] == 2.0
    assert m["real_time_factor"] == pytest.approx(5.0)


def test_goal_never_reached_gives_null_time():
    t = np.arange(0, 5.0, DT)
    m = compute_metrics(scenario(), trajectory(t, straight_line(t)), 1.0)
    assert m["robots"]["1"]["reached_goal"] is False
    assert m["robots"]["1"]["time_to_goal"] is None


# --- structure ------------------------------------------------------------------------------
def test_metrics_structure_is_fixed_and_json_clean():
    m = compute_metrics(scenario(), trajectory(T_AXIS, straight_line(T_AXIS)), 0.4)
    for key in ("scenario", "sim_time", "wall_time", "collisions", "min_obstacle_clearance",
                "min_robot_distance", "robots"):
        assert key in m
    assert m["scenario"] == "tiny"
    assert set(m["robots"]) == {"1", "2"}
    assert {"role", "rmse_x", "rmse_y", "rmse_theta", "reached_goal", "time_to_goal",
            "min_obstacle_clearance", "torque_rms"} <= set(m["robots"]["1"])
    assert {"role", "rmse_x", "rmse_y", "rmse_theta", "formation_error_rms",
            "formation_error_max", "min_obstacle_clearance", "torque_rms"} <= set(m["robots"]["2"])
    assert m["min_obstacle_clearance"] is None              # no obstacles -> null, not inf
    text = json.dumps(m, allow_nan=False)
    assert json.loads(text) == m
    assert isinstance(m["collisions"], int)


def test_irregular_rows_are_scattered_by_time_and_robot():
    # rows in robot-major order (not tick-major): same metrics as the regular layout
    t = T_AXIS
    cols = trajectory(t, straight_line(t, (0.0, 0.1)))
    order = np.argsort(cols["robot"], kind="stable")
    shuffled = {c: v[order] for c, v in cols.items()}
    a = compute_metrics(scenario(), cols, 1.0)
    b = compute_metrics(scenario(), shuffled, 1.0)
    assert a == b


def test_metrics_for_50_robot_chain_12000_ticks():
    """Large runs work (timing lives in the benchmarks, not here)."""
    N, T = 50, 12000
    robots = [{"id": 1, "role": "leader", "start": [0.0, 0.0, 0.0], "goal": [60.0, 0.0]}] + [
        {"id": i, "role": "follower", "leader": i - 1, "start": [-1.0 * (i - 1), 0.0, 0.0],
         "separation": 1.0, "bearing": math.pi} for i in range(2, N + 1)]
    obstacles = [{"center": [10.0 + 4 * k, 3.0], "radius": 1.0, "velocity": [0.0, 0.01 * k]}
                 for k in range(6)]
    scn = scenario(robots, obstacles)
    t = np.arange(T) * 0.01
    rng = np.random.default_rng(1)
    f = {c: rng.standard_normal((T, N)) * 0.01 for c in FLOAT_COLUMNS}
    f["x"] = 0.4 * t[:, None] - np.arange(N)[None, :]
    cols = rows_from_grid(t, [r["id"] for r in robots], f)
    m = compute_metrics(scn, cols, 1.0)
    assert len(m["robots"]) == N
    assert sum(r["role"] == "follower" for r in m["robots"].values()) == N - 1
    assert m["sim_time"] == pytest.approx(t[-1])


# --- chattering index ---------------------------------------------------------------------------
def test_chattering_index_of_5hz_square_wave_is_10_per_second():
    t = np.arange(0, 4.0, 0.001)
    tau = np.where(np.sin(2 * math.pi * 5 * t + 0.1) >= 0, 0.5, -0.5)
    assert chattering_index(tau, t) == pytest.approx(10.0, rel=0.03)


def test_chattering_index_ignores_tiny_samples_and_smooth_signals():
    t = np.arange(0, 4.0, 0.001)
    assert chattering_index(0.3 * np.exp(-t), t) == 0.0
    # +, 0, 0, +, -, 0, - : one real change; zeros are skipped
    tau = np.array([0.2, 0.0, 1e-8, 0.2, -0.2, 0.0, -0.2])
    assert chattering_index(tau, np.arange(7) * 1.0) == pytest.approx(1 / 6)
    assert chattering_index([1.0], [0.0]) == 0.0


# --- CSV and summary ------------------------------------------------------------------------------
def test_csv_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    t = np.arange(50) * 0.01 + 1e-3
    f = {c: rng.standard_normal((50, 3)) * 10 for c in FLOAT_COLUMNS}
    cols = rows_from_grid(t, [1, 2, 7], f)
    p = write_trajectory_csv(tmp_path / "sub" / "trajectory.csv", cols)
    lines = p.read_text().splitlines()
    assert lines[0] == ",".join(TRAJECTORY_COLUMNS)
    assert len(lines) == 1 + 150
    assert lines[3].split(",")[1] == "7"                      # robot as a plain integer
    back = read_trajectory_csv(p)
    assert list(back) == list(TRAJECTORY_COLUMNS)
    assert back["robot"].dtype.kind == "i"
    np.testing.assert_array_equal(back["robot"], cols["robot"])
    np.testing.assert_allclose(back["t"], cols["t"], rtol=1e-11, atol=0)
    for c in FLOAT_COLUMNS:
        np.testing.assert_allclose(back[c], cols[c], rtol=1e-8, atol=1e-12)
    g = grid_from_rows(back)
    assert list(g.ids) == [1, 2, 7] and g["x"].shape == (50, 3)


def test_csv_rejects_wrong_columns(tmp_path):
    cols = trajectory(T_AXIS, straight_line(T_AXIS))
    bad = dict(cols)
    del bad["s2"]
    with pytest.raises(ValueError, match="s2"):
        write_trajectory_csv(tmp_path / "x.csv", bad)
    (tmp_path / "y.csv").write_text("t,robot,x\n0,1,0\n")
    with pytest.raises(ValueError, match="lacks columns"):
        read_trajectory_csv(tmp_path / "y.csv")


def test_csv_write_100k_rows_round_trip(tmp_path):
    T, N = 20000, 5
    f = {c: np.random.default_rng(0).standard_normal((T, N)) for c in FLOAT_COLUMNS}
    cols = rows_from_grid(np.arange(T) * 0.01, range(1, N + 1), f)
    write_trajectory_csv(tmp_path / "big.csv", cols)
    back = read_trajectory_csv(tmp_path / "big.csv")
    assert len(back["t"]) == T * N
    assert np.allclose(back["x"], cols["x"], rtol=1e-8)


def test_summary_table_lists_every_robot():
    scn = scenario(obstacles=[{"center": [5.0, 1.0], "radius": 0.5}])
    m = compute_metrics(scn, trajectory(T_AXIS, straight_line(T_AXIS, (0.0, 0.1))), 0.5)
    text = summary_table(m)
    lines = text.splitlines()
    assert "tiny" in lines[0] and "real-time factor 20.0x" in lines[0]
    assert "collisions 0" in lines[1]
    rows = [ln.split() for ln in lines if ln.split()[:1] in (["1"], ["2"])]
    assert [r[1] for r in rows] == ["leader", "follower"]
    assert "0.1000" in rows[1]                               # follower formation error rms
    assert "yes" in rows[0]                                  # leader reached goal
    assert len({len(ln) for ln in lines[2:-1]}) == 1         # fixed width
