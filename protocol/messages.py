"""msgpack payloads carried over Zenoh (pose, status, obstacles, ground truth).

Every payload is a msgpack map with the common header

    "v"   schema version (int, == SCHEMA_VERSION)
    "k"   message kind ("pose" | "status" | "obstacles" | "truth")
    "seq" sequence number of the source (uint64)
    "ts"  source timestamp, seconds on the source's (injected) clock (finite float >= 0)

followed by the message fields (short keys, see each class's ``_fields``). Unknown keys are
rejected: a change of layout is a new schema version.

Messages are small frozen dataclasses; the constructor validates (so an invalid message
cannot be built or encoded), ``encode() -> bytes`` packs and ``Cls.decode(data)`` unpacks
and validates. Decoding never raises anything but ``ProtocolError`` whose ``kind`` is one
of "not_msgpack", "bad_schema", "bad_version", "not_finite", "out_of_range".
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, ClassVar, Mapping

import msgpack

from protocol.errors import ProtocolError

SCHEMA_VERSION = 1
MAX_PAYLOAD = 1 << 20          # bytes; larger payloads are rejected before unpacking
MAX_SEQ = 2**64 - 1
MAX_ROBOT_ID = 2**31 - 1
MAX_OBSTACLES = 1024
MAX_ROBOTS = 1024
MAX_REASON = 256
MAX_COUNTERS = 64
MAX_COUNTER_NAME = 64
MAX_COUNTER = 2**63 - 1

# Ranges (generous physical bounds: anything outside is a bug or an attack).
MAX_POS = 1.0e6        # m
MAX_THETA = 1.0e4      # rad (not wrapped by the protocol)
MAX_V = 1.0e3          # m/s
MAX_W = 1.0e4          # rad/s
MAX_TIME = 1.0e10      # s
MAX_RADIUS = 1.0e6     # m
MAX_LOOP_TIME = 1.0e4  # s (jitter, exec time)

MODES = ("arming", "run", "hold", "stopping", "stopped", "done", "fault", "overload", "halted")
_MODE_SET = frozenset(MODES)
_POSE_KEYS = frozenset({"v", "k", "seq", "ts", "id", "x", "y", "th", "vel", "om", "mode"})
_unpackb = msgpack.unpackb
_new = object.__new__
try:                                      # a Zenoh sample's payload (not a dependency here)
    from zenoh import ZBytes as _ZBytes
except ImportError:                       # pragma: no cover
    _ZBytes = None


# --- validation helpers (all raise ProtocolError) ---------------------------------------

def _err(msg: str, kind: str) -> ProtocolError:
    return ProtocolError(msg, kind)


def _int(name: str, x: Any, lo: int, hi: int) -> int:
    if isinstance(x, bool) or not isinstance(x, int):
        raise _err(f"{name}: expected int, got {type(x).__name__}", "bad_schema")
    if not lo <= x <= hi:
        raise _err(f"{name}={x} outside [{lo}, {hi}]", "out_of_range")
    return int(x)


def _float(name: str, x: Any, lo: float, hi: float) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        raise _err(f"{name}: expected number, got {type(x).__name__}", "bad_schema")
    try:
        f = float(x)
    except (OverflowError, ValueError):
        raise _err(f"{name}: not representable as float", "out_of_range") from None
    if not math.isfinite(f):
        raise _err(f"{name}={f} is not finite", "not_finite")
    if not lo <= f <= hi:
        raise _err(f"{name}={f} outside [{lo}, {hi}]", "out_of_range")
    return f


def _str(name: str, x: Any, max_len: int) -> str:
    if not isinstance(x, str):
        raise _err(f"{name}: expected str, got {type(x).__name__}", "bad_schema")
    if len(x) > max_len:
        raise _err(f"{name}: longer than {max_len} characters", "out_of_range")
    return x


def _mode(x: Any) -> str:
    m = _str("mode", x, 16)
    if m not in MODES:
        raise _err(f"mode {m!r} not one of {MODES}", "out_of_range")
    return m


def _seq_of(name: str, x: Any, max_len: int) -> tuple:
    if isinstance(x, (str, bytes, bytearray)) or not isinstance(x, (list, tuple)):
        raise _err(f"{name}: expected array, got {type(x).__name__}", "bad_schema")
    if len(x) > max_len:
        raise _err(f"{name}: more than {max_len} elements", "out_of_range")
    return tuple(x)


def _vec2(name: str, x: Any, bound: float) -> tuple[float, float]:
    t = _seq_of(name, x, 2)
    if len(t) != 2:
        raise _err(f"{name}: expected 2 elements, got {len(t)}", "bad_schema")
    return (_float(f"{name}[0]", t[0], -bound, bound), _float(f"{name}[1]", t[1], -bound, bound))


def _header(obj: Any, kind: str, fields: frozenset[str]) -> dict:
    if not isinstance(obj, dict):
        raise _err(f"{kind}: top level is {type(obj).__name__}, expected map", "bad_schema")
    if "v" not in obj:
        raise _err(f"{kind}: missing schema version 'v'", "bad_schema")
    v = obj["v"]
    if isinstance(v, bool) or not isinstance(v, int):
        raise _err(f"{kind}: schema version is {type(v).__name__}, expected int", "bad_schema")
    if v != SCHEMA_VERSION:
        raise _err(f"{kind}: unknown schema version {v} (this build speaks {SCHEMA_VERSION})",
                   "bad_version")
    if obj.get("k") != kind:
        raise _err(f"expected kind {kind!r}, got {obj.get('k')!r}", "bad_schema")
    keys = set(obj)
    expected = fields | {"v", "k", "seq", "ts"}
    if keys != expected:
        missing, extra = sorted(map(str, expected - keys)), sorted(map(str, keys - expected))
        raise _err(f"{kind}: missing keys {missing}, unknown keys {extra}", "bad_schema")
    return obj


def _unpack(data: Any) -> Any:
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise _err(f"payload is {type(data).__name__}, expected bytes", "not_msgpack")
    if len(data) > MAX_PAYLOAD:
        raise _err(f"payload of {len(data)} bytes exceeds {MAX_PAYLOAD}", "out_of_range")
    try:
        return msgpack.unpackb(bytes(data), raw=False, strict_map_key=False,
                               use_list=True)
    except Exception as e:  # ExtraData, FormatError, StackError, UnicodeDecodeError, TypeError...
        raise _err(f"not a msgpack document: {type(e).__name__}: {e}", "not_msgpack") from None


def _pack(obj: dict) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def payload_bytes(payload: Any) -> bytes:
    """bytes of a zenoh ZBytes (sample.payload) or of a bytes-like object."""
    if isinstance(payload, (bytes, bytearray, memoryview)):
        return bytes(payload)
    to_bytes = getattr(payload, "to_bytes", None)
    if to_bytes is None:
        raise _err(f"payload is {type(payload).__name__}, expected bytes", "not_msgpack")
    return to_bytes()


class _Message:
    KIND: ClassVar[str]
    _fields: ClassVar[frozenset[str]]

    seq: int
    stamp: float

    def _check_header(self) -> None:
        object.__setattr__(self, "seq", _int("seq", self.seq, 0, MAX_SEQ))
        object.__setattr__(self, "stamp", _float("ts", self.stamp, 0.0, MAX_TIME))

    def _body(self) -> dict:
        raise NotImplementedError

    def encode(self) -> bytes:
        d = {"v": SCHEMA_VERSION, "k": self.KIND, "seq": self.seq, "ts": self.stamp}
        d.update(self._body())
        return _pack(d)

    @classmethod
    def _from(cls, d: dict):
        raise NotImplementedError

    @classmethod
    def decode(cls, data: Any):
        """Decode and validate; raises only ProtocolError."""
        d = _header(_unpack(payload_bytes(data)), cls.KIND, cls._fields)
        try:
            return cls._from(d)
        except ProtocolError:
            raise
        except Exception as e:  # defensive: the contract is "only ProtocolError"
            raise _err(f"{cls.KIND}: {type(e).__name__}: {e}", "bad_schema") from None


# --- pose ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class Pose(_Message):
    """One robot's estimated state, published every control tick on ``pose_key``."""

    robot_id: int
    seq: int
    stamp: float
    x: float
    y: float
    theta: float
    v: float
    w: float
    mode: str

    KIND: ClassVar[str] = "pose"
    _fields: ClassVar[frozenset[str]] = frozenset({"id", "x", "y", "th", "vel", "om", "mode"})

    def __post_init__(self) -> None:
        self._check_header()
        s = object.__setattr__
        s(self, "robot_id", _int("id", self.robot_id, 0, MAX_ROBOT_ID))
        s(self, "x", _float("x", self.x, -MAX_POS, MAX_POS))
        s(self, "y", _float("y", self.y, -MAX_POS, MAX_POS))
        s(self, "theta", _float("th", self.theta, -MAX_THETA, MAX_THETA))
        s(self, "v", _float("vel", self.v, -MAX_V, MAX_V))
        s(self, "w", _float("om", self.w, -MAX_W, MAX_W))
        s(self, "mode", _mode(self.mode))

    def _body(self) -> dict:
        return {"id": self.robot_id, "x": self.x, "y": self.y, "th": self.theta,
                "vel": self.v, "om": self.w, "mode": self.mode}

    @classmethod
    def _from(cls, d: dict) -> "Pose":
        return cls(robot_id=d["id"], seq=d["seq"], stamp=d["ts"], x=d["x"], y=d["y"],
                   theta=d["th"], v=d["vel"], w=d["om"], mode=d["mode"])

    @property
    def state(self) -> tuple[float, float, float, float, float]:
        """(x, y, theta, v, w), e.g. ``State(*pose.state)``."""
        return (self.x, self.y, self.theta, self.v, self.w)

    @classmethod
    def decode(cls, data: Any) -> "Pose":
        """Decode and validate; raises only ProtocolError.  Every robot decodes its
        leader's pose 100 times a second (issue 14): a pose that is plainly valid (the
        exact keys, floats in range, a known mode) is checked in one pass and built
        without the constructor's re-validation; anything else goes the general way,
        which names what is wrong."""
        try:
            b = data if type(data) is bytes else (
                data.to_bytes() if type(data) is _ZBytes else payload_bytes(data))
            if len(b) <= MAX_PAYLOAD:
                d = _unpackb(b, raw=False, strict_map_key=False)
                if type(d) is dict and d.keys() == _POSE_KEYS and d["v"] == SCHEMA_VERSION \
                        and type(d["v"]) is int and d["k"] == "pose":
                    rid, seq, ts = d["id"], d["seq"], d["ts"]
                    x, y, th, vel, om = d["x"], d["y"], d["th"], d["vel"], d["om"]
                    mode = d["mode"]
                    if (type(rid) is int and 0 <= rid <= MAX_ROBOT_ID
                            and type(seq) is int and 0 <= seq <= MAX_SEQ
                            and type(ts) is float and 0.0 <= ts <= MAX_TIME
                            and type(x) is float and -MAX_POS <= x <= MAX_POS
                            and type(y) is float and -MAX_POS <= y <= MAX_POS
                            and type(th) is float and -MAX_THETA <= th <= MAX_THETA
                            and type(vel) is float and -MAX_V <= vel <= MAX_V
                            and type(om) is float and -MAX_W <= om <= MAX_W
                            and type(mode) is str and mode in _MODE_SET):
                        p = _new(cls)
                        p.__dict__.update(robot_id=rid, seq=seq, stamp=ts, x=x, y=y, theta=th,
                                          v=vel, w=om, mode=mode)
                        return p
        except Exception:                 # the general path below says what is wrong
            pass
        return super().decode(data)


