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
    clock = RealClock()
    loop = FixedRateLoop(clock, 0.01, t0=clock.now() + 0.01)
    n = []
    loop.run(lambda k, t: n.append(k), lambda: len(n) >= 30)
    s = loop.stats.summary()
    assert s["ticks"] == 30
    assert s["latency_ms"]["p50"] < 2.0
