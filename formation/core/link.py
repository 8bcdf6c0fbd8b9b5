"""An impaired one-way link for pose samples: latency, jitter, Gilbert-Elliott loss,
duplication and scheduled outages.  Seeded: the same seed gives the same impairment.

It is the emulation used on every Zenoh pose link a follower listens to, in the robot
process and in the lock-step simulator alike, so sweeps in one process and runs of the
multi-process stack see the same link.

Loss (Gilbert-Elliott, two states): in the bad state every sample is lost, in the good
state none.  With long-run loss probability ``drop`` and mean burst length ``burst``
(samples), P(bad -> good) = 1 / burst and P(good -> bad) = drop / (burst (1 - drop)).
``burst = 0`` means independent losses with probability ``drop``.
"""
from __future__ import annotations

import heapq
import random
from dataclasses import dataclass, field


@dataclass(frozen=True)
class LinkSpec:
    latency: float = 0.0        # s, mean one-way
    jitter: float = 0.0         # s, standard deviation (delay is truncated at 0)
    drop: float = 0.0           # long-run probability a sample is lost
    burst: float = 0.0          # mean burst length in samples; 0 = independent
    duplicate: float = 0.0      # probability a delivered sample arrives twice
    reorder: bool = True        # False: deliveries keep the send order (FIFO)
    outages: tuple[tuple[float, float], ...] = ()   # (start, duration) windows, s

    @property
    def ideal(self) -> bool:
        return (self.latency == 0.0 and self.jitter == 0.0 and self.drop == 0.0
                and self.duplicate == 0.0 and not self.outages)

    @classmethod
    def from_scenario(cls, scn, robot_id: int | None = None) -> "LinkSpec":
        """The [link] section plus the [[outages]] that apply to ``robot_id``'s links."""
        link = scn.extra.get("link", {})
        outages = tuple((o["start"], o["duration"]) for o in scn.extra.get("outages", ())
                        if o["robot"] in (0, robot_id))
        return cls(latency=link.get("latency", 0.0), jitter=link.get("jitter", 0.0),
                   drop=link.get("drop", 0.0), burst=link.get("burst", 0.0),
                   duplicate=link.get("duplicate", 0.0), reorder=link.get("reorder", True),
                   outages=outages)


def link_seed(scn, robot_id: int) -> int:
    """The seed of the link a robot listens through: the same in the simulator and in
    the robot process, so both see the same impairment."""
    return scn.seed * 1009 + robot_id


@dataclass(order=True)
class _Pending:
    arrive: float
    order: int
    sample: object = field(compare=False)


class Link:
    def __init__(self, spec: LinkSpec, seed: int = 0):
        self.spec = spec
        self.rng = random.Random(seed)
        self.bad = False
        self.queue: list[_Pending] = []
        self.last_arrival = float("-inf")
        self.count = 0
        self.sent = self.dropped = self.duplicated = 0

    def _lost(self, t: float) -> bool:
        s = self.spec
        if any(start <= t < start + dur for start, dur in s.outages):
            return True
        if s.drop <= 0.0:
            return False
        if s.burst <= 0.0:
            return self.rng.random() < s.drop
        p_bg = 1.0 / max(s.burst, 1.0)
        p_gb = min(1.0, s.drop * p_bg / max(1e-9, 1.0 - s.drop))
        self.bad = (self.rng.random() >= p_bg) if self.bad else (self.rng.random() < p_gb)
        return self.bad

    def _delay(self) -> float:
        s = self.spec
        return max(0.0, s.latency + (self.rng.gauss(0.0, s.jitter) if s.jitter > 0 else 0.0))

    def push(self, t: float, sample) -> None:
        """Send ``sample`` at time t."""
        self.sent += 1
        if self._lost(t):
            self.dropped += 1
            return
        copies = 1
        if self.spec.duplicate > 0 and self.rng.random() < self.spec.duplicate:
            copies = 2
            self.duplicated += 1
        for _ in range(copies):
            arrive = t + self._delay()
            if not self.spec.reorder:
                arrive = max(arrive, self.last_arrival)
                self.last_arrival = arrive
            self.count += 1
            heapq.heappush(self.queue, _Pending(arrive, self.count, sample))

    def pop_ready(self, t: float) -> list:
        """Samples that have arrived by time t, in arrival order."""
        out = []
        while self.queue and self.queue[0].arrive <= t:
            out.append(heapq.heappop(self.queue).sample)
        return out
