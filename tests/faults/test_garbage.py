"""Garbage on Zenoh keys (not msgpack, wrong schema version, NaN, missing fields, a pose
under another robot's key, a bad key) and bad CAN frames (wrong DLC, unknown ids, NaN
torque) injected into a running stack: rejected, counted per kind (exactly), logged once
per kind, never a crash, the formation keeps going."""
import math

import can
import msgpack
import numpy as np
import pytest

from fault_helpers import SPEED, Stack, formation_error, safety, scenario
from protocol import can_codec as cc
from protocol import keys
from protocol.messages import Pose

pytestmark = pytest.mark.slow
N = 25                      # copies of each bad input


def _pose_dict(**kw):
    d = {"v": 1, "k": "pose", "seq": 1, "ts": 1.0, "id": 1, "x": 0.0, "y": 0.0, "th": 0.0,
         "vel": 0.0, "om": 0.0, "mode": "run", "fth": 0.0, "fom": 0.0}
    d.update(kw)
    return d


def near_cell_of_leader(s) -> str:
    """The near-key selector of the cell robot 1 is in now (from the plant's truth)."""
    from formation.core.neighbourhood import Neighbourhood
    with s.cond:
        tr = s.truth[-1][1]
    x, y = tr.states[list(tr.robot_ids).index(1)][:2]
    return keys.near_cell_key(s.team, *Neighbourhood.for_scenario(s.scn).cell_of(x, y))


def test_garbage_is_rejected_counted_per_kind_and_logged_once(procs, tmp_path):
    from agents.runtime import open_can
    s = Stack(procs, tmp_path, scenario(tmp_path))
    bus = None
    try:
        s.start(run_until=2.0)
        team = s.team
        pose1 = keys.pose_key(team, 1)
        bad_zenoh = {
            "not_msgpack": (pose1, b"\xc1garbage"),
            "bad_version": (pose1, msgpack.packb(_pose_dict(v=7))),
            "not_finite": (pose1, msgpack.packb(_pose_dict(x=math.nan))),
            "bad_schema": (pose1, msgpack.packb({"v": 1, "k": "pose", "seq": 1})),
            "id_mismatch": (pose1, Pose(2, 1, 1.0, 0, 0, 0, 0, 0, "run").encode()),
            # robots hear only their leader's, followers' and own pose keys and the near keys
            # of the cells around them (issue 14): a bad robot chunk on the near key of the
            # leader's cell, which every robot of this team subscribes to
            "bad_key": (near_cell_of_leader(s).replace("/*/", "/x1/"),
                        Pose(1, 1, 1.0, 0, 0, 0, 0, 0, "run").encode()),
        }
        world = keys.obstacles_key(team)
        for _ in range(N):
            for key, payload in bad_zenoh.values():
                s.session.put(key, payload)
            s.session.put(world, msgpack.packb({"v": 1, "k": "obstacles", "seq": 1, "ts": 1.0,
                                                "t": math.nan, "c": [], "r": [], "vel": []}))
        bus = open_can("auto", 1, s.prefix)
        left, right = cc.axis_nodes(1)
        bad_can = {
            "wrong_dlc": can.Message(arbitration_id=(left << 5) | cc.CMD_SET_INPUT_TORQUE,
                                     is_extended_id=False, dlc=2, data=b"\x00\x00"),
            "unknown_id": can.Message(arbitration_id=0x745, is_extended_id=False, dlc=8, data=bytes(8)),
            "out_of_range": can.Message(arbitration_id=(left << 5) | cc.CMD_SET_INPUT_TORQUE,
                                        is_extended_id=False, dlc=4,
                                        data=np.float32(np.nan).tobytes()),
        }
        for _ in range(N):
            for m in bad_can.values():
                bus.send(m)
        want_z = {f"rej_pose_{k}": N for k in bad_zenoh} | {"rej_world_not_finite": N}
        want_c = {f"rej_can_{k}": N for k in bad_can}
        got = {}
        for rid in (1, 2, 3):
            want = want_z | (want_c if rid == 1 else {})
            _, st = s.wait_status(rid, lambda st: all(st.counters.get(k, 0) >= n for k, n in want.items()),
                                  timeout=20)
            got[rid] = {k: st.counters.get(k) for k in want}
            assert got[rid] == want, got[rid]               # exactly once per input
            # the leader estimate was not poisoned (a feedback hold of an overloaded machine
            # is not this test's business)
            assert not st.reason.startswith("leader"), st.reason
        t_after = s.scn_time()
        s.wait_time(t_after + 2.0, timeout=2.0 / SPEED + 10)
        rcs = s.stop()
    finally:
        if bus is not None:
            bus.shutdown()
    assert set(rcs.values()) == {0}, rcs                 # no crash anywhere
    for rid in (2, 3):
        assert [st.reason for _, st in s.status[rid] if st.reason.startswith("leader")
                and st.stamp - s.t0 < t_after + 2.0] == []
    tp = s.timing("plant")
    assert tp["rejects"] == {f"rej_can1_{k}": N for k in bad_can}, tp["rejects"]
    for rid in (1, 2, 3):
        out = s.robots[rid].output()
        for kind in bad_zenoh:
            assert out.count(f"rejected pose input ({kind})") == 1, (rid, kind)
        assert out.count("rejected world input (not_finite)") == 1
        assert "Traceback" not in out
    plant_out = s.plant.output()
    for kind in bad_can:
        assert plant_out.count(f"rejected can1 input ({kind})") == 1
    t, state, tau, ids = s.plant_record()
    fe = formation_error(s.scn, state, ids)
    sf = safety(s.scn, state)
    print(f"\ngarbage x{N}: robot counters {got[1]} (robots 2, 3 the Zenoh ones too), plant "
          f"{tp['rejects']}; max formation error {max(float(v.max()) for v in fe.values()):.3f} m; {sf}")
    assert max(float(v.max()) for v in fe.values()) < 0.1
    assert sf["collisions"] == 0
    s.close()
