"""Each step of the robot's tick on its own, and the whole tick, without Zenoh or CAN:
feedback (CAN drain + E2E), estimator, axis supervisor, leader input, the core's step
(control), command output, recorder, status, pose exchange (fake buses and sessions)."""
from __future__ import annotations

import collections
import json
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from agents.axes import AxisSupervisor, arm_frames
from agents.command import CommandOutput
from agents.control import Control
from agents.estimator import estimate_own, quantised_filter
from agents.feedback import POSE_TIMEOUT_TICKS, Feedback
from agents.leader_input import LeaderInput, LeaderView
from agents.poses import PoseExchange, pose_on_key
from agents.recorder import MODE_CODES, Recorder
from agents.robot import Robot
from agents.status import StatusReporter, StatusSchedule
from formation.core.agent import State
from formation.core.obstacles import propagated
from formation.core.odometry import ENCODER_JUMP, OwnEstimate
from formation.core.params import RobotParams
from formation.scenario import load
from protocol import can_codec as cc
from protocol import keys
from protocol.errors import ProtocolError
from protocol.messages import Obstacles, Pose, Status
from protocol.rejects import Rejects

SCN = load(Path(__file__).resolve().parents[2] / "scenarios" / "paper-static.toml")
RATE = SCN.control["rate_hz"]
T = 1.0 / RATE


class FakeBus:
    def __init__(self):
        self.rx = collections.deque()
        self.sent = []
        self.broken = False

    def recv(self, timeout=None):
        return self.rx.popleft() if self.rx else None

    def send(self, msg, timeout=None):
        if self.broken:
            raise OSError("bus down")
        self.sent.append(msg)


class FakeClock:
    speed = 1.0

    def __init__(self, t=0.0):
        self.t = t

    def now(self):
        return self.t

    def to_wall(self, dt):
        return dt

    def describe(self):
        return {"kind": "fake"}


class FakePublisher:
    def __init__(self):
        self.payloads = []

    def put(self, payload, **kw):
        self.payloads.append(payload)

    def undeclare(self):
        pass


class FakeSession:
    """declare_subscriber/publisher and put, recorded; ``fail`` keys refuse subscribers."""

    def __init__(self, fail=()):
        self.subs, self.pubs, self.puts = {}, {}, []
        self.fail = set(fail)

    def declare_subscriber(self, key, cb, **kw):
        if key in self.fail:
            raise RuntimeError("no route")
        self.subs[key] = cb
        sub = FakePublisher()
        sub.undeclare = lambda: self.subs.pop(key, None)
        return sub

    def declare_publisher(self, key, **kw):
        return self.pubs.setdefault(key, FakePublisher())

    def put(self, key, payload, **kw):
        self.puts.append((key, payload))


class Sample:
    def __init__(self, key, payload):
        self.key_expr, self.payload = key, payload


def counters():
    return collections.defaultdict(int)


def burst(rid, right, left, fix, counter):
    """The plant's sensor burst of one tick for robot ``rid``: (pos turns, vel turns/s)."""
    l, r = cc.axis_nodes(rid)
    return [cc.encoder_estimates(r, *right), cc.encoder_estimates(l, *left),
            cc.pose(rid, *fix, counter)]


# --- feedback -------------------------------------------------------------------------------
def test_feedback_commits_a_burst_with_its_fix_and_holds_when_it_stops():
    bus, c = FakeBus(), counters()
    fb = Feedback(bus, 2, T, c, Rejects("t"))
    l, r = fb.nodes
    bus.rx.extend(burst(2, (1.0, 0.5), (-1.0, -0.5), (3.0, 4.0, 0.25), 0))
    bus.rx.append(cc.heartbeat(l, 0, cc.AXIS_STATE_CLOSED_LOOP_CONTROL))
    fb.read(0.0)
    right, left, fix, counter = fb.take()
    assert right == pytest.approx((1.0, 0.5)) and left == pytest.approx((-1.0, -0.5))
    assert fix == pytest.approx((3.0, 4.0, 0.25), abs=1e-3) and counter == 0
    assert fb.take() is None                             # taken once
    assert fb.axis_ok == {l: True} and fb.hold_reason(0.0) is None
    # no frame at all for longer than the timeout, in wall time *and* in our own ticks
    late = 2 * POSE_TIMEOUT_TICKS * T
    for _ in range(POSE_TIMEOUT_TICKS - 1):
        fb.read(late)
        assert fb.hold_reason(late) is None              # too few of our ticks yet
    fb.read(late)
    assert fb.hold_reason(late) == "feedback silent"


