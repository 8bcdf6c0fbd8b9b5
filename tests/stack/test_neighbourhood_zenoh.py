"""Issue 14 over real Zenoh (two peer sessions on 127.0.0.1, as two robot processes
have): two robots' subscription code (agents.robot.Robot: the cells around each, re-
declared as it moves; the decimated near puts) while they close head-on at the team's
top speed from 12 m apart.  Each has the other in its neighbour table before they are
within the safety filter's box + TRACK_LIMIT per axis, and never while beyond the rule's
radius plus a cell.  Numbers printed with -s."""
import time
from pathlib import Path

import pytest

from formation.clock import RealClock
from formation.core.agent import State
from formation.core.envelope import TRACK_LIMIT
from formation.core.neighbourhood import filter_box
from formation.scenario import load

pytestmark = pytest.mark.slow
SCN = load(Path(__file__).resolve().parents[2] / "scenarios" / "paper-static.toml")


def test_two_robots_closing_hear_each_other_before_the_filter_needs_them():
    from agents.robot import Robot
    from protocol.zenoh_config import free_tcp_port, open_session, peer_config
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    s2 = open_session(peer_config(listen=[ep]))
    s3 = open_session(peer_config(connect=[ep]))
    team = f"hood-{time.monotonic_ns()}"
    clock = RealClock()
    robots = []
    try:
        time.sleep(0.5)                              # the peers connected
        # robots 2 and 3 are followers of robot 1 (not running): they hear each other on
        # the near keys only
        r2 = Robot(SCN, 2, clock, None, s2, team, None)
        r3 = Robot(SCN, 3, clock, None, s3, team, None)
        robots = [r2, r3]
        speed = SCN.follower["max_speed"]            # the gate's role limit (1.0 m/s)
        need = filter_box(SCN) + TRACK_LIMIT
        y0, start = 0.37, 12.0
        first_heard = {}
        t_begin = clock.now()
        k = 0
        while True:
            k += 1
            time.sleep(max(0.0, t_begin + k * r2.T - clock.now()))
            now = clock.now()
            dt = now - t_begin
            x2 = -start / 2 + speed * dt
            x3 = start / 2 - speed * dt
            gap = x3 - x2
            r2.publish_pose(now, State(x2, y0, 0.0, speed, 0.0))
            r3.publish_pose(now, State(x3, y0 + 0.2, 3.14159, speed, 0.0))
            for me, other in ((r2, 3), (r3, 2)):
                if other in me.poses and me.rid not in first_heard:
                    first_heard[me.rid] = gap
            if gap <= need:
                break
        print(f"\nheard at gaps {first_heard} m (filter needs {need:.2f} m, rule radius "
              f"{r2.hood.radius:.2f} m, cell {r2.hood.cell:.2f} m); cells r2 {len(r2.hood.cells)}, "
              f"near rx r2 {r2.counters['rx_near']} r3 {r3.counters['rx_near']}, "
              f"resubscribes {r2.counters.get('near_resubscribes')}")
        assert set(first_heard) == {2, 3}, first_heard
        for rid, gap in first_heard.items():
            assert need < gap <= r2.hood.radius + 2 * r2.hood.cell, (rid, gap)
        assert r2.counters["zenoh_errors"] == r3.counters["zenoh_errors"] == 0
        assert not any(k.startswith("rej_") for k in r2.all_counters()), r2.all_counters()
    finally:
        for r in robots:
            for sub in (*r.sub_poses, *r.near_subs.values(), r.sub_world):
                try:
                    sub.undeclare()
                except Exception:
                    pass
            if r.leader_watch is not None:
                r.leader_watch.close()
        s3.close()
        s2.close()
