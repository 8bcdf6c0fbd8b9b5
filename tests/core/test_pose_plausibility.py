"""Issue 13: forged leader poses (a 3 m jump, seq + 1e6, extrapolated stamps) are rejected
by the core's leader estimate, one bad seq no longer silences the real leader for good,
and genuine streams -- random walks within the limits, the simulator's impaired [link]s --
are never rejected as implausible.  Numbers printed with -s."""
import dataclasses
import math
from pathlib import Path

import pytest
from hypothesis import given, settings, strategies as st

from formation import sim
from formation.core.agent import State
from formation.core.leader_estimate import (RESYNC_MIN, RESYNC_TIMEOUT, LeaderEstimate,
                                            PoseGate, PoseLimits, predict)
from formation.scenario import load
from formation.sweep import with_link

ROOT = Path(__file__).resolve().parents[2]
T = 0.01                        # 100 Hz, the scenarios' control rate
BASE = 123_456                  # seq of t = 0: the clock-grid tick index (publish_pose)
LIMITS = PoseLimits(max_speed=0.5, max_turn_rate=1.5, rate=100.0)   # paper-static's leader
LATENCY = 0.003                 # s from the leader's put to the follower's receive


def genuine(t: float) -> State:
    """The leader: on an arc at 0.5 m/s, 0.3 rad/s (inside [planner] 0.5 m/s, 1.5 rad/s)."""
    return predict(State(0.0, 0.0, 0.2, 0.5, 0.3), t)


def sample(k: int) -> tuple[int, float, State]:
    return BASE + k, k * T, genuine(k * T)


def forged(k: int, now: float) -> tuple[int, float, State]:
    """The issue's forger: the newest genuine pose it saw, y + 3 m, seq + 1e6, its stamp
    extrapolated to the time of the put (position extrapolated along with it)."""
    seq, stamp, s = sample(k)
    s = predict(s, now - stamp)
    return seq + 1_000_000, now, s._replace(y=s.y + 3.0)


def err(est: LeaderEstimate, now: float) -> float:
    e = est.estimate(now)
    g = genuine(now)
    return math.hypot(e.x - g.x, e.y - g.y)


@pytest.mark.parametrize("how", ["scenario limits, now", "simulator defaults"])
def test_forged_stream_interleaved_at_100hz_for_6s_is_rejected(how):
    use_now = how.startswith("scenario")
    est = LeaderEstimate(0.5, True, LIMITS) if use_now else LeaderEstimate(0.5, True)
    forged_ok, worst, n_forged = 0, 0.0, 0
    gen_rejected = []
    k = 0
    for k in range(int(10.0 / T)):                     # forgery from 2 s to 8 s
        now = k * T + LATENCY
        seq, stamp, s = sample(k)
        if not est.receive(seq, stamp, s, *([now] if use_now else [])):
            gen_rejected.append((k, getattr(est, "detail", "")))
        if est.estimate(now) is not None:
            worst = max(worst, err(est, now))
        if 2.0 <= k * T < 8.0:
            now_f = k * T + 0.008
            n_forged += 1
            forged_ok += est.receive(*forged(k, now_f), *([now_f] if use_now else []))
            worst = max(worst, err(est, now_f))
    c = est.counters
    print(f"\n{how}: {n_forged} forged samples (3 m jump, seq + 1e6) interleaved with the genuine "
          f"100 Hz stream for 6 s: {forged_ok} accepted, counters {c}, estimate at most "
          f"{worst * 100:.2f} cm from the genuine leader; genuine rejected: {len(gen_rejected)}")
    assert forged_ok == 0
    assert c["implausible"] == n_forged == 600
    assert not gen_rejected                              # also after the forgery stopped
    assert c["accepted"] == k + 1 and "resync" not in c
    assert worst <= 0.1


def _lockout_run(est, use_now, stray_k=200, n=600):
    rejected = []
    for k in range(n):
        seq, stamp, s = sample(k)
        if k == stray_k:
            seq += 1_000_000                           # one sample with seq + 1e6
        ok = est.receive(seq, stamp, s, *([k * T + LATENCY] if use_now else []))
        if not ok and k != stray_k:
            rejected.append(k)
    return rejected


def test_one_stray_seq_no_longer_locks_the_leader_out():
    """Genuine stream, one sample with seq + 1e6, then the genuine stream again.  Before
    issue 13 every later genuine sample was rejected as out of order, for good.  With the
    simulator's defaults (rate unknown) the stray sample is plausible and accepted, and the
    estimate resyncs on the genuine stream once it has had no accepted sample for the
    resync timeout; with the scenario's rate the stray seq is rejected at once."""
    est = LeaderEstimate(0.5, True)
    rejected = _lockout_run(est, use_now=False)
    last = max(rejected) if rejected else None
    print(f"\nstray seq + 1e6 at t = 2.00 s, defaults: {len(rejected)} genuine samples rejected "
          f"(last at t = {last * T:.2f} s), counters {est.counters}")
    assert est.counters.get("resync") == 1
    assert rejected and (max(rejected) - 200) * T <= RESYNC_TIMEOUT + RESYNC_MIN * T
    assert est.seq == BASE + 599                         # on the genuine stream again
    est = LeaderEstimate(0.5, True, LIMITS)
    rejected = _lockout_run(est, use_now=True)
    print(f"with the scenario's rate: {len(rejected)} genuine samples rejected, counters {est.counters}")
    assert rejected == [] and est.counters["seq_jump"] == 1 and est.counters["accepted"] == 599