def test_feedback_names_a_fix_failing_e2e_and_keeps_encoders_out_of_a_bad_burst():
    bus, c = FakeBus(), counters()
    fb = Feedback(bus, 2, T, c, Rejects("t"))
    bus.rx.extend(burst(2, (0.0, 0.0), (0.0, 0.0), (1.0, 1.0, 0.0), 0))
    fb.read(0.0)
    assert fb.take() is not None
    now = 0.0
    for k in range(1, POSE_TIMEOUT_TICKS + 3):
        now = k * 2 * T
        frames = burst(2, (0.1, 0.0), (0.1, 0.0), (1.0, 1.0, 0.0), k % 15)
        bad = frames[-1]
        bad.data = bytes(bad.data[:-1]) + bytes([bad.data[-1] ^ 0xFF])   # CRC broken
        bus.rx.extend(frames)
        fb.read(now)
        s = fb.take()
        assert s is not None and s[2] is None            # encoders committed, no fix
    assert c["pose_not_ok"] == POSE_TIMEOUT_TICKS + 2
    assert fb.hold_reason(now).startswith("pose e2e ")


# --- estimator ------------------------------------------------------------------------------
def own_estimate(c=None):
    return OwnEstimate(quantised_filter(0.0), RobotParams.nominal(SCN), RATE, c)


def test_estimator_odometry_from_wheel_travel_then_the_fix():
    p = RobotParams.nominal(SCN)
    c = counters()
    own = own_estimate(c)
    s0 = ((0.0, 0.0), (0.0, 0.0), (2.0, 3.0, 0.0), 0)
    st = estimate_own(own, s0, 0.0, 0)
    assert (st.x, st.y, st.theta) == pytest.approx((2.0, 3.0, 0.0), abs=1e-3)
    # both wheels 0.1 rad forward: the robot moves r * 0.1 along x (the fix agrees)
    turns = 0.1 / (2 * math.pi)
    r_side, l_side = cc.wheel_to_axis("right", turns), cc.wheel_to_axis("left", turns)
    x1 = 2.0 + p.wheel_radius * 0.1
    s1 = ((r_side, 0.0), (l_side, 0.0), (x1, 3.0, 0.0), 1)
    st = estimate_own(own, s1, T, 1)
    assert st.x == pytest.approx(x1, abs=1e-3) and own.fresh(T)
    # a burst one tick old is extrapolated to the tick and counted
    s2 = ((r_side, 0.0), (l_side, 0.0), (x1, 3.0, 0.0), 1)
    estimate_own(own, s2, 2 * T, 2)
    assert c["old_bursts"] == 1
    # no burst: counted stale, the pose extrapolated at the last (v, w)
    estimate_own(own, None, 3 * T, 3)
    assert c["stale_fix_ticks"] == 1


def test_estimator_rebases_on_a_count_jump():
    c = counters()
    own = own_estimate(c)
    estimate_own(own, ((0.0, 0.0), (0.0, 0.0), (2.0, 3.0, 0.0), 0), 0.0, 0)
    jump = 10 * ENCODER_JUMP
    st = estimate_own(own, ((jump, 0.0), (cc.wheel_to_axis("left", jump), 0.0), None, None), T)
    assert c["encoder_jumps"] == 1
    assert st.x == pytest.approx(2.0, abs=1e-3)          # not moved by the restarted counts


