"""The world messages (protocol.messages): the obstacle snapshot and the plant's ground
truth."""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from protocol.payload import (MAX_OBSTACLES, MAX_POS, MAX_ROBOT_ID, MAX_ROBOTS, MAX_TIME, MAX_V,
                              _as_list, _err, _float, _int, _Message, _positive, _seq_of,
                              _state, _vec2)


@dataclass(frozen=True)
class Obstacles(_Message):
    """Obstacle snapshot at scenario time ``t``: centers (M,2), radii (M,), velocities (M,2).

    Stored as tuples (hashable, comparable); ``arrays()`` gives numpy arrays in the shapes of
    ``formation.core.world.Obstacles.at(t)``.
    """

    seq: int
    stamp: float
    t: float
    centers: tuple[tuple[float, float], ...] = ()
    radii: tuple[float, ...] = ()
    velocities: tuple[tuple[float, float], ...] = ()

    KIND: ClassVar[str] = "obstacles"
    _fields: ClassVar[frozenset[str]] = frozenset({"t", "c", "r", "vel"})

    def __post_init__(self) -> None:
        self._check_header()
        s = object.__setattr__
        s(self, "t", _float("t", self.t, -MAX_TIME, MAX_TIME))
        c = _seq_of("c", _as_list(self.centers), MAX_OBSTACLES)
        r = _seq_of("r", _as_list(self.radii), MAX_OBSTACLES)
        v = _seq_of("vel", _as_list(self.velocities), MAX_OBSTACLES)
        if not len(c) == len(r) == len(v):
            raise _err(f"obstacles: {len(c)} centers, {len(r)} radii, {len(v)} velocities",
                       "bad_schema")
        s(self, "centers", tuple(_vec2(f"c[{i}]", _as_list(p), MAX_POS) for i, p in enumerate(c)))
        s(self, "radii", tuple(_positive(f"r[{i}]", x) for i, x in enumerate(r)))
        s(self, "velocities", tuple(_vec2(f"vel[{i}]", _as_list(p), MAX_V) for i, p in enumerate(v)))

    @classmethod
    def from_arrays(cls, seq: int, stamp: float, t: float, centers, radii, velocities) -> "Obstacles":
        return cls(seq=seq, stamp=stamp, t=t, centers=_as_list(centers), radii=_as_list(radii),
                   velocities=_as_list(velocities))

    def arrays(self):
        import numpy as np
        return (np.array(self.centers, dtype=float).reshape(-1, 2),
                np.array(self.radii, dtype=float).reshape(-1),
                np.array(self.velocities, dtype=float).reshape(-1, 2))

    def _body(self) -> dict:
        return {"t": self.t, "c": [list(p) for p in self.centers], "r": list(self.radii),
                "vel": [list(p) for p in self.velocities]}

    @classmethod
    def _from(cls, d: dict) -> "Obstacles":
        # reject non-arrays here so numpy-style conversion in __post_init__ never sees them
        return cls(seq=d["seq"], stamp=d["ts"], t=d["t"], centers=_seq_of("c", d["c"], MAX_OBSTACLES),
                   radii=_seq_of("r", d["r"], MAX_OBSTACLES),
                   velocities=_seq_of("vel", d["vel"], MAX_OBSTACLES))


@dataclass(frozen=True)
class Truth(_Message):
    """Plant ground truth at scenario time ``t``: one (x, y, theta, v, w) row per robot id."""

    seq: int
    stamp: float
    t: float
    robot_ids: tuple[int, ...] = ()
    states: tuple[tuple[float, float, float, float, float], ...] = ()

    KIND: ClassVar[str] = "truth"
    _fields: ClassVar[frozenset[str]] = frozenset({"t", "ids", "s"})

    def __post_init__(self) -> None:
        self._check_header()
        s = object.__setattr__
        s(self, "t", _float("t", self.t, -MAX_TIME, MAX_TIME))
        ids = _seq_of("ids", _as_list(self.robot_ids), MAX_ROBOTS)
        st = _seq_of("s", _as_list(self.states), MAX_ROBOTS)
        if len(ids) != len(st):
            raise _err(f"truth: {len(ids)} ids but {len(st)} states", "bad_schema")
        s(self, "robot_ids", tuple(_int(f"ids[{i}]", x, 0, MAX_ROBOT_ID) for i, x in enumerate(ids)))
        if len(set(self.robot_ids)) != len(self.robot_ids):
            raise _err("truth: duplicate robot ids", "bad_schema")
        s(self, "states", tuple(_state(f"s[{i}]", _as_list(row)) for i, row in enumerate(st)))

    def arrays(self):
        import numpy as np
        return (np.array(self.robot_ids, dtype=int), np.array(self.states, dtype=float).reshape(-1, 5))

    def _body(self) -> dict:
        return {"t": self.t, "ids": list(self.robot_ids), "s": [list(r) for r in self.states]}

    @classmethod
    def _from(cls, d: dict) -> "Truth":
        return cls(seq=d["seq"], stamp=d["ts"], t=d["t"], robot_ids=_seq_of("ids", d["ids"], MAX_ROBOTS),
                   states=_seq_of("s", d["s"], MAX_ROBOTS))
