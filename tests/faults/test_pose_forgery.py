"""Issue 13 on real processes: forged leader poses put on robot 1's pose key from the
test's own Zenoh session (y + 3 m, seq + 1e6, stamp and position extrapolated to the put,
100 Hz for 3 s) during paper-static's straight start.  The followers stay in their slots,
robot 2's status counts the rejected poses, and no genuine pose is rejected after the
forgery stops.  Numbers printed with -s."""
import threading
import time

import pytest

from fault_helpers import SPEED, formation_error, safety
from formation.core.agent import State
from formation.core.leader_estimate import predict
from protocol import keys
from protocol.errors import ProtocolError
from protocol.messages import Pose

pytestmark = pytest.mark.slow
FORGE_T = 2.0               # scenario s: the formation at speed on its straight start
FORGE_FOR = 3.0             # s of forgery
RATE = 100.0                # forged puts per (clock) second
AFTER = 3.0                 # s watched after the forgery
REJECTED = ("out_of_order", "duplicate", "implausible", "future", "seq_jump", "resync")


class Forger:
    """The issue's attacker: only zenoh + msgpack, the leader's newest pose moved 3 m."""

    def __init__(self, s):
        self.s = s
        self.key = keys.pose_key(s.team, 1)
        self.latest = None
        self.sub = s.session.declare_subscriber(self.key, self._on_pose)
        self.pub = s.session.declare_publisher(self.key)
        self.puts = 0

    def _on_pose(self, sample):
        try:
            p = Pose.decode(sample.payload)
        except ProtocolError:
            return
        if p.seq < 500_000:                 # not one of ours (those are seq + 1e6)
            self.latest = p

    def clock(self) -> float:
        return (time.monotonic() - self.s.epoch) * self.s.speed

    def run(self, duration: float) -> None:
        period = 1.0 / RATE / self.s.speed             # wall s
        start = time.monotonic()
        n = int(duration * RATE)
        for i in range(n):
            time.sleep(max(0.0, start + i * period - time.monotonic()))
            g = self.latest
            now = self.clock()
            e = predict(State(*g.state), now - g.stamp)
            self.pub.put(Pose(1, g.seq + 1_000_000, now, e.x, e.y + 3.0, e.theta, e.v, e.w,
                              g.mode).encode())
            self.puts += 1

    def close(self):
        for x in (self.sub, self.pub):
            try:
                x.undeclare()
            except Exception:
                pass


def _rejected(c: dict, prefix: str = "leader_") -> dict:
    return {k: c.get(prefix + k, 0) for k in REJECTED}


def test_forged_leader_poses_are_rejected_and_the_leader_is_heard_afterwards(stack):
    s = stack(duration=40.0)
    forger = Forger(s)
    try:
        s.start(run_until=FORGE_T)
        assert forger.latest is not None
        t_on = s.scn_time()
        th = threading.Thread(target=forger.run, args=(FORGE_FOR,), daemon=True)
        th.start()
        th.join(FORGE_FOR / SPEED + 10)
        off = time.monotonic()
        t_off = s.scn_time(off)
    finally:
        forger.close()
    # counters once the last forged pose has been through the loop, then at the end
    _, st2 = s.wait_status(2, lambda st: True, timeout=5, after=off + 0.3 / SPEED)
    _, st3 = s.wait_status(3, lambda st: True, timeout=5, after=off + 0.3 / SPEED)
    c2_off, c3_off = dict(st2.counters), dict(st3.counters)
    s.wait_time(t_off + AFTER, timeout=AFTER / SPEED + 10)
    end = time.monotonic()
    _, st2e = s.wait_status(2, lambda st: True, timeout=5, after=end)
    _, st3e = s.wait_status(3, lambda st: True, timeout=5, after=end)
    rcs = s.stop()
    assert set(rcs.values()) == {0}, rcs
    t, state, tau, ids = s.plant_record()
    fe = formation_error(s.scn, state, ids)
    sf = safety(s.scn, state)
    before = (t >= 1.0) & (t < t_on)
    during = (t >= t_on) & (t <= t_off + 0.5)
    after = (t > t_off + 0.5) & (t <= t_off + AFTER)
    worst = {rid: (round(float(fe[rid][before].max()), 4), round(float(fe[rid][during].max()), 4),
                   round(float(fe[rid][after].max()), 4)) for rid in fe}
    c2e = st2e.counters
    gained = c2e["leader_accepted"] - c2_off["leader_accepted"]
    elapsed = st2e.stamp - st2.stamp
    print(f"\nforged leader poses: {forger.puts} puts in {t_off - t_on:.2f} s from t = {t_on:.2f} s; "
          f"robot 2 counters then: leader {_rejected(c2_off)}, leader_reach_max_pct "
          f"{c2_off.get('leader_reach_max_pct')}, rej_leader_pose_implausible "
          f"{c2_off.get('rej_leader_pose_implausible', 0)}, rej_neighbour_pose_implausible "
          f"{c2_off.get('rej_neighbour_pose_implausible', 0)}; robot 3 rej_neighbour_pose_implausible "
          f"{c3_off.get('rej_neighbour_pose_implausible', 0)}; afterwards robot 2 accepted {gained} leader "
          f"poses in {elapsed:.2f} s, rejected {_rejected(c2e)} at the end (modes "
          f"{st2e.mode}/{st3e.mode}); slot error max before/during/after (m) {worst}; {sf}")
    n = forger.puts
    assert n >= 0.9 * FORGE_FOR * RATE
    # every forged pose reached robot 2 (ideal link) and was rejected as implausible, by
    # the leader estimate and by the neighbour table (robot 3's too: robot 1 is its neighbour)
    assert c2_off.get("leader_implausible", 0) >= 0.95 * n, c2_off
    assert c2_off.get("rej_leader_pose_implausible", 0) == c2_off["leader_implausible"]
    assert c2_off.get("rej_neighbour_pose_implausible", 0) >= 0.95 * n, c2_off
    assert c3_off.get("rej_neighbour_pose_implausible", 0) >= 0.95 * n, c3_off
    assert "leader_resync" not in c2e and "neighbour_resync" not in c2e
    # no genuine pose rejected after the forgery: the rejection counters did not move,
    # the leader's poses kept coming in at the control rate
    assert _rejected(c2e) == _rejected(c2_off), (_rejected(c2_off), _rejected(c2e))
    assert gained >= 0.9 * elapsed * RATE, (gained, elapsed)
    assert st2e.mode == "run" and st3e.mode == "run" and st2e.reason == st3e.reason == ""
    # the followers never left their slots (undisturbed: ~5 mm on this straight start)
    for rid, (b, d, a) in worst.items():
        assert d < 0.1 and a < 0.1 and d < b + 0.1, worst
    assert sf["collisions"] == 0
