"""Axis state machine, localisation, estimator, merge helpers (no processes)."""
import math

import numpy as np
import pytest

from agents.estimator import PoseFilter
from formation.launch import _ffill
from plant.axis import Axis
from plant.localisation import Localisation
from protocol import can_codec as cc


def armed_axis(t=0.0):
    a = Axis(3, "right", watchdog_timeout=0.1, torque_limit=1.0)
    a.set_controller_mode(cc.CONTROL_MODE_TORQUE_CONTROL, cc.INPUT_MODE_PASSTHROUGH)
    a.set_axis_state(cc.AXIS_STATE_CLOSED_LOOP_CONTROL, t)
    return a


def test_axis_idle_until_closed_loop_and_torque_ignored_when_idle():
    a = Axis(2, "left", 0.1, 1.0)
    assert a.state == cc.AXIS_STATE_IDLE
    a.set_input_torque(0.5, 0.0)
    assert a.torque() == 0.0
    a.set_axis_state(cc.AXIS_STATE_CLOSED_LOOP_CONTROL, 0.0)   # not in torque mode: refused
    assert a.state == cc.AXIS_STATE_IDLE
    a = armed_axis()
    a.set_input_torque(0.5, 0.01)
    assert a.torque() == 0.5
    a.set_input_torque(5.0, 0.02)
    assert a.torque() == 1.0                                   # motor limit
    left = Axis(2, "left", 0.1, 1.0)
    left.set_controller_mode(cc.CONTROL_MODE_TORQUE_CONTROL, 1)
    left.set_axis_state(cc.AXIS_STATE_CLOSED_LOOP_CONTROL, 0.0)
    left.set_input_torque(-0.3, 0.0)                           # mirrored motor
    assert left.wheel_torque() == pytest.approx(0.3)


def test_watchdog_trips_then_needs_clear_and_rearm():
    a = armed_axis(0.0)
    a.set_input_torque(0.4, 0.05)
    assert not a.check_watchdog(0.14)
    assert a.check_watchdog(0.16)
    assert a.error & cc.AXIS_ERROR_WATCHDOG_TIMER_EXPIRED
    assert a.state == cc.AXIS_STATE_IDLE and a.torque() == 0.0
    a.set_axis_state(cc.AXIS_STATE_CLOSED_LOOP_CONTROL, 0.2)   # refused while the error is set
    assert a.state == cc.AXIS_STATE_IDLE
    a.clear_errors()
    a.set_axis_state(cc.AXIS_STATE_CLOSED_LOOP_CONTROL, 0.2)
    assert a.state == cc.AXIS_STATE_CLOSED_LOOP_CONTROL and a.error == 0
    assert a.watchdog_trips == 1


def test_estop_goes_idle_with_error():
    a = armed_axis()
    a.set_input_torque(0.5, 0.0)
    a.estop()
    assert a.state == cc.AXIS_STATE_IDLE and a.torque() == 0.0
    assert a.error & cc.AXIS_ERROR_ESTOP_REQUESTED


def test_encoder_integrates_axis_side_turns():
    a = Axis(2, "left", 0.1, 1.0)
    a.integrate_encoder(2 * math.pi, 0.0)        # spun up to 1 turn/s forward (mirrored axis)
    a.integrate_encoder(2 * math.pi, 0.5)        # constant for 0.5 s
    assert a.vel == pytest.approx(-1.0) and a.pos == pytest.approx(-0.5)
    a.integrate_encoder(0.0, 1.0)                # linear ramp down to 0 over 1 s: trapezoid
    assert a.pos == pytest.approx(-1.0)


def test_localisation_noise_is_seeded():
    s = np.zeros((3, 5))
    a = Localisation(3, 0.01, seed=4).measure(s)
    b = Localisation(3, 0.01, seed=4).measure(s)
    assert np.array_equal(a, b) and np.std(a[:, :2]) > 0
    assert np.array_equal(Localisation(3, 0.0, 4).measure(s), s[:, :3])


def test_pose_filter_tracks_a_quantised_straight_line():
    f = PoseFilter(0.05, (0.0005, 0.0))
    dt, v = 0.01, 0.5
    for k in range(500):
        x = v * k * dt
        f.predict(v, 0.0, dt if k else 0.0)
        f.correct(round(x * 1000) / 1000, 0.0, 0.0)     # 1 mm fixes
    assert abs(f.x - v * 499 * dt) < 2e-4


def test_ffill():
    a = np.array([np.nan, 1.0, np.nan, 3.0, np.nan])
    assert _ffill(a, 9.0).tolist() == [9.0, 1.0, 1.0, 3.0, 3.0]


def test_interp_fills_skipped_ticks():
    from formation.launch import _interp
    a = np.array([np.nan, 1.0, np.nan, 3.0, np.nan])
    assert _interp(a, 9.0).tolist() == [9.0, 1.0, 2.0, 3.0, 3.0]
    th = np.array([3.1, np.nan, -3.1])
    assert abs(abs(_interp(th, angle=True)[1]) - np.pi) < 0.05


