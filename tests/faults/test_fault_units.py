"""Fault injection building blocks without processes: the CAN fault bus, the scenario's
[[can_faults]] schema, the leader link of the robot process, the safe stop."""
import math

import can
import pytest

from agents.faults import LeaderLink, Rejects, SafeStop, agent_at, link_seed
from formation.core.params import RobotParams
from formation.scenario import ScenarioError, parse
from protocol import can_codec as cc
from protocol.e2e import E2EReceiver, E2EStatus
from protocol.fault_bus import FaultBus, corrupted
from protocol.messages import Pose

BASE = {"scenario": {"name": "f", "duration": 10.0},
        "robots": [{"id": 1, "role": "leader", "start": [0, 0, 0], "goal": [5, 0]},
                   {"id": 2, "role": "follower", "leader": 1, "start": [-1, 0, 0],
                    "separation": 1.0, "bearing": 3.14159}]}


class FakeBus:
    def __init__(self):
        self.rx: list = []
        self.tx: list = []

    def send(self, msg, timeout=None):
        self.tx.append(msg)

    def recv(self, timeout=None):
        return self.rx.pop(0) if self.rx else None

    def shutdown(self):
        pass

    def fileno(self):
        return 42


def fault(kind, **kw):
    f = {"robot": 1, "kind": kind, "start": 1.0, "duration": 1.0, "probability": 1.0,
         "delay": 0.02, "direction": "rx"}
    f.update(kw)
    return f


def drain(bus):
    out = []
    while (m := bus.recv(0.0)) is not None:
        out.append(m)
    return out


def test_scenario_can_faults_schema():
    scn = parse({**BASE, "can_faults": [{"robot": 2, "kind": "silent", "start": 3, "duration": 1}]})
    (f,) = scn.extra["can_faults"]
    assert f == {"robot": 2, "kind": "silent", "start": 3.0, "duration": 1.0, "probability": 1.0,
                 "delay": 0.02, "direction": "rx"}
    for bad, key in (({"robot": 9, "kind": "drop", "start": 0, "duration": 1}, "can_faults[0].robot"),
                     ({"robot": 1, "kind": "melt", "start": 0, "duration": 1}, "can_faults[0].kind"),
                     ({"robot": 1, "kind": "drop", "start": 0, "duration": 1, "probability": 1.5},
                      "can_faults[0].probability"),
                     ({"robot": 1, "kind": "drop", "start": 0}, "can_faults[0].duration")):
        with pytest.raises(ScenarioError, match=key.replace("[", r"\[").replace("]", r"\]")):
            parse({**BASE, "can_faults": [bad]})
    assert parse(BASE).extra["can_faults"] == ()


def test_fault_windows_kinds_and_directions():
    t = [0.5]
    inner = FakeBus()
    bus = FaultBus(inner, [fault("drop"), fault("silent", start=3.0, direction="tx")],
                   seed=1, time_fn=lambda: t[0])
    hb = cc.heartbeat(2, 0, 8)
    inner.rx = [hb, hb]
    assert len(drain(bus)) == 2                          # before the window
    t[0] = 1.5
    inner.rx = [hb, hb, hb]
    assert drain(bus) == [] and bus.counts == {"rx_drop": 3}
    t[0] = 2.0                                           # window is [start, start + duration)
    inner.rx = [hb]
    assert len(drain(bus)) == 1
    bus.send(hb)
    t[0] = 3.5
    bus.send(hb)
    assert len(inner.tx) == 1 and bus.counts["tx_silent"] == 1
    assert bus.fileno() == 42                            # the rest is the inner bus's


def test_corrupt_breaks_the_e2e_crc_only():
    t = [1.5]
    inner = FakeBus()
    bus = FaultBus(inner, [fault("corrupt")], time_fn=lambda: t[0])
    pose = cc.pose(1, 1.0, 2.0, 0.3, 4)
    enc = cc.encoder_estimates(2, 1.0, 0.5)
    inner.rx = [pose, enc]
    got_pose, got_enc = drain(bus)
    assert bytes(got_enc.data) == bytes(enc.data)
    rx = E2EReceiver(timeout=0.1)
    assert cc.decode_e2e(got_pose, rx, 0.0)[0] is E2EStatus.WRONG_CRC
    assert cc.decode_e2e(pose, rx, 0.0)[0] is E2EStatus.OK
    assert bus.counts == {"rx_corrupt": 1}
    assert not cc.crc_ok(corrupted(cc.robot_status(1, cc.MODE_RUNNING, 3)))


def test_delay_and_duplicate():
    t = [1.0]
    inner = FakeBus()
    bus = FaultBus(inner, [fault("delay", delay=0.05), fault("duplicate", start=5.0)],
                   time_fn=lambda: t[0])
    hb = cc.heartbeat(2, 0, 8)
    inner.rx = [hb]
    assert drain(bus) == []
    t[0] = 1.049
    assert drain(bus) == []
    t[0] = 1.05
    assert len(drain(bus)) == 1
    t[0] = 5.5
    inner.rx = [hb]
    assert len(drain(bus)) == 2
    assert bus.counts == {"rx_delay": 1, "rx_duplicate": 1}


def test_probability_is_seeded():
    def run(seed):
        inner = FakeBus()
        bus = FaultBus(inner, [fault("drop", probability=0.3)], seed=seed, time_fn=lambda: 1.5)
        inner.rx = [cc.heartbeat(2, 0, 8)] * 1000
        return len(drain(bus))
    assert run(3) == run(3)
    assert 600 < run(3) < 800


