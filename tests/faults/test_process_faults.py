"""Process faults driven from the test on real processes: SIGKILL, SIGSTOP/SIGCONT,
restart.  Each case asserts zero collisions and the specific recovery with numbers
(printed with -s).  Scenario: paper-static, the fault at t = 3 s (formation at speed on
its way to the first obstacle, which a coasting robot would reach only after ~10 s)."""
import os
import signal
import time

import numpy as np
import pytest

from fault_helpers import (SPEED, braked, first_time, formation_error, safety,
                           settled_time)
from protocol import can_codec as cc
from protocol.zenoh_config import LEASE_MS

pytestmark = pytest.mark.slow
FAULT_T = 3.0
EARLY_T = 0.2               # leader still accelerating: a coasting follower falls behind
REST = 0.02                 # m/s, rad/s
T_WALL = 0.01 / SPEED       # one control period, wall


def _s(t, ref):
    return "never" if t is None else f"{t - ref:.2f}"


def _at_rest(state, i):
    return (np.abs(state[:, i, 3]) < REST) & (np.abs(state[:, i, 4]) < REST)


def test_leader_killed_followers_stop_safely(stack):
    s = stack()
    s.start(run_until=FAULT_T)
    sent = s.signal(1, signal.SIGKILL)
    detect = {}
    for rid in (2, 3):
        mono, st = s.wait_status(rid, lambda st: st.reason == "leader lost (liveliness)",
                                 timeout=5, after=sent)
        assert st.mode == "hold"
        detect[rid] = mono - sent
    t_kill = s.scn_time(sent)
    s.wait_time(t_kill + 4.0, timeout=4.0 / SPEED + 10)
    rcs = s.stop()
    assert rcs["robot2"] == 0 and rcs["robot3"] == 0 and rcs["plant"] == 0, rcs
    t, state, tau, ids = s.plant_record()
    stop = {rid: settled_time(t, _at_rest(state, ids.index(rid)), t_kill) - t_kill for rid in (2, 3)}
    sf = safety(s.scn, state)
    print(f"\nleader SIGKILL: followers detect after {detect[2] * 1e3:.0f} / {detect[3] * 1e3:.0f} ms "
          f"(wall), at rest {stop[2]:.2f} / {stop[3]:.2f} s after the kill; {sf}")
    for rid in (2, 3):
        assert detect[rid] <= 0.05 + T_WALL, detect       # liveliness: 50 ms + one tick
        assert stop[rid] <= 2.0, stop                     # controlled stop from ~0.5 m/s
    assert sf["collisions"] == 0 and sf["min_robot_gap"] > 0.1


def test_leader_frozen_followers_stop_and_rejoin(stack):
    s = stack()
    s.start(run_until=FAULT_T)
    sent = s.signal(1, signal.SIGSTOP)
    try:
        stale = {rid: s.wait_status(rid, lambda st: st.reason == "leader stale", 5, sent)[0] - sent
                 for rid in (2, 3)}
        lost = {rid: s.wait_status(rid, lambda st: st.reason == "leader lost (liveliness)", 5,
                                   sent)[0] - sent for rid in (2, 3)}
        t_stop = s.scn_time(sent)
        s.wait_time(t_stop + 2.5, timeout=2.5 / SPEED + 10)
    finally:
        cont = s.signal(1, signal.SIGCONT)
    back = {rid: s.wait_status(rid, lambda st: st.mode == "run" and st.reason == "", 20, cont)[0] - cont
            for rid in (2, 3)}
    t_cont = s.scn_time(cont)
    s.wait_time(t_cont + 10.0, timeout=10.0 / SPEED + 10)
    rcs = s.stop()
    assert set(rcs.values()) == {0}, rcs
    t, state, tau, ids = s.plant_record()
    sf = safety(s.scn, state)
    fe = formation_error(s.scn, state, ids)
    rejoin = {rid: first_time(t, fe[rid] < 0.1, t_cont) for rid in (2, 3)}
    gap = {rid: float(fe[rid][np.searchsorted(t, t_cont)]) for rid in (2, 3)}
    print(f"\nleader SIGSTOP: followers stale after {stale[2]:.3f}/{stale[3]:.3f} s, token gone after "
          f"{lost[2]:.3f}/{lost[3]:.3f} s (wall); after SIGCONT running again after "
          f"{back[2]:.2f}/{back[3]:.2f} s wall, slot error at SIGCONT {gap[2]:.2f}/{gap[3]:.2f} m, in slot "
          f"(< 0.1 m) {_s(rejoin[2], t_cont)}/{_s(rejoin[3], t_cont)} s after; {sf}")
    limit = s.scn.follower["staleness_limit"] / SPEED
    for rid in (2, 3):
        assert stale[rid] <= limit + 0.1, stale           # staleness limit (+ tick, transport)
        assert lost[rid] <= LEASE_MS / 1e3 + 0.05, lost    # within the zenoh lease (1 s)
        assert rejoin[rid] is not None and rejoin[rid] - t_cont <= 8.0, rejoin
    assert sf["collisions"] == 0


