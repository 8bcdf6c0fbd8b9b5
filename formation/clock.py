"""Injected clocks: one fixed-rate loop runs in real time, accelerated or lock-step.

Every process of a launched run builds the same clock from two numbers on its
command line, ``--speed`` and ``--epoch``::

    clock = ScaledClock(speed, epoch)       # epoch: a time.monotonic() reading (s)
    clock.now()                             # clock seconds = (monotonic() - epoch) * speed
    clock.sleep_until(t)                    # block until now() >= t (clock seconds)

``time.monotonic()`` is CLOCK_MONOTONIC on Linux, one system-wide counter, so the
same epoch gives the same clock in every process.  ``RealClock`` is the speed-1
case.  ``LockstepClock`` is virtual time for tests: ``sleep_until`` jumps the
clock forward instead of waiting, so a loop runs as fast as the CPU allows while
seeing perfectly periodic deadlines (``advance`` moves it by hand).

Clock seconds are *simulated* seconds; ``to_wall(dt)`` converts a clock interval
into wall seconds (divide by the speed), used for loop-timing statistics.
"""
from __future__ import annotations

import threading
import time

# Sleep in one go up to this much before a deadline, then spin on short sleeps;
# time.sleep on Linux overshoots by ~50-100 us, which is within the jitter budget.
_SPIN_MARGIN = 0.0002


class Clock:
    speed: float = 1.0

    def now(self) -> float:
        raise NotImplementedError

    def sleep_until(self, t: float) -> None:
        raise NotImplementedError

    def to_wall(self, dt: float) -> float:
        return dt / self.speed

    def describe(self) -> dict:
        return {"kind": type(self).__name__, "speed": self.speed}


SOURCES = {"monotonic": time.monotonic, "realtime": time.time}


class ScaledClock(Clock):
    """Clock seconds = (source() - epoch) * speed, shared across processes.

    ``source="monotonic"`` (default): CLOCK_MONOTONIC, one counter per kernel, so shared by
    the processes, containers and network namespaces of one machine.  ``"realtime"``:
    CLOCK_REALTIME (``time.time()``), the one that chrony/PTP keep in step across machines;
    ``epoch`` is then a Unix time (0 = plain Unix seconds).  Let the synchronisation slew,
    not step, while a run is going (chrony ``makestep`` only at boot)."""

    def __init__(self, speed: float = 1.0, epoch: float | None = None, source: str = "monotonic"):
        if not speed > 0:
            raise ValueError(f"speed must be > 0, got {speed!r}")
        if source not in SOURCES:
            raise ValueError(f"clock source must be one of {sorted(SOURCES)}, got {source!r}")
        self.speed = float(speed)
        self.source = source
        self._src = SOURCES[source]
        self.epoch = self._src() if epoch is None else float(epoch)

    def now(self) -> float:
        return (self._src() - self.epoch) * self.speed

    def sleep_until(self, t: float) -> None:
        wall_deadline = self.epoch + t / self.speed
        src = self._src
        while True:
            rest = wall_deadline - src()
            if rest <= 0:
                return
            time.sleep(rest - _SPIN_MARGIN if rest > 2 * _SPIN_MARGIN else rest)

    def describe(self) -> dict:
        return {"kind": type(self).__name__, "speed": self.speed, "epoch": self.epoch,
                "source": self.source}


class RealClock(ScaledClock):
    """Real time: ScaledClock with speed 1."""

    def __init__(self, epoch: float | None = None, source: str = "monotonic"):
        super().__init__(1.0, epoch, source)


class LockstepClock(Clock):
    """Virtual time for tests: sleep_until(t) jumps to t at once (never backwards).

    Thread-safe; ``advance(dt)`` moves time by hand.  ``cost`` (clock seconds) is
    added to the time at every ``now()`` call, to emulate execution time in tests
    of overrun handling.
    """

    def __init__(self, start: float = 0.0, speed: float = 1.0):
        self._t = float(start)
        self.speed = float(speed)
        self.cost = 0.0
        self._lock = threading.Lock()

    def now(self) -> float:
        with self._lock:
            self._t += self.cost
            return self._t

    def sleep_until(self, t: float) -> None:
        with self._lock:
            if t > self._t:
                self._t = t

    def advance(self, dt: float) -> None:
        with self._lock:
            self._t += dt


def from_args(speed: float, epoch: float | None, source: str = "monotonic") -> ScaledClock:
    """The clock a process builds from its --speed/--epoch/--clock options."""
    return RealClock(epoch, source) if speed == 1.0 else ScaledClock(speed, epoch, source)