def test_estimator_predicts_v_from_torques_when_encoders_stop():
    own = own_estimate()
    estimate_own(own, ((0.0, 0.0), (0.0, 0.0), (2.0, 3.0, 0.0), 0), 0.0, 0)
    st = own.velocities(0.0, own.estimate(0.0))
    assert st.v == 0.0
    for k in range(1, 4):
        own.commanded(1.0, 1.0, (k - 1) * T)             # forward torque on both wheels
        st = own.velocities(k * T, own.estimate(k * T))
    assert st.v > 0.0                                     # predicted, not held at 0


# --- axis supervisor ------------------------------------------------------------------------
def test_axes_rearm_a_tripped_axis_with_the_arming_sequence_once_per_heartbeat():
    bus, c = FakeBus(), counters()
    fb = Feedback(bus, 2, T, c, Rejects("t"))
    axes = AxisSupervisor(fb, CommandOutput(bus, 2, FakeClock(), c), c)
    l, r = fb.nodes
    axes.arm()
    first = [(m.arbitration_id, bytes(m.data)) for m in bus.sent]
    assert first == [(m.arbitration_id, bytes(m.data)) for n in (l, r) for m in arm_frames(n)]
    bus.sent.clear()
    bus.rx.append(cc.heartbeat(l, cc.AXIS_ERROR_WATCHDOG_TIMER_EXPIRED, cc.AXIS_STATE_IDLE))
    bus.rx.append(cc.heartbeat(r, 0, cc.AXIS_STATE_CLOSED_LOOP_CONTROL))
    fb.drain(1.0)
    assert axes.hold_reason() == "axes not armed"
    assert axes.supervise(1.0) is None
    assert [(m.arbitration_id, bytes(m.data)) for m in bus.sent] == \
        [(m.arbitration_id, bytes(m.data)) for m in arm_frames(l)]
    assert axes.supervise(1.01) is None and len(bus.sent) == 3   # not again before a heartbeat
    assert c["watchdog_rearms"] == 1
    bus.rx.append(cc.heartbeat(l, 0, cc.AXIS_STATE_CLOSED_LOOP_CONTROL))
    fb.drain(1.02)
    assert axes.hold_reason() is None and axes.armed(0.5) and not axes.armed(1.5)


def test_axes_estop_is_fatal():
    bus, c = FakeBus(), counters()
    fb = Feedback(bus, 2, T, c, Rejects("t"))
    axes = AxisSupervisor(fb, CommandOutput(bus, 2, FakeClock(), c), c)
    bus.rx.append(cc.heartbeat(fb.right, cc.AXIS_ERROR_ESTOP_REQUESTED, cc.AXIS_STATE_IDLE))
    fb.drain(0.0)
    assert axes.supervise(0.0) == f"axis {fb.right} error 0x{cc.AXIS_ERROR_ESTOP_REQUESTED:08X}"


# --- leader input ---------------------------------------------------------------------------
class Watch:
    alive = True

    def is_alive(self, key):
        return self.alive


def test_leader_input_says_why_there_is_no_leader():
    c, watch = counters(), Watch()
    li = LeaderInput(SCN, 2, Rejects("t"), c, watch, "alive/robot/1")
    assert li.read(0.0, 0.0, 0.0, T).why == "leader pose missing"
    li.offer(Pose(1, 1, 0.0, 5.0, 5.0, 0.7, 0.0, 0.0, "run"), 0.001)
    got = li.read(0.002, 0.0, 0.0, T)
    assert got.state is not None and got.why == "" and got.newest.seq == 1
    assert got.state.x == pytest.approx(5.0)
    later = SCN.follower["staleness_limit"] + 0.1
    assert li.read(later, later, 0.0, T).why == "leader stale"
    watch.alive = False
    assert li.read(later, later, 0.0, T).why == "leader lost (liveliness)"
    assert c["leader_missing"] == 3
    assert LeaderInput(SCN, 1, Rejects("t"), c).read(0.0, 0.0, 0.0, T) == (None, "", None, None)