def test_follower_frozen_watchdog_brakes_it_then_it_rearms(stack):
    from agents.runtime import open_can
    s = stack()
    s.start(run_until=EARLY_T)
    bus = open_can("auto", 2, s.prefix)
    left, right = cc.axis_nodes(2)
    try:
        sent = s.signal(2, signal.SIGSTOP)
        last_torque = None
        tripped = None
        deadline = time.monotonic() + 5
        try:
            while time.monotonic() < deadline and tripped is None:
                msg = bus.recv(0.05)
                if msg is None:
                    continue
                mono = time.monotonic()
                try:
                    name, node, sig = cc.decode(msg)
                except Exception:
                    continue
                if name == cc.NAME_SET_INPUT_TORQUE and node == right:
                    last_torque = mono
                elif (name == cc.NAME_HEARTBEAT and node == right
                      and sig["axis_error"] & cc.AXIS_ERROR_WATCHDOG_TIMER_EXPIRED):
                    tripped = mono
            assert tripped is not None, "no watchdog trip within 5 s"
            t_freeze = s.scn_time(sent)
            s.wait_time(s.scn_time(tripped) + 1.0, timeout=10)
        finally:
            cont = s.signal(2, signal.SIGCONT)
    finally:
        bus.shutdown()
    back = s.wait_status(2, lambda st: st.mode == "run" and st.counters.get("watchdog_rearms", 0) >= 1,
                         20, cont)[0] - cont
    t_cont = s.scn_time(cont)
    s.wait_time(t_cont + 8.0, timeout=8.0 / SPEED + 10)
    rcs = s.stop()
    assert set(rcs.values()) == {0}, rcs
    t, state, tau, ids = s.plant_record()
    i = ids.index(2)
    wd = s.scn.plant["watchdog_timeout"]
    t_last = s.scn_time(last_torque) if last_torque is not None else t_freeze
    brake = braked(s.scn, state, tau, i)
    t_zero = first_time(t, brake, t_last)                # first tick the axes brake on their own
    frozen = (t > t_last + wd + 2 * s.T) & (t < t_cont)
    rest = first_time(t, _at_rest(state, i), t_zero)
    fe = formation_error(s.scn, state, ids)
    rejoin = first_time(t, fe[2] < 0.1, t_cont)
    gap = float(fe[2][np.searchsorted(t, t_cont)])
    sf = safety(s.scn, state)
    tp = s.timing("plant")
    print(f"\nfollower SIGSTOP: last torque frame {t_last - t_freeze:+.3f} s from SIGSTOP, axes "
          f"braking {t_zero - t_last:.3f} s after it (watchdog {wd} s), at rest {_s(rest, t_zero)} s "
          f"after that, trip seen on CAN "
          f"{tripped - (last_torque or sent):.3f} s wall after it; after SIGCONT running again in "
          f"{back:.2f} s wall, slot error then {gap:.2f} m, in slot (< 0.1 m) {_s(rejoin, t_cont)} s after; "
          f"plant watchdog trips "
          f"{tp['counters']['watchdog_trips']}; {sf}")
    assert t_zero - t_last <= wd + 2 * s.T                # within the watchdog timeout (+ tick)
    bad = np.flatnonzero(frozen & ~brake)
    assert bad.size == 0, (f"{bad.size} frozen ticks not braking, first at t={t[bad[0]]:.3f} "
                           f"(t_last {t_last:.3f}, t_cont {t_cont:.3f}): tau {tau[bad[0], i]}, "
                           f"state {state[bad[0] - 1:bad[0] + 1, i]}")   # brake while frozen
    assert rest is not None and rest - t_zero <= 0.5      # from ~0.3 m/s (5 m/s^2 at full)
    assert tp["counters"]["watchdog_trips"] >= 2          # both axes
    assert gap > 0.1
    assert rejoin is not None and rejoin - t_cont <= 8.0
    assert sf["collisions"] == 0


