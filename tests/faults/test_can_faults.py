"""CAN faults from the scenario's [[can_faults]] (applied by the robot process's FaultBus,
seeded, in scenario time): a silent feedback channel and corrupted E2E fixes make the robot
stop safely and say why on its status key, then rejoin; drop / delay / duplicate at the
rates below are ridden through without a stop."""
import numpy as np
import pytest

from fault_helpers import SPEED, braked, first_time, formation_error, safety

pytestmark = pytest.mark.slow
REST = 0.02


def _statuses(s, rid):
    with s.cond:
        return [st for _, st in s.status[rid]]


def test_silent_feedback_and_corrupt_fixes_stop_safely_with_a_reason(stack):
    f_start, silent_for, corrupt_for = 3.0, 1.5, 1.0
    s = stack(f"""
[[can_faults]]
robot = 2
kind = "silent"
start = {f_start}
duration = {silent_for}

[[can_faults]]
robot = 3
kind = "corrupt"
start = {f_start}
duration = {corrupt_for}
""")
    s.start(run_until=1.0)
    why = {2: "feedback silent", 3: "pose e2e wrong_crc"}
    got = {rid: s.wait_status(rid, lambda st, r=rid: st.mode == "hold" and st.reason == why[r],
                              timeout=f_start / SPEED + 10) for rid in (2, 3)}
    held = {rid: got[rid][1] for rid in (2, 3)}
    ends = {2: f_start + silent_for, 3: f_start + corrupt_for}
    back = {rid: s.wait_status(rid, lambda st: st.mode == "run" and st.reason == "",
                               timeout=5 / SPEED + 10, after=got[rid][0])[1] for rid in (2, 3)}
    s.wait_time(f_start + 10.0, timeout=12 / SPEED + 10)
    last = {rid: s.latest_status(rid) for rid in (2, 3)}
    rcs = s.stop()
    assert set(rcs.values()) == {0}, rcs
    t, state, tau, ids = s.plant_record()
    fe = formation_error(s.scn, state, ids)
    sf = safety(s.scn, state)
    res = {}
    for rid in (2, 3):
        i = ids.index(rid)
        rest = (np.abs(state[:, i, 3]) < REST) & (np.abs(state[:, i, 4]) < REST)
        v0 = float(state[np.searchsorted(t, f_start), i, 3])
        t_rest = first_time(t, rest, f_start)
        rejoin = first_time(t, fe[rid] < 0.1, ends[rid])
        res[rid] = dict(detect=held[rid].stamp - s.t0 - f_start, v0=v0, rest=t_rest - f_start,
                        resume=back[rid].stamp - s.t0 - ends[rid], rejoin=rejoin - ends[rid],
                        counters={k: v for k, v in last[rid].counters.items()
                                  if k.startswith(("can_fault", "rej_", "hold", "pose_"))})
        print(f"\nrobot {rid} CAN {why[rid]}: hold after {res[rid]['detect']:.3f} s, at rest "
              f"{res[rid]['rest']:.2f} s after the fault start (from {v0:.2f} m/s), running "
              f"{res[rid]['resume']:.3f} s after the fault ends, in slot {res[rid]['rejoin']:.2f} s after; "
              f"{res[rid]['counters']}")
    print(sf)
    timeout = 10 * s.T                                   # the fix's E2E timeout
    for rid in (2, 3):
        r = res[rid]
        assert 0.0 < r["detect"] <= timeout + 3 * s.T
        assert r["v0"] > 0.3 and r["rest"] <= r["v0"] / 1.0 + timeout + 0.3   # 1 m/s^2 brake
        assert 0.0 <= r["resume"] <= 3 * s.T
        assert r["rejoin"] <= 8.0
    assert res[2]["counters"]["can_fault_rx_silent"] > 0
    assert res[3]["counters"]["can_fault_rx_corrupt"] == res[3]["counters"]["rej_fix_wrong_crc"] > 0
    # a held robot publishes where its brake put it: when its fixes return its pose does
    # not jump, so no other robot takes a genuine pose of it for implausible
    for rid in s.ids:
        assert not s.timing(f"robot{rid}")["counters"].get("rej_neighbour_pose_implausible"), rid
    assert sf["collisions"] == 0