# --- control (the core's step) --------------------------------------------------------------
def test_control_steps_the_core_and_holds_with_the_safe_stop():
    c = counters()
    ctl = Control(SCN, 1, RobotParams.nominal(SCN), RATE, c)
    own = State(*SCN.robot_by_id(1).start)
    obstacles = propagated([[40.0, 40.0]], [1.0], [[0.0, 0.0]], 0.0)
    out = ctl.step(0.0, own, LeaderView(None, "", None), obstacles, np.zeros((0, 2)), None)
    assert out.mode == "run" and out.cmd is not None and math.isnan(out.ferr)
    moving = own._replace(v=0.3)
    held = ctl.hold("feedback silent", moving, fresh=True)
    assert (held.mode, held.reason, held.cmd) == ("hold", "feedback silent", None)
    assert held.tau_right < 0 and held.tau_left < 0          # braking forwards motion
    assert c["hold_ticks"] == 1
    ctl.step(2 * T, moving, LeaderView(None, "", None), obstacles, np.zeros((0, 2)), None)
    assert ctl.agent.resumes == 1 and not ctl.held           # resumed where it stands
    for _ in range(200):
        ctl.hold("feedback silent", own, fresh=False)         # model braking to rest
    ctl.step(3 * T, own, LeaderView(None, "", None), obstacles, np.zeros((0, 2)), None)
    assert c["reseeds"] == 1


def test_control_follower_slot_error_and_leaderless_stop():
    ctl = Control(SCN, 2, RobotParams.nominal(SCN), RATE, counters())
    spec = SCN.robot_by_id(2)
    lead = State(*SCN.robot_by_id(1).start)
    obstacles = propagated([[40.0, 40.0]], [1.0], [[0.0, 0.0]], 0.0)
    out = ctl.step(0.0, State(*spec.start), LeaderView(lead, "", None), obstacles,
                   np.zeros((0, 2)), None)
    assert out.mode in ("run", "done") and out.ferr < 0.05         # starts in its slot
    off = State(*spec.start)._replace(x=spec.start[0] + 1.0)
    assert ctl.slot_error(off, lead) == pytest.approx(1.0, abs=0.05)
    out = ctl.step(T, State(*spec.start), LeaderView(None, "leader stale", None), obstacles,
                   np.zeros((0, 2)), None)
    assert (out.mode, out.reason) == ("hold", "leader stale")


def test_obstacles_move_on_to_the_tick():
    c, r, v = propagated([[1.0, 2.0]], [0.5], [[1.0, -2.0]], 0.5)
    assert c.tolist() == [[1.5, 1.0]] and r.tolist() == [0.5] and v.shape == (1, 2)


finite = st.floats(-50.0, 50.0, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(finite, finite, st.floats(0.01, 5.0), finite, finite), max_size=6),
       st.floats(-2.0, 2.0, allow_nan=False), st.booleans())
def test_the_robots_obstacle_rows_are_the_cores_rows_of_the_propagated_arrays(obs, dt, still):
    """The robot's rows, built without arrays (and kept for a static world), are the floats
    formation.core.world.obstacle_rows makes of :func:`propagated`'s arrays."""
    from formation.core.obstacles import is_static, propagated_rows
    from formation.core.world import obstacle_rows
    if still:
        obs = [(cx, cy, r, 0.0, 0.0) for cx, cy, r, _, _ in obs]
    centers = tuple((cx, cy) for cx, cy, _, _, _ in obs)
    radii = tuple(r for _, _, r, _, _ in obs)
    vels = tuple((vx, vy) for _, _, _, vx, vy in obs)
    want = obstacle_rows(propagated(centers, radii, vels, dt))
    assert propagated_rows(centers, radii, vels, dt) == want
    assert is_static(vels) == all(vx == 0.0 and vy == 0.0 for vx, vy in vels)
    robot = SimpleNamespace(world=Obstacles(1, 3.0, 3.0, centers, radii, vels), _rows_of=None,
                            _rows=None)
    for t in (3.0 + dt, 3.0 + 2 * dt):          # a static world's rows: kept, still equal
        assert Robot.obstacles(robot, t) == obstacle_rows(propagated(centers, radii, vels, t - 3.0))