def test_follower_killed_and_restarted_rearms_and_rejoins(stack):
    s = stack()
    s.start(run_until=FAULT_T)                            # under way: away from its start pose
    killed = s.signal(3, signal.SIGKILL)
    assert s.alive.wait(s.alive_key(3), False, timeout=2)
    t_kill = s.scn_time(killed)
    s.wait_time(t_kill + 2.0, timeout=2.0 / SPEED + 10)      # dead for 2 s, its axes braking
    s.start_robot(3)                                      # READY robot 3: axes re-armed
    ready = time.monotonic()
    t_ready = s.scn_time(ready)
    mono, st = s.wait_status(3, lambda st: st.mode == "run", 20, ready)
    assert st.counters.get("joined_midrun") == 1 and st.counters.get("watchdog_rearms", 0) == 0
    s.wait_time(t_ready + 10.0, timeout=10.0 / SPEED + 10)
    rcs = s.stop()
    assert set(rcs.values()) == {0}, rcs
    t, state, tau, ids = s.plant_record()
    fe = formation_error(s.scn, state, ids)
    rejoin = first_time(t, fe[3] < 0.1, t_ready)
    gap = float(fe[3][np.searchsorted(t, t_ready)])
    sf = safety(s.scn, state)
    tp = s.timing("plant")
    print(f"\nfollower SIGKILL + restart: down {t_ready - t_kill:.2f} s (restart to READY), slot error "
          f"at READY {gap:.2f} m, in slot (< 0.1 m) "
          f"{_s(rejoin, t_ready)} s after READY; plant watchdog trips {tp['counters']['watchdog_trips']}; "
          f"{sf}")
    assert gap > 0.2                                      # it had really fallen behind
    assert rejoin is not None and rejoin - t_ready <= 8.0
    assert tp["counters"]["watchdog_trips"] >= 2          # its axes tripped while it was dead
    assert sf["collisions"] == 0


