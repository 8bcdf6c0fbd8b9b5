"""Fixed-rate loop with absolute deadlines, ros2_control style.

    loop = FixedRateLoop(clock, period, phase=0.0)
    loop.run(tick, should_stop)             # tick(k, t_deadline) -> None, until should_stop()

Deadlines are ``t_k = t0 + phase + k * period`` on the injected clock (next += period:
no drift).  When a tick ends after the next deadline the loop counts an *overrun*
and skips the missed ticks (it resumes at the first deadline still in the future,
never catching up in a burst).  The tick number ``k`` therefore jumps when ticks are
skipped, so records stay aligned with the deadline grid.

Statistics (:class:`LoopTiming`), all in wall-clock milliseconds:

* ``latency``: wake-up time minus deadline (how late each tick started);
* ``jitter``: |actual period - nominal period| between consecutive wake-ups;
* ``exec``: execution time of the tick function;
* ``overruns`` / ``skipped``: ticks that overran and deadlines skipped.
"""
from __future__ import annotations

import math
from typing import Callable

import numpy as np

from formation.clock import Clock


class LoopTiming:
    """Per-tick timing samples in preallocated arrays (cheap on the hot path)."""

    def __init__(self, period: float, to_wall: Callable[[float], float], capacity: int = 1 << 16):
        self.period = period
        self._to_wall = to_wall
        self._lat = np.zeros(capacity)
        self._exec = np.zeros(capacity)
        self._wake = np.zeros(capacity)
        self.n = 0
        self.overruns = 0
        self.skipped = 0

    def add(self, deadline: float, wake: float, end: float) -> None:
        if self.n == len(self._lat):
            for name in ("_lat", "_exec", "_wake"):
                a = getattr(self, name)
                setattr(self, name, np.concatenate([a, np.zeros_like(a)]))
        i = self.n
        self._lat[i] = wake - deadline
        self._exec[i] = end - wake
        self._wake[i] = wake
        self.n = i + 1

    def summary(self, last: int | None = None) -> dict:
        """p50/p99/max of latency, jitter and exec time (ms wall), over the last ticks."""
        lo = 0 if last is None else max(0, self.n - last)
        lat = self._lat[lo:self.n]
        ex = self._exec[lo:self.n]
        wake = self._wake[lo:self.n]
        jit = np.abs(np.diff(wake) - self.period) if len(wake) > 1 else np.zeros(0)

        def pct(a: np.ndarray) -> dict:
            if len(a) == 0:
                return {"p50": 0.0, "p99": 0.0, "max": 0.0}
            a = np.asarray([self._to_wall(x) for x in np.percentile(a, [50, 99])] +
                           [self._to_wall(float(a.max()))]) * 1e3
            return {"p50": float(a[0]), "p99": float(a[1]), "max": float(a[2])}

        return {
            "ticks": int(self.n), "overruns": int(self.overruns), "skipped": int(self.skipped),
            "period_ms": self._to_wall(self.period) * 1e3,
            "latency_ms": pct(lat), "jitter_ms": pct(jit), "exec_ms": pct(ex),
        }

    def samples(self) -> dict[str, np.ndarray]:
        """Raw samples (clock seconds) for the loop-timing figures."""
        return {"latency": self._lat[:self.n].copy(), "exec": self._exec[:self.n].copy(),
                "wake": self._wake[:self.n].copy()}


class FixedRateLoop:
    def __init__(self, clock: Clock, period: float, t0: float = 0.0, phase: float = 0.0):
        if not period > 0:
            raise ValueError("period must be > 0")
        self.clock = clock
        self.period = float(period)
        self.t0 = float(t0) + float(phase)
        self.stats = LoopTiming(self.period, clock.to_wall)
        self.k = 0

    def deadline(self, k: int) -> float:
        return self.t0 + k * self.period

    def start_at_or_after(self, t: float) -> None:
        """Begin at the first deadline >= t (used to join a running grid)."""
        self.k = max(0, math.ceil((t - self.t0) / self.period - 1e-9))

    def run(self, tick: Callable[[int, float], None], should_stop: Callable[[], bool]) -> None:
        clock = self.clock
        period = self.period
        stats = self.stats
        while not should_stop():
            deadline = self.t0 + self.k * period
            clock.sleep_until(deadline)
            if should_stop():
                break
            wake = clock.now()
            tick(self.k, deadline)
            end = clock.now()
            stats.add(deadline, wake, end)
            nxt = self.k + 1
            next_deadline = self.t0 + nxt * period
            if end > next_deadline:
                # overran: skip every deadline already in the past
                missed = int(math.floor((end - next_deadline) / period)) + 1
                stats.overruns += 1
                stats.skipped += missed
                nxt += missed
            self.k = nxt