# --- command output -------------------------------------------------------------------------
def test_command_output_sends_both_torques_and_counts_a_failed_bus():
    bus, c = FakeBus(), counters()
    out = CommandOutput(bus, 2, FakeClock(7.0), c)
    out.torque(0.5, -0.25)
    got = {cc.decode(m)[1]: cc.decode(m)[2]["input_torque"] for m in bus.sent}
    assert got[out.right] == pytest.approx(cc.wheel_to_axis("right", 0.5), abs=1e-3)
    assert got[out.left] == pytest.approx(cc.wheel_to_axis("left", -0.25), abs=1e-3)
    assert out.torque_sent == 7.0 and c["can_tx"] == 2
    bus.broken = True
    out.idle()
    assert c["can_errors"] == 3


# --- recorder -------------------------------------------------------------------------------
def test_recorder_rows_and_stream(tmp_path):
    from agents.control import Output
    from protocol import records
    rec = Recorder(2, 1.0, RATE, tmp_path)
    ctl = Control(SCN, 1, RobotParams.nominal(SCN), RATE, counters())
    own = State(*SCN.robot_by_id(1).start)
    obstacles = propagated([[40.0, 40.0]], [1.0], [[0.0, 0.0]], 0.0)
    stepped = ctl.step(0.0, own, LeaderView(None, "", None), obstacles, np.zeros((0, 2)), None)
    rec.leader_age(0, 0.0015)
    rec.row(0, 0.0, own, stepped)
    rec.row(1, T, own, Output(0.1, 0.2, "hold", "feedback silent"))
    rec.row(10 ** 6, 0.0, own, stepped)                   # past the record: ignored
    assert rec.rec["x_ref"][0] == stepped.cmd.ref.x and math.isnan(rec.rec["x_ref"][1])
    assert rec.rec["mode"][:2].tolist() == [MODE_CODES["run"], MODE_CODES["hold"]]
    assert rec.rec["leader_age"][0] == 0.0015 and rec.rec["tau_left"][1] == 0.2
    rec.stream_tick(0, math.nan, "run", None)
    rec.stream_tick(1, math.nan, "hold", None)
    rec.close()
    topics = [topic for topic, *_ in records.read(rec.writer.path)]
    assert topics.count("/robot2/control") == 2 and topics.count("/robot2/reference") == 1


def _recorded(tmp_path, name, batch, monkeypatch, seed=5, ticks=95, flush_at=50):
    """A recorder streamed over random rows, a status every 37 ticks and a loop sample per
    tick; its file's messages while it is still open after the flush at ``flush_at`` (what
    a SIGKILL would leave) and once closed."""
    import random

    from agents import recorder as recorder_mod
    from agents.control import Output
    from agents.loop import LoopTiming
    from protocol import records
    monkeypatch.setattr(recorder_mod, "STREAM_BATCH", batch)
    rng = random.Random(seed)
    d = tmp_path / name
    d.mkdir()
    rec = Recorder(2, 1.0, RATE, d)
    rec.writer.due = lambda: False
    stats = LoopTiming(T, lambda x: x)
    cut = None
    for k in range(ticks):
        ref = SimpleNamespace(x=rng.uniform(-5, 5), y=rng.uniform(-5, 5), theta=rng.uniform(-3, 3),
                              v=rng.random(), w=rng.random())
        cmd = SimpleNamespace(ref=ref, s1=rng.random(), s2=rng.random(), done=rng.random() < 0.1)
        out = Output(rng.random(), rng.random(), "run", "", cmd if rng.random() < 0.8 else None,
                     rng.random())
        own = State(rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(-3, 3), rng.random(), 0.0)
        if rng.random() < 0.7:
            rec.leader_age(k, rng.random() * 0.01)
        rec.row(k, k * T, own, out)
        stats.add(k * T, k * T + 1e-4, 2e-4)
        rec.writer.due = (lambda: True) if k == flush_at else (lambda: False)
        rec.stream_tick(k, out.ferr, "run", stats)
        if k == flush_at:
            cut = list(records.read(rec.writer.path))
        if k % 37 == 36:
            rec.stream_status(k * T, "run", "", 0, {"can_rx": k})
    rec.close()
    return cut, list(records.read(rec.writer.path))