def test_plant_killed_and_restarted_is_rearmed_by_the_robots(stack):
    s = stack()
    s.start(run_until=FAULT_T)
    with s.cond:
        before = [(tr.t, np.asarray(tr.states)) for _, tr in s.truth]
    killed = s.signal(None, signal.SIGKILL)
    assert s.alive.wait(s.alive_key(None), False, timeout=2)
    detect = {rid: s.wait_status(rid, lambda st: st.mode == "hold" and st.reason == "feedback silent",
                                 5, killed)[0] - killed for rid in s.ids}
    t_kill = s.scn_time(killed)
    for rid in s.ids:                                     # down for >= 1 s of the robots' clock
        s.wait_status(rid, lambda st: st.stamp - s.t0 >= t_kill + 1.0, 10, killed)
    old_plant = s.plant
    s.start_plant("--resume")                             # READY plant: axes booted IDLE
    ready = time.monotonic()
    back = {}
    for rid in s.ids:
        mono, st = s.wait_status(rid, lambda st: st.mode == "run" and st.reason == ""
                                 and st.counters.get("watchdog_rearms", 0) >= 2, 20, ready)
        back[rid] = (mono - ready, st.counters)
    t_ready = s.scn_time(ready)
    s.wait_time(t_ready + 10.0, timeout=10.0 / SPEED + 10)
    with s.cond:
        after = [(tr.t, np.asarray(tr.states)) for m, tr in s.truth if m >= ready]
    rcs = s.stop()
    assert old_plant.p.poll() == -signal.SIGKILL
    assert set(rcs.values()) == {0}, rcs
    tp = s.timing("plant")
    assert tp["counters"]["resumed"] == 1
    # the world went on from where it was: no jump back to the start poses (coasting only)
    t_last, s_last = before[-1]
    t_first, s_first = after[0]
    jump = np.hypot(*(s_first[:, :2] - s_last[:, :2]).T)
    coast = np.abs(s_last[:, 3]) * (t_first - t_last) + 0.05
    t, state, tau, ids = s.plant_record()
    fe = formation_error(s.scn, state, ids)
    rejoin = {rid: first_time(t, fe[rid] < 0.1, t_ready) for rid in (2, 3)}
    truth = np.stack([st for _, st in before + after])
    sf_truth = safety(s.scn, truth)
    sf = safety(s.scn, state)
    print(f"\nplant SIGKILL + --resume: robots hold 'feedback silent' after "
          f"{', '.join(f'{d * 1e3:.0f}' for d in detect.values())} ms wall; plant down {t_ready - t_kill:.2f} s; "
          f"robots re-armed and running {', '.join(f'{b[0]:.2f}' for b in back.values())} s wall after READY "
          f"(re-arms {[b[1].get('watchdog_rearms') for b in back.values()]}, encoder re-bases "
          f"{[b[1].get('encoder_jumps', 0) for b in back.values()]}); world moved {jump.round(2).tolist()} m "
          f"over the gap (coast bound {coast.round(2).tolist()}); followers in slot "
          f"{_s(rejoin[2], t_ready)}/{_s(rejoin[3], t_ready)} s after READY; truth 10 Hz {sf_truth}; "
          f"resumed record {sf}")
    for rid in s.ids:
        assert detect[rid] <= 10 * T_WALL + 5 * T_WALL     # E2E timeout of the fix + ticks
        assert back[rid][0] <= 3.0
    assert np.all(jump <= coast)
    assert all(r is not None and r - t_ready <= 10.0 for r in rejoin.values()), rejoin
    assert sf_truth["collisions"] == 0 and sf["collisions"] == 0


def test_leader_killed_and_restarted_plans_on_and_the_followers_rejoin(stack):
    """The leader's process dies and a new one starts 2 s later: the followers hold on the
    lost token, the new leader starts its planner from where it stands (it does not drive
    back to its start pose), and the followers take their slots again."""
    s = stack()
    s.start(run_until=FAULT_T)
    killed = s.signal(1, signal.SIGKILL)
    assert s.alive.wait(s.alive_key(1), False, timeout=2)
    for rid in (2, 3):
        s.wait_status(rid, lambda st: st.reason == "leader lost (liveliness)", 5, killed)
    t_kill = s.scn_time(killed)
    s.wait_time(t_kill + 2.0, timeout=2.0 / SPEED + 10)
    s.start_robot(1)
    ready = time.monotonic()
    t_ready = s.scn_time(ready)
    st1 = s.wait_status(1, lambda st: st.mode == "run", 20, ready)[1]
    back = {rid: s.wait_status(rid, lambda st: st.mode == "run" and st.reason == "", 20, ready)[0] - ready
            for rid in (2, 3)}
    s.wait_time(t_ready + 12.0, timeout=12.0 / SPEED + 10)
    rcs = s.stop()
    assert set(rcs.values()) == {0}, rcs
    t, state, tau, ids = s.plant_record()
    i1 = ids.index(1)
    goal = np.asarray(s.scn.robots[i1].goal, dtype=float)
    k_kill, k_ready, k_end = (int(np.searchsorted(t, x)) for x in (t_kill, t_ready, t_ready + 12.0))
    d_goal = np.hypot(*(state[:, i1, :2] - goal).T)
    start = np.asarray(s.scn.robots[i1].start[:2], dtype=float)
    d_start = np.hypot(*(state[:, i1, :2] - start).T)
    fe = formation_error(s.scn, state, ids)
    rejoin = {rid: first_time(t, fe[rid] < 0.1, t_ready) for rid in (2, 3)}
    sf = safety(s.scn, state)
    print(f"\nleader SIGKILL + restart {t_ready - t_kill:.2f} s later: joined mid-run "
          f"{st1.counters.get('joined_midrun')}; followers running {back[2]:.2f}/{back[3]:.2f} s wall after "
          f"its READY, in slot (< 0.1 m) {_s(rejoin[2], t_ready)}/{_s(rejoin[3], t_ready)} s after; leader "
          f"to goal {d_goal[k_kill]:.2f} m at the kill, {d_goal[k_ready]:.2f} at READY, "
          f"{d_goal[min(k_end, len(t) - 1)]:.2f} 12 s later; {sf}")
    assert st1.counters.get("joined_midrun") == 1
    assert d_start[k_ready:].min() >= d_start[k_kill] - 0.3      # no drive back to the start
    assert d_goal[min(k_end, len(t) - 1)] <= d_goal[k_ready] - 3.0   # it plans on to the goal
    assert all(b <= 3.0 for b in back.values()), back
    assert all(r is not None and r - t_ready <= 8.0 for r in rejoin.values()), rejoin
    assert sf["collisions"] == 0