def test_leader_restart_keeps_working():
    """The leader process dies at 3 s, coasts to rest, a new one publishes from 5 s on:
    its seq is the clock-grid tick index (monotone), its stamp jumped as much, it is
    where the old one coasted to.  Accepted at once, no rejection."""
    est = LeaderEstimate(0.5, True, LIMITS)
    for k in range(300):
        assert est.receive(*sample(k), k * T + LATENCY)
    s_kill = genuine(3.0 - T)
    rest = predict(s_kill._replace(w=0.0), 0.5)._replace(v=0.0, w=0.0)   # braked within 1 s
    for k in range(500, 700):
        assert est.receive(BASE + k, k * T, rest, k * T + LATENCY), est.detail
    assert est.counters == {"accepted": 500, "out_of_order": 0, "duplicate": 0}
    # a publisher whose seq restarted (the pre-issue behaviour of a restarted leader):
    # out of order, then resynced on after the timeout instead of ignored until it passes
    # its old self
    for k in range(700, 800):
        est.receive(k - 690, k * T, rest, k * T + LATENCY)
    assert est.counters["resync"] == 1 and est.seq == 800 - 1 - 690
    print(f"\nleader restart: counters {est.counters}")


def test_future_stamp_and_seq_jump_and_duplicates():
    est = LeaderEstimate(0.5, True, LIMITS)
    assert est.receive(*sample(0), LATENCY)
    seq, stamp, s = sample(1)
    assert not est.receive(seq, stamp + 1.0, s, stamp + LATENCY)        # 1 s in the future
    assert est.receive(seq, stamp + 0.05, s, stamp)                    # within 0.1 s: ok
    assert not est.receive(seq + 100, stamp + 0.05, s, stamp + 0.01)   # +100 in 10 ms
    assert not est.receive(seq, stamp + 0.05, s, stamp + 0.01)         # duplicate
    s2 = s._replace(theta=s.theta + 1.0)                               # 1 rad in 10 ms
    assert not est.receive(seq + 1, stamp + 0.06, s2, stamp + 0.06)
    s3 = s._replace(v=5.0)                                             # 5 m/s
    assert not est.receive(seq + 1, stamp + 0.06, s3, stamp + 0.06)
    assert not est.receive(seq + 1, stamp - 0.5, s, stamp + 0.06)      # time went back
    assert est.counters == {"accepted": 2, "out_of_order": 0, "duplicate": 1, "future": 1,
                            "seq_jump": 1, "implausible": 3}
    # the first sample: accepted unless it is in the future or beyond the limits
    first = LeaderEstimate(0.5, True, LIMITS)
    assert not first.receive(1, 10.0, s, 1.0)
    assert not first.receive(1, 1.0, s3, 1.0)
    assert first.receive(1, 1.0, s, 1.0)


def test_a_louder_forger_does_not_win_while_the_leader_talks():
    """A forger at 1 kHz with a self-consistent forged track (y + 3 m, consecutive seqs
    far ahead) against the genuine 100 Hz stream: never a resync while the genuine stream
    is accepted.  When the genuine leader goes silent the resync needs the timeout first
    (the documented limit: a silent stream can be taken over; liveliness then holds)."""
    est = LeaderEstimate(0.5, True, LIMITS)
    fseq = BASE + 1_000_000
    taken = None
    for k in range(1000):
        now = k * T + LATENCY
        if k < 800:
            est.receive(*sample(k), now)
        for j in range(10):
            tf = k * T + j * T / 10
            s = genuine(tf)
            fseq += 1
            if est.receive(fseq, tf, s._replace(y=s.y + 3.0), tf + 0.001) and taken is None:
                taken = tf
    print(f"\nforger at 1 kHz: counters {est.counters}; took over a silent stream "
          f"{taken - 7.99:.3f} s after the leader's last sample")
    assert est.counters["accepted"] >= 800 and est.counters["resync"] == 1
    assert taken >= 7.99 + RESYNC_TIMEOUT


def test_a_forger_preempting_the_seq_cannot_creep_away():
    """A forger that puts seq + 1 just before each genuine sample (which then is a
    duplicate) and moves its fake 0.2 m per sample (inside the per-sample margin): the
    check from an older accepted sample stops the creep; the estimate stays within about
    one reach of the genuine leader."""
    est = LeaderEstimate(0.5, True, LIMITS)
    worst = 0.0
    for k in range(600):
        now = k * T + LATENCY
        if k >= 100:
            seq, stamp, s = sample(k)
            off = 0.2 * (k - 99)
            est.receive(seq, stamp - 0.001, s._replace(y=s.y + off), now - 0.001)
        est.receive(*sample(k), now)
        worst = max(worst, err(est, now))
    print(f"\nseq-pre-empting forger creeping 0.2 m per sample: counters {est.counters}, "
          f"estimate at most {worst:.2f} m from the genuine leader")
    assert worst < 0.5


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0)), min_size=20, max_size=60),
       st.floats(0.0, 0.6), st.floats(0.0, 0.4), st.floats(0.0, 0.05), st.integers(0, 2**31))