def test_the_batched_stream_is_the_stream_of_one_tick_at_a_time(tmp_path, monkeypatch):
    """Rows written ten ticks at a time: the same messages in the same order as tick by
    tick (status and loop messages between them included), and a flush still puts every
    row up to its tick on disk, so a SIGKILL loses no more than before."""
    for seed in (5, 6, 7):
        cut1, all1 = _recorded(tmp_path, f"one{seed}", 1, monkeypatch, seed)
        cut10, all10 = _recorded(tmp_path, f"ten{seed}", 10, monkeypatch, seed)
        assert all10 == all1 and cut10 == cut1
        controls = [json.loads(data)["k"] for topic, _, _, data in cut10
                    if topic == "/robot2/control"]
        assert controls == list(range(51))


# --- status ---------------------------------------------------------------------------------
def test_status_schedule_once_a_second_on_the_robots_own_tick_and_on_changes():
    s = StatusSchedule(3, 100.0, 1.0)
    s.last = ("run", "")
    due = [k for k in range(1, 300) if s.zenoh(k, "run", "")]
    assert due == [11, 111, 211]                          # robot 3's slot: 3 * 37 % 100
    assert s.zenoh(5, "hold", "feedback silent") and not s.zenoh(6, "hold", "feedback silent")
    assert [k for k in range(30) if s.can(k)] == [3, 13, 23]


def test_status_reporter_publishes_status_and_can_flags():
    bus, c, pub = FakeBus(), counters(), FakePublisher()
    rep = StatusReporter(2, RATE, FakeClock(), pub, CommandOutput(bus, 2, FakeClock(), c), c)
    rep.publish(3.0, "hold", "leader stale", None, {"hold_ticks": 4})
    st = Status.decode(pub.payloads[0])
    assert (st.robot_id, st.mode, st.reason, st.counters["hold_ticks"]) == (2, "hold", "leader stale", 4)
    rep.send_can("hold", "leader stale", None)
    _, _, sig = cc.decode(bus.sent[0])
    flags = {k: v for k, v in sig.items() if "timeout" in k}
    assert flags and all((v == 1) == ("leader" in k) for k, v in flags.items()), sig


# --- pose exchange (the shared decode-and-check) -------------------------------------------
def test_pose_on_key_checks_the_keys_id():
    p = Pose(3, 1, 0.0, 1.0, 2.0, 0.0, 0.0, 0.0, "run")
    assert pose_on_key(keys.pose_key("t", 3), p.encode()) == p
    with pytest.raises(ProtocolError) as e:
        pose_on_key(keys.pose_key("t", 4), p.encode())
    assert e.value.kind == "id_mismatch"


def exchange(rid=2, session=None, c=None):
    c = counters() if c is None else c
    rejects = Rejects("t")
    li = LeaderInput(SCN, rid, rejects, c, Watch(), "k")
    ex = PoseExchange(SCN, rid, session or FakeSession(), "t", FakeClock(), c, rejects, li)
    return ex, li, c


def test_pose_exchange_callbacks_share_the_decode_and_check():
    ex, li, c = exchange()
    ex.subscribe(*SCN.robot_by_id(2).start[:2])
    forged = Pose(1, 5, 0.0, 5.0, 5.0, 0.7, 0.0, 0.0, "run").encode()
    ex._on_pose(Sample(keys.pose_key("t", 3), forged))           # id 1 on robot 3's key
    near_key = keys.near_key("t", 3, 0, 0)
    ex._on_near(Sample(near_key, forged))                        # the same on a near key
    assert c["zenoh_errors"] == 2 and 1 not in ex.poses
    ex._on_near(Sample(keys.near_key("t", 1, 0, 0), forged))     # our leader: full rate only
    assert c["zenoh_errors"] == 2 and 1 not in ex.poses and not li.link.inbox
    ex._on_pose(Sample(keys.pose_key("t", 1), forged))
    assert ex.poses[1].seq == 5 and len(li.link.inbox) == 1
    ex._on_near(Sample(near_key, Pose(3, 9, 0.0, 5.0, 6.0, 0.7, 0.0, 0.0, "run").encode()))
    assert ex.poses[3].seq == 9