@pytest.mark.parametrize("rid,freeze", [(2, 2.0), (3, 5.0), (1, 3.0)])
def test_a_long_freeze_resumes_inside_the_limits_and_back_in_slot(stack, rid, freeze):
    """SIGSTOP beyond the Zenoh lease and the axis watchdog, then SIGCONT: the loop wakes
    hundreds of periods late.  Before the resume rule, follower 2 frozen 2 s drove on at
    saturated torque (26 m/s by t = 100 s) while its mode said run."""
    from formation.core.envelope import MARGIN, role_limits
    s = stack(duration=40.0)
    s.start(run_until=FAULT_T)
    sent = s.signal(rid, signal.SIGSTOP)
    try:
        s.wait_status(next(r for r in s.ids if r != rid),
                      lambda st: True, timeout=freeze / SPEED + 5, after=sent + freeze / SPEED)
    finally:
        cont = s.signal(rid, signal.SIGCONT)
    t_cont = s.scn_time(cont)
    s.wait_time(t_cont + 10.0, timeout=10.0 / SPEED + 15)
    st = s.latest_status(rid)
    rcs = s.stop()
    assert set(rcs.values()) == {0}, rcs
    t, state, tau, ids = s.plant_record()
    sf = safety(s.scn, state)
    fe = formation_error(s.scn, state, ids)
    worst = {}
    for r in s.scn.robots:
        v_lim, w_lim = role_limits(s.scn, r.role)
        i = ids.index(r.id)
        worst[r.id] = (float(np.abs(state[:, i, 3]).max() / v_lim),
                       float(np.abs(state[:, i, 4]).max() / w_lim))
    back = {f: first_time(t, e < 0.1, t_cont) for f, e in fe.items()}
    restarts = st.counters.get("resumes", 0) + st.counters.get("reseeds", 0)
    print(f"\nrobot {rid} SIGSTOP {freeze} s: worst |v|, |w| against the limits "
          f"{ {k: (round(a, 2), round(b, 2)) for k, (a, b) in worst.items()} }; followers in slot "
          f"{ {f: _s(b, t_cont) for f, b in back.items()} } s after SIGCONT; core restarts "
          f"{restarts} (resumes {st.counters.get('resumes')}), mode {st.mode}; {sf}")
    assert sf["collisions"] == 0
    for a, b in worst.values():
        assert a <= 1 + MARGIN and b <= 1 + MARGIN, worst
    for f, b in back.items():
        assert b is not None and b - t_cont <= 10.0, back
    assert restarts >= 1 and st.mode in ("run", "done"), (st.mode, st.reason)