# --- status -------------------------------------------------------------------------------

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


# --- world --------------------------------------------------------------------------------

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


def _as_list(x: Any) -> Any:
    """numpy arrays -> nested lists of Python numbers; everything else unchanged."""
    tolist = getattr(x, "tolist", None)
    if tolist is not None and not isinstance(x, (list, tuple)):
        try:
            return tolist()
        except Exception:
            raise _err(f"cannot convert {type(x).__name__} to a list", "bad_schema") from None
    return x


def _positive(name: str, x: Any) -> float:
    f = _float(name, x, 0.0, MAX_RADIUS)
    if f <= 0.0:
        raise _err(f"{name}={f} must be > 0", "out_of_range")
    return f


def _state(name: str, row: Any) -> tuple[float, float, float, float, float]:
    t = _seq_of(name, row, 5)
    if len(t) != 5:
        raise _err(f"{name}: expected 5 elements, got {len(t)}", "bad_schema")
    bounds = (MAX_POS, MAX_POS, MAX_THETA, MAX_V, MAX_W)
    return tuple(_float(f"{name}[{i}]", t[i], -b, b) for i, b in enumerate(bounds))  # type: ignore[return-value]


MESSAGE_TYPES: dict[str, type] = {c.KIND: c for c in (Pose, Status, Obstacles, Truth)}


def decode_any(data: Any):
    """Decode a payload of any kind (dispatch on its "k" field); raises only ProtocolError."""
    obj = _unpack(payload_bytes(data))
    if not isinstance(obj, dict):
        raise _err(f"top level is {type(obj).__name__}, expected map", "bad_schema")
    kind = obj.get("k")
    cls = MESSAGE_TYPES.get(kind) if isinstance(kind, str) else None
    if cls is None:
        _header(obj, "?", frozenset())   # version errors take precedence over the kind
        raise _err(f"unknown message kind {kind!r}", "bad_schema")
    d = _header(obj, cls.KIND, cls._fields)
    try:
        return cls._from(d)
    except ProtocolError:
        raise
    except Exception as e:
        raise _err(f"{cls.KIND}: {type(e).__name__}: {e}", "bad_schema") from None
