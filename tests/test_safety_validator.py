"""The validator sees every runaway: per-robot true max speed / turn rate, envelope
violations, exit status 3 for a run that broke a safety invariant; the axis watchdog
brake; the campaign command; the launcher's capacity estimate."""
import json
import math
import subprocess
import sys
from pathlib import Path

from formation import sim
from formation.core.dynamics import BRAKE_FULL_SPEED, watchdog_brake
from formation.metrics import compute_metrics, safety_failures
from formation.scenario import load
from plant.axis import Axis
from protocol import can_codec as cc

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper-static.toml"


def _cli(*args):
    exe = Path(sys.executable).with_name("formation")
    return subprocess.run([str(exe), *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)


def test_a_robot_beyond_its_limit_is_an_envelope_violation():
    scn = load(PAPER)
    r = sim.run(scn, max_time=5.0)
    cols = {k: v.copy() for k, v in r.cols.items()}
    m = compute_metrics(scn, cols, 1.0)
    assert m["envelope_violations"] == 0 and not safety_failures(m)
    assert 0.0 < m["robots"]["1"]["max_speed"] <= 0.5 * 1.1
    sel = (cols["robot"] == 2) & (cols["t"] > 2.0) & (cols["t"] < 2.5)
    cols["v"][sel] = 1.2                      # follower limit 1.0 m/s + 10 % = 1.1
    sel = (cols["robot"] == 1) & (cols["t"] > 3.0) & (cols["t"] < 3.1)
    cols["w"][sel] = -1.7                     # leader limit 1.5 rad/s + 10 % = 1.65
    m = compute_metrics(scn, cols, 1.0)
    assert m["envelope_violations"] == 2
    assert m["robots"]["2"]["envelope_violations"] == 1 and m["robots"]["2"]["max_speed"] == 1.2
    assert m["robots"]["1"]["max_turn_rate"] == 1.7
    assert len(safety_failures(m)) == 2


def test_simulate_exits_3_on_a_collision(tmp_path):
    src = PAPER.read_text().replace("start = [5.0, 3.0, 0.7853981634]",
                                    "start = [5.1, 5.1, 0.7853981634]")   # on the leader
    p = tmp_path / "bump.toml"
    p.write_text(src.replace("duration = 120.0", "duration = 3.0"))
    r = _cli("simulate", str(p), "--out", str(tmp_path / "out"), "--no-figures", "--quiet")
    assert r.returncode == 3, r.stderr
    assert "safety:" in r.stderr and "collision" in r.stderr
    ok = _cli("simulate", str(PAPER).replace("paper-static", "trap"), "--out",
              str(tmp_path / "trap"), "--no-figures", "--quiet")
    assert ok.returncode == 0, ok.stderr


def test_an_expired_axis_brakes_its_wheel_and_never_reverses_it():
    a = Axis(cc.axis_nodes(2)[1], "right", watchdog_timeout=0.1, torque_limit=1.0,
             brake_torque=0.3)
    a.set_controller_mode(cc.CONTROL_MODE_TORQUE_CONTROL, cc.INPUT_MODE_PASSTHROUGH)
    a.set_axis_state(cc.AXIS_STATE_CLOSED_LOOP_CONTROL, 0.0)
    a.set_input_torque(0.8, 0.0)
    a.integrate_encoder(12.0, 0.01)            # wheel forward at 12 rad/s
    assert a.wheel_torque() == 0.8
    assert a.check_watchdog(0.2) and a.error & cc.AXIS_ERROR_WATCHDOG_TIMER_EXPIRED
    assert a.wheel_torque() == -0.3            # full brake above BRAKE_FULL_SPEED
    a.integrate_encoder(0.5 * BRAKE_FULL_SPEED, 0.01)
    assert math.isclose(a.wheel_torque(), -0.15)
    a.integrate_encoder(-1.0, 0.01)
    assert a.wheel_torque() > 0                # opposes the motion, whatever its sign
    a.set_input_torque(0.5, 0.3)               # commands are not applied while tripped
    assert a.wheel_torque() > 0 and a.wheel_torque() != 0.5
    a.clear_errors()
    a.set_axis_state(cc.AXIS_STATE_CLOSED_LOOP_CONTROL, 0.4)
    assert a.wheel_torque() == 0.0             # re-armed: its own set-point again
    left = Axis(cc.axis_nodes(2)[0], "left", 0.1, 1.0, brake_torque=0.0)
    left.set_controller_mode(cc.CONTROL_MODE_TORQUE_CONTROL, cc.INPUT_MODE_PASSTHROUGH)
    left.set_axis_state(cc.AXIS_STATE_CLOSED_LOOP_CONTROL, 0.0)
    left.integrate_encoder(12.0, 0.01)
    left.check_watchdog(0.2)
    assert left.wheel_torque() == 0.0          # brake 0: ODrive's plain IDLE
    assert watchdog_brake(0.0, 0.3) == 0.0


def test_campaign_runs_seeded_plans_and_writes_json(tmp_path):
    r = _cli("campaign", str(PAPER), "--runs", "4", "--seed", "5", "--out", str(tmp_path))
    assert r.returncode in (0, 3), r.stderr
    data = json.loads((tmp_path / "campaign.json").read_text())
    assert len(data["runs"]) == 4
    assert "class" in r.stdout and "all" in r.stdout
    again = _cli("campaign", str(PAPER), "--runs", "4", "--seed", "5", "--only", "2",
                 "--out", str(tmp_path / "again"))
    assert again.returncode in (0, 3), again.stderr
    one = json.loads((tmp_path / "again" / "campaign.json").read_text())["runs"][0]
    assert one["plan"] == data["runs"][2]["plan"]      # a run repeats alone
    assert one["worst_limit_ratio"] == data["runs"][2]["worst_limit_ratio"]
    bad = _cli("campaign", str(PAPER), "--classes", "nope")
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1


def test_capacity_estimate_warns_for_a_team_the_machine_cannot_run():
    from formation.capacity import estimate
    small = estimate(load(PAPER), 1.0, step_s=9.8e-6)
    big = estimate(load(ROOT / "scenarios" / "two-chains-16.toml"), 1.0, step_s=9.8e-6)
    assert big["need_cores"] > 3 * small["need_cores"]
    if small["cores"] == 2:                   # the development machine's figures
        assert small["fits"] and not big["fits"]
    fast = estimate(load(PAPER), 4.0, step_s=9.8e-6)
    assert math.isclose(fast["need_cores"], 4 * small["need_cores"], rel_tol=0.02)   # rounded