def test_random_walks_within_the_limits_are_always_accepted(accels, drop, latency, jitter, seed):
    """A robot driving at random inside its limits (|v| <= max_speed, |w| <= max_turn_rate,
    piecewise-constant accelerations), sampled at 100 Hz, through a lossy jittery link
    that reorders: every sample is accepted or (older than the newest) out of order."""
    import random
    rng = random.Random(seed)
    L = PoseLimits(max_speed=1.0, max_turn_rate=2.0, rate=100.0)
    s = State(rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(-3, 3), 0.0, 0.0)
    arrivals = []
    k = 0
    for a, alpha in accels:                       # each for 0.2 s
        for _ in range(20):
            v = max(-L.max_speed, min(L.max_speed, s.v + 2.0 * a * T))
            w = max(-L.max_turn_rate, min(L.max_turn_rate, s.w + 4.0 * alpha * T))
            s = predict(s._replace(v=v, w=w), T)
            k += 1
            if rng.random() >= drop:
                arrivals.append((k * T + max(0.0, rng.gauss(latency, jitter)), BASE + k, k * T, s))
    arrivals.sort(key=lambda x: x[0])
    est = LeaderEstimate(0.5, True, L)
    for rx, seq, stamp, smp in arrivals:
        est.offer(seq, stamp, smp, rx)
    assert set(est.counters) == {"accepted", "out_of_order", "duplicate"}, (est.counters, est.detail)


# --- the simulator's impaired links ---------------------------------------------------------
LINKS = [dict(latency=0.1, jitter=0.02, drop=0.2, burst=3.0),
         dict(latency=0.4, jitter=0.05, drop=0.6, burst=3.0),
         dict(latency=0.2, jitter=0.1, drop=0.4, burst=5.0, duplicate=0.2)]


def _cols_equal(a, b):
    import numpy as np
    return a.keys() == b.keys() and all(np.array_equal(a[c], b[c], equal_nan=True) for c in a)


@pytest.mark.parametrize("name", ["paper-static", "chain-5", "trap", "paper-dynamic-fast"])
def test_simulated_links_reject_no_genuine_sample(name, monkeypatch):
    """`formation simulate` under the [link] impairments of the sweeps (latency up to
    0.4 s, jitter, 60 % bursty loss, duplicates, an outage): every follower's estimate,
    built with the limits of its leader's role and the control rate, rejects nothing as
    implausible, seq jump or future, and never resyncs; the trajectories equal those with
    the simulator's own estimates."""
    report = []
    for link in LINKS:
        scn = with_link(load(ROOT / f"scenarios/{name}.toml"), True, **link)
        scn = dataclasses.replace(scn, extra={**scn.extra, "outages": (
            {"robot": 0, "start": 20.0, "duration": 2.0},)})
        base = sim.run(scn)
        made = []
        followers = iter([r for r in scn.robots if r.role == "follower"])

        def factory(staleness, prediction, limits):
            r = next(followers)
            assert limits == PoseLimits.for_robot(scn, r.leader)     # the leader's limits
            est = LeaderEstimate(staleness, prediction, limits)
            made.append(est)
            return est
        monkeypatch.setattr(sim, "LeaderEstimate", factory)
        r = sim.run(scn)
        monkeypatch.undo()
        total = {"worst_reach": round(max(e.worst_reach for e in made), 3)}
        for est in made:
            for kk, v in est.counters.items():
                total[kk] = total.get(kk, 0) + v
        report.append((link, total))
        assert len(made) == sum(1 for r_ in scn.robots if r_.role == "follower")
        assert set(total) == {"worst_reach", "accepted", "out_of_order", "duplicate"}, total
        assert total["worst_reach"] < 0.8
        assert _cols_equal(base.cols, r.cols)
    print(f"\n{name}: " + "; ".join(f"{lk}: {c}" for lk, c in report))


def test_pose_limits_from_the_scenario():
    scn = load(ROOT / "scenarios/chain-5.toml")
    lead = PoseLimits.for_robot(scn, 1)
    fol = PoseLimits.for_robot(scn, 2)
    unknown = PoseLimits.for_robot(scn, 99)
    assert (lead.max_speed, lead.max_turn_rate, lead.rate) == (0.5, 1.5, 100.0)
    assert (fol.max_speed, fol.max_turn_rate) == (1.0, 2.0)
    assert (unknown.max_speed, unknown.max_turn_rate) == (1.0, 2.0)
    g = PoseGate(lead)
    assert g.offer(1, 0.0, State(0, 0, 0, 0, 0), 0.0) == "accepted"
