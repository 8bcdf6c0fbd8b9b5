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

from typing import Any

from protocol.errors import ProtocolError
from protocol.msg_pose import Pose
from protocol.msg_status import LoopStats, Status  # noqa: F401 (LoopStats: importable from here)
from protocol.msg_world import Obstacles, Truth
from protocol.payload import (  # noqa: F401  (the payloads' names, importable from here)
    MAX_COUNTER, MAX_COUNTER_NAME, MAX_COUNTERS, MAX_LOOP_TIME, MAX_OBSTACLES, MAX_PAYLOAD,
    MAX_POS, MAX_RADIUS, MAX_REASON, MAX_ROBOT_ID, MAX_ROBOTS, MAX_SEQ, MAX_THETA, MAX_TIME,
    MAX_V, MAX_W, MODES, SCHEMA_VERSION, _err, _header, _Message, _pack, _unpack,
    payload_bytes,
)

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