def test_launcher_counts_bad_status_and_truth_samples_and_logs_once():
    import io
    from types import SimpleNamespace

    from formation.launch import Progress, _on_status, _on_truth
    from formation.scenario import load
    from protocol.messages import LoopStats, Status
    from stack_helpers import ROOT
    err = io.StringIO()
    p = Progress(load(ROOT / "scenarios/paper-static.toml"), stream=err)
    for _ in range(3):
        _on_status(SimpleNamespace(payload=b"\x93garbage"), p)
    _on_truth(SimpleNamespace(payload=b""), p)
    _on_status(SimpleNamespace(payload=Status(2, 1, 1.0, "run", "", LoopStats(), {}).encode()), p)
    rej = p.rejects.snapshot()
    assert sum(v for k, v in rej.items() if k.startswith("rej_status_")) == 3
    assert sum(v for k, v in rej.items() if k.startswith("rej_truth_")) == 1
    assert p.modes[2] == "run"                       # good samples still count
    assert err.getvalue().count("rejected status input") == 1


def test_neighbour_positions_follow_the_coasting_arc_up_to_the_horizon():
    from agents.estimator import neighbour_positions
    from formation.core.dynamics import Plant
    from formation.core.params import RobotParams
    from protocol.messages import Pose
    # a robot coasting (zero torque, no friction: constant v, w), integrated by the plant
    plant = Plant(RobotParams(), [(1.0, 2.0, 0.3)])
    plant.state[0, 3:] = (0.8, 0.5)
    last = Pose(4, 1, 10.0, *plant.state[0].tolist(), "run")
    for _ in range(500):                                  # 0.5 s at 1 kHz
        plant.step(np.zeros((1, 2)), 1e-3)
    got = np.asarray(neighbour_positions([last], now=10.5))
    assert np.hypot(*(got[0] - plant.state[0, :2])) < 1e-3          # where it is, not was
    assert np.hypot(*(np.array([last.x, last.y]) - plant.state[0, :2])) > 0.35
    far = neighbour_positions([last], now=100.0)                     # dead long ago: held
    assert np.allclose(far, neighbour_positions([last], now=10.0 + 1.0))
    assert np.allclose(neighbour_positions([last], now=9.0), [[last.x, last.y]])   # future stamp
    assert neighbour_positions([], now=1.0) == []


def test_a_sample_arriving_while_the_robot_is_built_is_handled():
    """Zenoh may call a subscriber's callback at once, on its own thread, while the
    constructor is still running: every attribute the callbacks use must exist before the
    subscription (a pose in the middle of Robot.__init__ once raised AttributeError)."""
    from pathlib import Path

    from agents.robot import Robot
    from formation.clock import RealClock
    from formation.scenario import load
    from protocol import keys
    from protocol.messages import Pose
    from protocol.zenoh_config import open_session

    class Sample:
        def __init__(self, key, payload):
            self.key_expr, self.payload = key, payload

    class EagerSession:                       # delivers one sample inside declare_subscriber
        def __init__(self, session, team):
            self._s, self._team = session, team
            self.near = False

        def declare_subscriber(self, key, cb, *a, **kw):
            sub = self._s.declare_subscriber(key, cb, *a, **kw)
            if key == keys.pose_key(self._team, 1):          # robot 2's leader, full rate
                cb(Sample(keys.pose_key(self._team, 1),
                          Pose(1, 7, 0.0, 5.0, 5.0, 0.7, 0.0, 0.0, "run").encode()))
            elif "/near/" in key and not self.near:           # a neighbour's near stream
                self.near = True
                cb(Sample(key.replace("*", "3"),
                          Pose(3, 9, 0.0, 5.0, 5.0, 0.7, 0.0, 0.0, "run").encode()))
            return sub

        def __getattr__(self, name):
            return getattr(self._s, name)

    scn = load(Path(__file__).resolve().parents[2] / "scenarios" / "paper-static.toml")
    session = open_session()
    try:
        r = Robot(scn, 2, RealClock(), None, EagerSession(session, "unit-eager"), "unit-eager", None)
        assert r.poses[1].seq == 7 and r.counters["zenoh_errors"] == 0
        assert r.poses[3].seq == 9
        for sub in (*r.sub_poses, *r.near_subs.values(), r.sub_world):
            sub.undeclare()
        if r.leader_watch is not None:
            r.leader_watch.close()
    finally:
        session.close()


@pytest.mark.parametrize("speed,limit", [(1.0, 10.0), (4.0, 10.0), (0.5, 20.0), (0.05, 200.0)])
def test_arming_limit_follows_a_slow_clock(speed, limit):
    """The plant's heartbeats run on the clock: at 0.05x they come every 2 s of wall time,
    and a robot with a 10 s wall-time limit gave up before its axes could arm."""
    from agents.robot import arm_limit
    from formation.clock import ScaledClock
    assert arm_limit(ScaledClock(speed, 0.0)) == pytest.approx(limit)


def test_a_rebuilt_leader_core_keeps_its_guide():
    """Back from a feedback hold the robot rebuilds its core in the control loop; planning
    the leader's guide there (about 0.2 s) blocked the loop, the axes' watchdog tripped
    and the robot rebuilt again (51 rebuilds in a leader-SIGSTOP run that never moved)."""
    from agents.faults import agent_at
    from formation.core.agent import Agent
    from formation.scenario import load
    from pathlib import Path
    scn = load(Path(__file__).resolve().parents[2] / "scenarios" / "paper-static.toml")
    old = Agent.from_scenario(scn, 1)
    new = agent_at(scn, 1, (6.0, 6.0, 0.7), old)
    assert old.planner.guide is not None and new.planner.guide is old.planner.guide
    assert (new.planner.x, new.planner.y) == (6.0, 6.0)