def _pose(seq, stamp, x=0.0, v=1.0):
    return Pose(1, seq, stamp, x, 0.0, 0.0, v, 0.0, "run")


def test_leader_link_ideal_and_impaired():
    scn = parse(BASE)
    ll = LeaderLink(scn, 2, staleness_limit=0.5, prediction=True)
    assert ll.link is None
    t0, T = 10.0, 0.01
    ll.offer(_pose(1, t0 + 0.002), t0 + 0.003)
    ll.offer(_pose(1, t0 + 0.002), t0 + 0.003)           # duplicate
    assert len(ll.update(t0 + 0.005, t0, T)) == 2
    assert ll.belief.counters == {"accepted": 1, "out_of_order": 0, "duplicate": 1}
    est = ll.belief.estimate(0.1)
    assert est.x == pytest.approx(0.1)                   # predicted forward at v = 1
    assert ll.belief.estimate(0.6) is None               # stale
    scn = parse({**BASE, "scenario": {"name": "f", "duration": 10.0, "seed": 4},
                 "link": {"latency": 0.1}})
    ll = LeaderLink(scn, 2, 0.5, True)
    assert ll.link is not None and ll.link.rng.random() == __import__("random").Random(
        link_seed(scn, 2)).random()
    ll = LeaderLink(scn, 2, 0.5, True)
    ll.offer(_pose(1, t0 + 0.002), t0 + 0.003)
    assert ll.update(t0 + 0.1, t0, T) == []
    assert len(ll.update(t0 + 0.1031, t0, T)) == 1


def test_rejects_count_per_kind_and_log_once(capsys):
    r = Rejects("robot2")
    for _ in range(3):
        r.reject("zenoh", "bad_version", "v=7")
    r.reject("can", "wrong_dlc", "x")
    assert r.snapshot() == {"rej_zenoh_bad_version": 3, "rej_can_wrong_dlc": 1}
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2


def test_safe_stop_brakes_to_rest_open_loop():
    scn = parse(BASE)
    p = RobotParams.nominal(scn)
    from formation.core.dynamics import Plant
    plant = Plant.from_scenario(scn)
    plant.state[0, 3], plant.state[0, 4] = 0.5, 0.3
    s = SafeStop(p, 100.0)
    s.start(0.5, 0.3)
    for k in range(100):
        tr, tl, rest = s.step()                          # no measurement: model only
        plant.step([[tr, tl], [0.0, 0.0]], 0.01, k * 0.01)
    assert rest and abs(plant.state[0, 3]) < 0.01 and abs(plant.state[0, 4]) < 0.01
    # braking distance at STOP_DECEL = 1 m/s^2 from 0.5 m/s: 0.125 m (plus a tick)
    assert math.hypot(*plant.state[0, :2]) < 0.14


def test_agent_at_starts_the_core_from_the_given_pose():
    scn = parse(BASE)
    ag = agent_at(scn, 2, (3.0, 1.0, 0.5))
    import numpy as np
    from formation.core.agent import State
    obstacles = (np.zeros((0, 2)), np.zeros(0), np.zeros((0, 2)))
    cmd = ag.step(0.0, State(3.0, 1.0, 0.5), State(4.0, 1.0, 0.5), obstacles, np.zeros((0, 2)))
    assert math.hypot(cmd.ref.x - 3.0, cmd.ref.y - 1.0) < 0.05


def test_velocity_predictor_follows_the_commanded_torques():
    from agents.faults import VelocityPredictor
    from formation.core.dynamics import Plant
    scn = parse(BASE)
    plant = Plant.from_scenario(scn)
    pred = VelocityPredictor(RobotParams.nominal(scn), 100.0)
    pred.measured(0.0, 0.0, 0.0)
    for k in range(0, 50, 2):                        # a command every other tick (skipped ticks)
        tau = (0.3, 0.1) if k < 25 else (-0.2, -0.2)
        pred.commanded(*tau, k * 0.01)
        plant.step([tau, [0.0, 0.0]], 0.02, k * 0.01)
    v, w = pred.at(0.5)
    assert pred.stale == 25
    assert v == pytest.approx(plant.state[0, 3], abs=1e-9)
    assert w == pytest.approx(plant.state[0, 4], abs=1e-9)


def test_send_many_applies_the_faults_frame_by_frame():
    from protocol.bus import send_burst
    t = [1.5]

    class ManyBus(FakeBus):
        bursts: list = []

        def send_many(self, msgs, timeout=None):
            self.bursts.append(list(msgs))

    inner = ManyBus()
    bus = FaultBus(inner, [fault("duplicate", direction="tx"), fault("silent", start=3.0, direction="tx")],
                   time_fn=lambda: t[0])
    a, b = cc.set_input_torque(2, 0.1), cc.set_input_torque(3, 0.2)
    send_burst(bus, [a, b])                           # FaultBus.send_many, not the inner one
    assert inner.bursts == [[a, a, b, b]] and bus.counts == {"tx_duplicate": 2}
    t[0] = 3.5
    send_burst(bus, [a, b])
    assert len(inner.bursts) == 1 and bus.counts["tx_silent"] == 2
    plain = FakeBus()                                 # a bus without send_many: frame by frame
    send_burst(plain, [a, b])
    assert plain.tx == [a, b]
