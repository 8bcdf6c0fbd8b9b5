"""The common part of every msgpack payload (protocol.messages): the header, the limits,
the validators (all raise ProtocolError with its kind), packing and unpacking, and the
message base class; the message families are protocol.msg_pose, msg_status, msg_world.
"""
from __future__ import annotations

import math
from typing import Any, ClassVar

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
_POSE_KEYS = frozenset({"v", "k", "seq", "ts", "id", "x", "y", "th", "vel", "om", "mode",
                        "fth", "fom"})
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


# --- helpers of the message families -------------------------------------------------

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
