"""Fixed-rate loop and clocks (no processes)."""
import time

import pytest

from agents.loop import FixedRateLoop
from formation.clock import LockstepClock, RealClock, ScaledClock


def test_lockstep_loop_hits_every_deadline():
    clock = LockstepClock()
    loop = FixedRateLoop(clock, 0.01)
    seen = []
    loop.run(lambda k, t: seen.append((k, t)), lambda: len(seen) >= 100)
    assert [k for k, _ in seen] == list(range(100))
    assert seen[-1][1] == pytest.approx(0.99)
    s = loop.stats.summary()
    assert s["overruns"] == 0 and s["skipped"] == 0
    assert s["jitter_ms"]["max"] == pytest.approx(0.0, abs=1e-9)


def test_overrun_is_counted_and_missed_ticks_skipped():
    clock = LockstepClock()
    loop = FixedRateLoop(clock, 0.01)
    seen = []

    def tick(k, t):
        seen.append(k)
        if k == 5:
            clock.advance(0.035)      # this tick takes 3.5 periods

    loop.run(tick, lambda: len(seen) >= 10)
    # tick 5 ends at 0.085: deadlines 6, 7, 8 are in the past and skipped
    assert seen == [0, 1, 2, 3, 4, 5, 9, 10, 11, 12]
    assert loop.stats.overruns == 1 and loop.stats.skipped == 3


def test_scaled_clock_shares_epoch_and_speed():
    epoch = time.monotonic()
    a, b = ScaledClock(4.0, epoch), ScaledClock(4.0, epoch)
    ta, tb = a.now(), b.now()
    assert abs(tb - ta) < 0.01
    t0 = a.now()
    a.sleep_until(t0 + 0.2)               # 0.2 clock s = 50 ms wall at 4x
    assert a.now() >= t0 + 0.2
    assert a.to_wall(0.2) == pytest.approx(0.05)
    assert RealClock(epoch).speed == 1.0


def test_real_loop_keeps_absolute_deadlines():
    """On the real clock: every tick runs at its own deadline t0 + k T (no drift from
    adding periods to late wakes), never before it, and every deadline not run is one
    the loop counted as skipped.  How late a wake is depends on the machine, so it is
    the benchmarks' (benchmarks.loop_timing), not asserted here."""
    clock = RealClock()
    t0 = clock.now() + 0.01
    loop = FixedRateLoop(clock, 0.01, t0=t0)
    seen = []
    loop.run(lambda k, t: seen.append((k, t, clock.now())), lambda: len(seen) >= 30)
    assert loop.stats.summary()["ticks"] == 30
    for k, t, woke in seen:
        assert t == loop.deadline(k) == t0 + k * 0.01
        assert woke >= t
    ks = [k for k, _, _ in seen]
    assert ks[0] == 0 and all(b > a for a, b in zip(ks, ks[1:]))
    assert sum(b - a - 1 for a, b in zip(ks, ks[1:])) == loop.stats.skipped