def test_the_full_rate_subscribers_know_their_keys_id_and_check_alike():
    session = FakeSession()
    ex, li, c = exchange(session=session)
    ex.subscribe(*SCN.robot_by_id(2).start[:2])
    forged = Pose(1, 5, 0.0, 5.0, 5.0, 0.7, 0.0, 0.0, "run").encode()
    on_own, on_leader = session.subs[keys.pose_key("t", 2)], session.subs[keys.pose_key("t", 1)]
    on_own(Sample(keys.pose_key("t", 2), forged))                # id 1 on our own key
    on_leader(Sample(keys.pose_key("t", 1), b"\x00garbage"))
    assert c["zenoh_errors"] == 2 and 1 not in ex.poses and not li.link.inbox
    assert {k: v for k, v in ex.rejects.snapshot().items() if k.startswith("rej_pose_")} == \
        {"rej_pose_id_mismatch": 1, "rej_pose_not_msgpack": 1}
    on_leader(Sample(keys.pose_key("t", 1), forged))
    assert ex.poses[1].seq == 5 and len(li.link.inbox) == 1 and c["rx_pose"] == 3


def test_pose_exchange_retries_a_cell_it_could_not_subscribe():
    spec = SCN.robot_by_id(2)
    probe, _, _ = exchange()
    cells = probe.hood.square(spec.start[0], spec.start[1], probe.hood.radius)
    bad = sorted(cells)[0]
    session = FakeSession(fail={keys.near_cell_key("t", *bad)})
    ex, _, c = exchange(session=session)
    ex.subscribe(*spec.start[:2])
    assert bad not in ex.hood.cells and c["zenoh_errors"] == 1
    session.fail.clear()
    ex.follow(*spec.start[:2])                                   # same place: tried again
    assert bad in ex.hood.cells and keys.near_cell_key("t", *bad) in session.subs


# --- the whole tick -------------------------------------------------------------------------
def test_a_tick_reads_updates_and_writes(tmp_path):
    from agents.robot import Robot
    bus, session, clock = FakeBus(), FakeSession(), FakeClock(0.0)
    robot = Robot(SCN, 1, clock, bus, session, "t", str(tmp_path))
    robot.world = Obstacles(1, 0.0, 0.0, ((40.0, 40.0),), (1.0,), ((0.0, 0.0),))
    robot.t0 = 0.0
    l, r = robot.feedback.nodes
    for n in (l, r):
        bus.rx.append(cc.heartbeat(n, 0, cc.AXIS_STATE_CLOSED_LOOP_CONTROL))
    sx, sy, sth = SCN.robot_by_id(1).start
    bus.rx.extend(burst(1, (0.0, 0.0), (0.0, 0.0), (sx, sy, sth), 0))
    robot.start()
    robot.tick(0, 0.0)
    assert robot.mode == "run"
    torques = [m for m in bus.sent if m.arbitration_id & 0x1F == cc.CMD_SET_INPUT_TORQUE]
    assert len(torques) == 2
    pose = Pose.decode(robot.exchange.pub_pose.payloads[-1])
    assert (pose.x, pose.y, pose.mode) == (pytest.approx(sx, abs=1e-3), pytest.approx(sy, abs=1e-3), "run")
    assert robot.recorder.rec["x_ref"][0] == robot.recorder.rec["x_ref"][0]   # stepped
    assert Status.decode(session.pubs[keys.status_key("t", 1)].payloads[-1]).mode == "run"
    # no feedback for the timeout: the tick holds on the safe stop and says why
    for k in range(1, POSE_TIMEOUT_TICKS + 3):
        clock.t = k * T
        robot.tick(k, clock.t)
    assert (robot.mode, robot.reason) == ("hold", "feedback silent")
    assert robot.recorder.rec["mode"][POSE_TIMEOUT_TICKS + 2] == MODE_CODES["hold"]
    robot.shutdown()
    assert (tmp_path / "robot1.npz").exists() and (tmp_path / "timing-robot1.json").exists()
