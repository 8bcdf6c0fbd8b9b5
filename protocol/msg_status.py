"""The status message (protocol.messages): a robot process's slow-rate health report and
its control-loop timing."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar, Mapping

from protocol.payload import (MAX_COUNTER, MAX_COUNTER_NAME, MAX_COUNTERS, MAX_LOOP_TIME,
                              MAX_REASON, MAX_ROBOT_ID, _err, _float, _int, _Message, _mode,
                              _seq_of, _str)


@dataclass(frozen=True)
class LoopStats:
    """Control-loop timing of a robot process (seconds)."""

    ticks: int = 0
    overruns: int = 0
    jitter_p50: float = 0.0
    jitter_p99: float = 0.0
    jitter_max: float = 0.0
    exec_p50: float = 0.0
    exec_p99: float = 0.0
    exec_max: float = 0.0

    _keys: ClassVar[tuple[str, ...]] = ("ticks", "overruns", "jitter_p50", "jitter_p99",
                                        "jitter_max", "exec_p50", "exec_p99", "exec_max")

    def __post_init__(self) -> None:
        s = object.__setattr__
        s(self, "ticks", _int("stats.ticks", self.ticks, 0, MAX_COUNTER))
        s(self, "overruns", _int("stats.overruns", self.overruns, 0, MAX_COUNTER))
        for k in self._keys[2:]:
            s(self, k, _float(f"stats.{k}", getattr(self, k), 0.0, MAX_LOOP_TIME))

    def to_wire(self) -> list:
        return [getattr(self, k) for k in self._keys]

    @classmethod
    def from_wire(cls, x: Any) -> "LoopStats":
        t = _seq_of("stats", x, len(cls._keys))
        if len(t) != len(cls._keys):
            raise _err(f"stats: expected {len(cls._keys)} elements, got {len(t)}", "bad_schema")
        return cls(*t)


@dataclass(frozen=True)
class Status(_Message):
    """Slow-rate health report of a robot process, on ``status_key``."""

    robot_id: int
    seq: int
    stamp: float
    mode: str
    reason: str = ""
    stats: LoopStats = field(default_factory=LoopStats)
    counters: Mapping[str, int] = field(default_factory=dict, hash=False)

    KIND: ClassVar[str] = "status"
    _fields: ClassVar[frozenset[str]] = frozenset({"id", "mode", "why", "loop", "cnt"})

    def __post_init__(self) -> None:
        self._check_header()
        s = object.__setattr__
        s(self, "robot_id", _int("id", self.robot_id, 0, MAX_ROBOT_ID))
        s(self, "mode", _mode(self.mode))
        s(self, "reason", _str("why", self.reason, MAX_REASON))
        if not isinstance(self.stats, LoopStats):
            raise _err("stats: expected LoopStats", "bad_schema")
        if not isinstance(self.counters, Mapping):
            raise _err(f"cnt: expected map, got {type(self.counters).__name__}", "bad_schema")
        if len(self.counters) > MAX_COUNTERS:
            raise _err(f"cnt: more than {MAX_COUNTERS} counters", "out_of_range")
        c = {}
        for k, val in self.counters.items():
            c[_str("cnt key", k, MAX_COUNTER_NAME)] = _int(f"cnt[{k!r}]", val, 0, MAX_COUNTER)
        s(self, "counters", c)

    def _body(self) -> dict:
        return {"id": self.robot_id, "mode": self.mode, "why": self.reason,
                "loop": self.stats.to_wire(), "cnt": dict(self.counters)}

    @classmethod
    def _from(cls, d: dict) -> "Status":
        return cls(robot_id=d["id"], seq=d["seq"], stamp=d["ts"], mode=d["mode"],
                   reason=d["why"], stats=LoopStats.from_wire(d["loop"]), counters=d["cnt"])
