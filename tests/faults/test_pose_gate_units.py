"""Issue 13 in the robot process's parts, without processes: the leader link and the
neighbour table gate forged poses, log each rejected kind once through Rejects and count
it for the status."""
import io

import numpy as np

from agents.estimator import NeighbourTable, neighbour_positions
from agents.faults import LeaderLink, Rejects
from formation.scenario import parse
from protocol.messages import Pose

BASE = {"scenario": {"name": "f", "duration": 10.0},
        "robots": [{"id": 1, "role": "leader", "start": [0, 0, 0], "goal": [5, 0]},
                   {"id": 2, "role": "follower", "leader": 1, "start": [-1, 0, 0],
                    "separation": 1.0, "bearing": 3.14159},
                   {"id": 3, "role": "follower", "leader": 2, "start": [-2, 0, 0],
                    "separation": 1.0, "bearing": 3.14159}]}
T = 0.01
SEQ0 = 100_000            # clock-grid tick index of t0
T0 = SEQ0 * T


def pose(rid, k, y=0.0, seq_add=0, stamp_add=0.0):
    """Robot rid driving along x at 0.5 m/s, its put of tick k (0.2 periods after it)."""
    t = k * T
    return Pose(rid, SEQ0 + k + seq_add, T0 + t + 0.002 + stamp_add, 0.5 * t, y, 0.0, 0.5, 0.0,
                "run")


def test_leader_link_rejects_forged_poses_and_logs_each_kind_once():
    scn = parse(BASE)
    err = io.StringIO()
    ll = LeaderLink(scn, 2, 0.5, True, rejects=Rejects("robot2", err))
    assert ll.belief.limits.max_speed == 0.5 and ll.belief.limits.rate == 100.0
    for k in range(400):
        now = T0 + k * T + 0.0035
        ll.offer(pose(1, k), now - 0.001)
        if 100 <= k < 300:
            ll.offer(pose(1, k, y=3.0, seq_add=1_000_000), now - 0.0005)       # implausible
            ll.offer(pose(1, k, seq_add=1_000_000), now - 0.0005)              # seq jump
            ll.offer(pose(1, k, stamp_add=5.0), now - 0.0005)                  # future
        ll.update(now, T0, T)
        est = ll.belief.estimate(k * T)
        assert est is not None and abs(est.y) < 1e-9 and abs(est.x - 0.5 * k * T) < 0.01
    c = ll.counters()
    print(f"\nleader link counters {c}")
    r = ll.rejects.snapshot()          # shared with the robot, which reports them
    assert c["leader_implausible"] == r["rej_leader_pose_implausible"] == 200
    assert c["leader_seq_jump"] == r["rej_leader_pose_seq_jump"] == 200
    assert c["leader_future"] == r["rej_leader_pose_future"] == 200
    assert c["leader_accepted"] == 400 and c["leader_reach_max_pct"] < 10
    lines = err.getvalue().splitlines()
    assert len(lines) == 3 and all("logged once per kind" in ln for ln in lines), lines


def test_neighbour_table_keeps_forged_poses_out_of_the_safety_filter():
    scn = parse(BASE)
    err = io.StringIO()
    rej = Rejects("robot2", err)
    table = NeighbourTable(scn)
    for k in range(300):
        now = T0 + k * T + 0.004
        for rid in (1, 3):
            assert table.offer(pose(rid, k, y=float(rid)), now, rej)
            assert not table.offer(pose(rid, k, y=rid + 3.0, seq_add=1_000_000), now, rej)
        pts = np.asarray(neighbour_positions(list(table.values()), now))
        assert abs(pts[:, 1] - [1.0, 3.0]).max() < 1e-9
    snap = rej.snapshot()
    assert snap == {"rej_neighbour_pose_implausible": 600}, snap
    assert len(err.getvalue().splitlines()) == 1
    # a stream that went silent for the resync timeout while another one keeps arriving
    # (e.g. an estimate that jumped): re-anchored, counted, logged once
    for k in range(300, 400):
        table.offer(pose(3, k, y=10.0), T0 + k * T + 0.004, rej)
    assert table.resyncs == 1 and table[3].y == 10.0
    assert "resync" in err.getvalue()
    # a pose of a robot the scenario does not know still gets a gate (both roles' limits)
    assert table.offer(pose(9, 0), T0, rej) and table.gates[9].limits.max_speed == 1.0