def test_drop_delay_duplicate_are_ridden_through(stack):
    w0, w1 = 2.0, 8.0
    s = stack(f"""
[[can_faults]]
robot = 2
kind = "drop"
start = {w0}
duration = {w1 - w0}
probability = 0.3

[[can_faults]]
robot = 2
kind = "duplicate"
direction = "tx"
start = {w0}
duration = {w1 - w0}
probability = 0.5

[[can_faults]]
robot = 3
kind = "delay"
delay = 0.02
start = {w0}
duration = {w1 - w0}

[[can_faults]]
robot = 1
kind = "duplicate"
start = {w0}
duration = {w1 - w0}
probability = 0.5
""")
    s.start(run_until=1.0)
    s.wait_time(w1 + 1.0, timeout=(w1 + 1.0) / SPEED + 10)
    last = {rid: s.latest_status(rid) for rid in (1, 2, 3)}
    rcs = s.stop()
    assert set(rcs.values()) == {0}, rcs
    t, state, tau, ids = s.plant_record()
    fe = formation_error(s.scn, state, ids)
    win = (t >= w0) & (t < w1)
    rms = {rid: float(np.sqrt(np.mean(fe[rid][win] ** 2))) for rid in (2, 3)}
    sf = safety(s.scn, state)
    c = {rid: {k: v for k, v in last[rid].counters.items()
               if k.startswith(("can_fault", "rej_", "hold", "old_bursts", "stale"))} for rid in (1, 2, 3)}
    pt = s.timing("plant")                      # a late plant stalls every robot at once
    plant_late = {"sensor_latency_ms": pt["sensor_latency_ms"],
                  **{k: v for k, v in pt["counters"].items() if k in ("sensor_late", "checkpoint_superseded")}}
    print(f"\ndrop 0.3 rx + duplicate 0.5 tx on robot 2, delay 20 ms rx on robot 3, duplicate 0.5 rx "
          f"on robot 1: formation error rms in the window {rms}; {c}; {sf}; plant {plant_late}")
    # a hold is the faults' doing unless the plant itself was late then: a plant stalled
    # for 0.1 s (its disk write in the loop did that once in CI) silences the feedback of
    # every robot, and holding is then the right answer (excused: a stall >= 50 ms)
    d = np.load(s.out / "plant.npz")
    stalls = [(float(c), float(c + lat / 1e3 * s.speed + 0.05)) for c, lat in zip(d["sensor_clock"], d["sensor_latency_ms"])
              if lat >= 50.0]
    excused = []
    for rid in (1, 2, 3):
        holds = [st for st in _statuses(s, rid) if st.mode == "hold" and st.stamp - s.t0 <= w1 + 1.0]
        during_stall = [any(a <= st.stamp <= b for a, b in stalls) for st in holds]
        assert [(st.stamp - s.t0, st.reason) for st, x in zip(holds, during_stall) if not x] == []
        excused += [(rid, round(st.stamp - s.t0, 3)) for st, x in zip(holds, during_stall) if x]
        if not holds:
            assert last[rid].counters["hold_ticks"] == 0
    if excused:
        print(f"holds during plant stalls {[(round(a - s.t0, 3), round(b - a, 3)) for a, b in stalls]}: {excused}")
    assert c[2]["can_fault_rx_drop"] > 500 and c[2]["can_fault_tx_duplicate"] > 500
    assert c[3]["can_fault_rx_delay"] > 1000 and c[3]["old_bursts"] > 300
    assert c[1]["can_fault_rx_duplicate"] > 500 and c[1].get("rej_fix_repeated", 0) > 100
    assert max(rms.values()) <= 0.05
    assert sf["collisions"] == 0


def test_silent_commands_trip_the_watchdog_then_the_robot_rearms_and_rejoins(stack):
    """Robot 2's transmitter goes silent (tx): no torque reaches its axes, so the plant's
    watchdog expires within its timeout and they brake the wheels; the robot hears the
    tripped heartbeats and holds (its commands are not applied: stepping the controller
    on would wind it up), and once its frames get through again it re-arms the axes and
    is back in its slot inside its speed limit."""
    f_start, silent_for = 3.0, 1.0
    s = stack(f"""
[[can_faults]]
robot = 2
kind = "silent"
direction = "tx"
start = {f_start}
duration = {silent_for}
""")
    s.start(run_until=1.0)
    f_end = f_start + silent_for
    s.wait_time(f_end + 8.0, timeout=(f_end + 8.0) / SPEED + 10)
    last = s.latest_status(2)
    rcs = s.stop()
    assert set(rcs.values()) == {0}, rcs
    t, state, tau, ids = s.plant_record()
    i = ids.index(2)
    wd = s.scn.plant["watchdog_timeout"]
    brake = braked(s.scn, state, tau, i)
    t_zero = first_time(t, brake, f_start)
    t_torque = first_time(t, ~brake, f_end)           # commanded torque again: re-armed
    assert t_zero is not None, f"robot 2's axes never braked after the fault at {f_start} s"
    assert t_torque is not None, (f"robot 2 never commanded torque again after the fault's "
                                  f"end at {f_end} s ({last.mode}: {last.reason})")
    fe = formation_error(s.scn, state, ids)
    gap = float(np.max(fe[2][(t >= f_start) & (t < f_end + 0.5)]))
    rejoin = first_time(t, fe[2] < 0.1, t_torque)
    sf = safety(s.scn, state)
    tp = s.timing("plant")
    c = {k: v for k, v in last.counters.items() if k.startswith(("can_fault", "watchdog", "hold"))}
    v_max = float(np.abs(state[:, i, 3]).max())
    print(f"\nrobot 2 tx silent {silent_for} s: axes braking {t_zero - f_start:.3f} s after the "
          f"start (watchdog {wd} s), applied again {t_torque - f_end:.3f} s after the end, slot error "
          f"up to {gap:.2f} m, in slot {rejoin - t_torque:.2f} s after; plant watchdog trips "
          f"{tp['counters']['watchdog_trips']}; v max {v_max:.2f} m/s; {c}; {sf}")
    assert t_zero - f_start <= wd + 2 * s.T
    # braking while silent (a tick split by a late plant wake-up may fall outside the
    # band the test computes from the tick's end speeds)
    assert brake[(t > f_start + wd + 2 * s.T) & (t < f_end)].mean() >= 0.95
    assert v_max <= 1.1 * s.scn.follower["max_speed"]
    assert tp["counters"]["watchdog_trips"] >= 2
    assert c["can_fault_tx_silent"] > 0 and c["watchdog_rearms"] >= 1
    assert t_torque - f_end <= 0.3                    # the next heartbeat (10 Hz) + arming
    assert rejoin is not None and rejoin - t_torque <= 8.0
    assert sf["collisions"] == 0
