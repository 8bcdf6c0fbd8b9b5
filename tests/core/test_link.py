"""Link impairment (latency, jitter, Gilbert-Elliott loss, duplication, outages) and the
follower's leader estimate (ordering, prediction, staleness)."""
import math

import pytest
from hypothesis import given, settings, strategies as st

from formation.core.agent import State
from formation.core.leader_estimate import LeaderEstimate, predict
from formation.core.link import Link, LinkSpec


def run_link(spec, n=20000, dt=0.01, seed=1):
    link = Link(spec, seed)
    got = []
    for k in range(n):
        link.push(k * dt, k)
        got += [(k * dt, s) for s in link.pop_ready(k * dt)]
    return link, got


def test_ideal_link_delivers_at_once_in_order():
    _, got = run_link(LinkSpec(), n=100)
    assert [s for _, s in got] == list(range(100))
    assert all(t == pytest.approx(s * 0.01) for t, s in got)


def test_latency_delays_every_sample():
    _, got = run_link(LinkSpec(latency=0.15), n=200)
    assert all(t - s * 0.01 == pytest.approx(0.15, abs=0.0101) for t, s in got)
    assert all(t - s * 0.01 >= 0.15 - 1e-9 for t, s in got)


@pytest.mark.parametrize("drop,burst", [(0.3, 0.0), (0.3, 3.0), (0.6, 5.0), (0.1, 1.0)])
def test_long_run_loss_and_mean_burst_length(drop, burst):
    link, got = run_link(LinkSpec(drop=drop, burst=burst), n=60000)
    delivered = {s for _, s in got}
    lost = [k not in delivered for k in range(60000)]
    assert sum(lost) / len(lost) == pytest.approx(drop, abs=0.02)
    runs, cur = [], 0
    for x in lost:
        if x:
            cur += 1
        elif cur:
            runs.append(cur)
            cur = 0
    mean_burst = sum(runs) / len(runs)
    expected = burst if burst > 0 else 1.0 / (1.0 - drop)     # iid: geometric runs
    assert mean_burst == pytest.approx(max(expected, 1.0), rel=0.1)


def test_jitter_reorders_unless_fifo():
    _, got = run_link(LinkSpec(latency=0.1, jitter=0.03), n=2000)
    seqs = [s for _, s in got]
    assert seqs != sorted(seqs)
    _, got = run_link(LinkSpec(latency=0.1, jitter=0.03, reorder=False), n=2000)
    seqs = [s for _, s in got]
    assert seqs == sorted(seqs)


def test_duplicates_and_outage_window():
    link, got = run_link(LinkSpec(duplicate=0.2), n=5000)
    assert len(got) - 5000 == link.duplicated and 800 < link.duplicated < 1200
    _, got = run_link(LinkSpec(outages=((1.0, 0.5),)), n=300)
    seqs = {s for _, s in got}
    assert not any(100 <= k < 150 for k in seqs)
    assert all(k in seqs for k in range(0, 100)) and all(k in seqs for k in range(150, 300))


def test_link_is_seeded():
    spec = LinkSpec(latency=0.1, jitter=0.02, drop=0.3, burst=3.0)
    assert run_link(spec, n=3000, seed=5)[1] == run_link(spec, n=3000, seed=5)[1]
    assert run_link(spec, n=3000, seed=5)[1] != run_link(spec, n=3000, seed=6)[1]


def test_predict_follows_the_arc():
    s = predict(State(0.0, 0.0, 0.0, 1.0, 0.5), math.pi)      # quarter circle, r = 2
    assert (s.x, s.y, s.theta) == pytest.approx((2.0, 2.0, math.pi / 2), abs=1e-9)
    s = predict(State(0.0, 0.0, 0.0, 1.0, 0.5), 2 * math.pi)  # half a circle
    assert (s.x, s.y) == pytest.approx((0.0, 4.0), abs=1e-9)
    s = predict(State(1.0, 2.0, math.pi / 2, 0.5, 0.0), 2.0)
    assert (s.x, s.y, s.theta) == pytest.approx((1.0, 3.0, math.pi / 2))


@settings(max_examples=50)
@given(st.floats(-3, 3), st.floats(0, 1), st.floats(-1, 1), st.floats(0, 2))
def test_predict_composes(th, v, w, dt):
    s0 = State(0.0, 0.0, th, v, w)
    a = predict(predict(s0, dt / 2), dt / 2)
    b = predict(s0, dt)
    assert (a.x, a.y) == pytest.approx((b.x, b.y), abs=1e-9)


@pytest.mark.parametrize("w", [0.0, 1.19e-7, -3e-7, 9.9e-7, 1e-6, -1.01e-6, 2e-5, 1e-4, 3e-3])
def test_predict_is_the_exact_arc_at_small_turn_rates(w):
    """Around the turn rates where a straight-line shortcut or the v / w (sin - sin) form
    lose accuracy (hypothesis found 1.19e-7: 1.2e-7 m apart): halves compose, and the
    point is on the arc's circle (or the line) to 1e-9 m."""
    s0 = State(0.0, 0.0, 0.3, 1.0, w)
    for dt in (0.01, 0.5, 2.0):
        a, b = predict(predict(s0, dt / 2), dt / 2), predict(s0, dt)
        assert (a.x, a.y) == pytest.approx((b.x, b.y), abs=1e-9)
        n = 4000                         # the arc integrated in small straight steps
        x = y = 0.0
        for k in range(n):
            th = 0.3 + w * dt * (k + 0.5) / n
            x, y = x + dt / n * math.cos(th), y + dt / n * math.sin(th)
        assert (b.x, b.y) == pytest.approx((x, y), abs=1e-9)


def test_leader_estimate_discards_old_and_duplicates_and_goes_stale():
    est = LeaderEstimate(staleness_limit=0.5, prediction=True)
    assert est.estimate(0.0) is None
    assert est.receive(3, 0.30, State(0.0, 0.0, 0.0, 1.0, 0.0))
    assert not est.receive(2, 0.20, State(9.0, 9.0, 0.0, 0.0, 0.0))   # out of order
    assert not est.receive(3, 0.30, State(9.0, 9.0, 0.0, 0.0, 0.0))   # duplicate
    assert est.counters == {"accepted": 1, "out_of_order": 1, "duplicate": 1}
    s = est.estimate(0.50)                           # predicted 0.2 s forward at 1 m/s
    assert s.x == pytest.approx(0.2)
    assert est.estimate(0.81) is None and est.stale(0.81)
    est.receive(4, 0.90, State(1.0, 0.0, 0.0, 1.0, 0.0))
    assert est.estimate(0.95).x == pytest.approx(1.05)                 # rejoined
    raw = LeaderEstimate(prediction=False)
    raw.receive(1, 0.0, State(0.0, 0.0, 0.0, 1.0, 0.0))
    assert raw.estimate(0.3).x == 0.0
