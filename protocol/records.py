"""The run's records: MCAP channels, their schemas and message layouts, a streaming writer
and a reader that survives a truncated file.

Every process of a launch streams its own MCAP file into the output directory
(``robot<N>.mcap``, ``plant.mcap``; a restarted process writes the next free segment,
``robot<N>.1.mcap``, ...), the launcher merges them into ``run.mcap``, and
``formation simulate`` writes ``run.mcap`` from its result.  Log times are the scenario's
clock (ns since t = 0).  Messages are JSON (``jsonschema`` schemas); the Foxglove
well-known schemas (``foxglove.PoseInFrame``, ``foxglove.FrameTransforms``,
``foxglove.SceneUpdate``) are used by name, so Foxglove's panels understand them.

Channels (topic -> schema):

=========================  =========================  =====================================
``/robot<N>/pose``         foxglove.PoseInFrame       true pose, plant, every control tick
``/robot<N>/estimate``     foxglove.PoseInFrame       robot's own estimate, every tick
``/robot<N>/reference``    foxglove.PoseInFrame       its reference (ticks it has one)
``/robot<N>/control``      formation.Control          torques, surfaces, mode, errors
``/robot<N>/loop``         formation.LoopTiming       loop wake latency / exec (batches)
``/plant/state``           formation.PlantState       all true states + applied torques
``/tf``                    foxglove.FrameTransforms   world -> robot<N>, every tick
``/scene``                 foxglove.SceneUpdate       obstacles, bodies, goal, slots (10 Hz)
``/status``                formation.Status           mode changes, holds, overruns
``/faults``                formation.Fault            injected faults and process events
``/can/robot<N>``          formation.CanFrame         robot N's CAN frames (launch only)
=========================  =========================  =====================================

Cost on a 100 Hz loop: :class:`StreamWriter` writes Message records itself (one
``struct.pack`` into a 1 MiB buffered file; ``mcap.Writer.add_message`` costs ~10x more in
Python) and flushes the buffer to the kernel at most every FLUSH_EVERY wall seconds, so a
SIGKILL loses at most that much.  The file is not chunked: a truncated file reads back up
to its last whole record (:func:`read`).  Header, schemas, channels and the closing
summary are written by the ``mcap`` package's Writer.
"""
from __future__ import annotations

import json
import math
import re
import struct
import time
from pathlib import Path
from typing import Iterator

FLUSH_EVERY = 0.5            # wall s between flushes (a SIGKILL loses at most this)
BUFFER = 1 << 20             # bytes of file buffer: a flush's worth at any team size
PROFILE = "formation"
NS = 1_000_000_000
_MESSAGE = struct.Struct("<BQHIQQ")       # opcode, record length, channel, seq, log, publish
_OP_MESSAGE = 0x05

# --- schemas -------------------------------------------------------------------------------
_TIME = {"type": "object", "properties": {"sec": {"type": "integer", "minimum": 0},
                                          "nsec": {"type": "integer", "minimum": 0}}}
_VEC3 = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}
_QUAT = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}
_POSE = {"type": "object", "properties": {"position": _VEC3, "orientation": _QUAT}}
_COLOR = {"type": "object", "properties": {k: {"type": "number"} for k in "rgba"}}
_NUM_OR_NULL = {"type": ["number", "null"]}


def _obj(title: str, props: dict, desc: str = "") -> dict:
    return {"title": title, "description": desc, "type": "object", "properties": props}


_PRIM = {"pose": _POSE, "size": _VEC3, "color": _COLOR}
SCHEMAS: dict[str, dict] = {
    "foxglove.PoseInFrame": _obj("foxglove.PoseInFrame", {
        "timestamp": _TIME, "frame_id": {"type": "string"}, "pose": _POSE},
        "A timestamped pose for an object or reference frame in 3D space"),
    "foxglove.FrameTransforms": _obj("foxglove.FrameTransforms", {
        "transforms": {"type": "array", "items": _obj("foxglove.FrameTransform", {
            "timestamp": _TIME, "parent_frame_id": {"type": "string"},
            "child_frame_id": {"type": "string"}, "translation": _VEC3, "rotation": _QUAT})}},
        "An array of FrameTransform messages"),
    "foxglove.SceneUpdate": _obj("foxglove.SceneUpdate", {
        "deletions": {"type": "array"},
        "entities": {"type": "array", "items": _obj("foxglove.SceneEntity", {
            "timestamp": _TIME, "frame_id": {"type": "string"}, "id": {"type": "string"},
            "lifetime": _TIME, "frame_locked": {"type": "boolean"},
            "metadata": {"type": "array"}, "arrows": {"type": "array"},
            "cubes": {"type": "array", "items": _obj("foxglove.CubePrimitive", _PRIM)},
            "spheres": {"type": "array", "items": _obj("foxglove.SpherePrimitive", _PRIM)},
            "cylinders": {"type": "array", "items": _obj("foxglove.CylinderPrimitive", {
                **_PRIM, "bottom_scale": {"type": "number"}, "top_scale": {"type": "number"}})},
            "lines": {"type": "array"}, "triangles": {"type": "array"},
            "texts": {"type": "array"}, "models": {"type": "array"}})}},
        "An update to the entities displayed in a 3D scene"),
    "formation.Control": _obj("formation.Control", {
        "k": {"type": "integer"}, "t": {"type": "number"},
        **{f: _NUM_OR_NULL for f in ("tau_right", "tau_left", "s1", "s2", "v_ref", "w_ref",
                                     "v_est", "w_est", "formation_error", "tracking_error",
                                     "leader_age_ms")},
        "mode": {"type": "string"}, "done": {"type": "boolean"}},
        "One control tick of a robot (null: not computed on this tick)"),
    "formation.LoopTiming": _obj("formation.LoopTiming", {
        "first": {"type": "integer"},
        "latency": {"type": "array", "items": {"type": "number"}},
        "exec": {"type": "array", "items": {"type": "number"}},
        "wake": {"type": "array", "items": {"type": "number"}}},
        "Loop samples first.. (clock s): wake - deadline, end - wake, wake"),
    "formation.PlantState": _obj("formation.PlantState", {
        "k": {"type": "integer"}, "ids": {"type": "array", "items": {"type": "integer"}},
        "state": {"type": "array", "items": {"type": "array", "items": {"type": "number"}}},
        "tau": {"type": "array", "items": {"type": "array", "items": {"type": "number"}}}},
        "True (x, y, theta, v, w) and applied wheel torques (right, left) per robot at tick k"),
    "formation.Status": _obj("formation.Status", {
        "process": {"type": "string"}, "t": {"type": "number"}, "mode": {"type": "string"},
        "reason": {"type": "string"}, "overruns": {"type": ["integer", "null"]},
        "counters": {"type": "object"}}, "A process's state: on change and about once a second"),
    "formation.CanFrame": _obj("formation.CanFrame", {
        "t": {"type": "number"}, "id": {"type": "integer"}, "extended": {"type": "boolean"},
        "data": {"type": "string"}, "name": {"type": "string"},
        "node": {"type": ["integer", "null"]}, "signals": {"type": "object"}},
        "One CAN frame as the launcher's logger saw it (data in hex), decoded with "
        "protocol/formation.dbc where it is one of its frames (name empty otherwise)"),
    "formation.Fault": _obj("formation.Fault", {
        "t": _NUM_OR_NULL, "what": {"type": "string"}, "process": {"type": "string"},
        "pid": {"type": ["integer", "null"]}}, "An injected fault or a process event"),
}


def robot_topics(rid: int) -> dict[str, str]:
    return {f"/robot{rid}/{name}": schema for name, schema in (
        ("pose", "foxglove.PoseInFrame"), ("estimate", "foxglove.PoseInFrame"),
        ("reference", "foxglove.PoseInFrame"), ("control", "formation.Control"),
        ("loop", "formation.LoopTiming"))}


GLOBAL_TOPICS = {"/plant/state": "formation.PlantState", "/tf": "foxglove.FrameTransforms",
                 "/scene": "foxglove.SceneUpdate", "/status": "formation.Status",
                 "/faults": "formation.Fault"}


def schema_of(topic: str) -> str:
    m = re.fullmatch(r"/robot(\d+)/\w+", topic)
    if m:
        return robot_topics(int(m.group(1)))[topic]
    if re.fullmatch(r"/can/\w+", topic):
        return "formation.CanFrame"
    return GLOBAL_TOPICS[topic]


# --- message layouts -----------------------------------------------------------------------
def log_time(t: float) -> int:
    """Scenario seconds -> MCAP log time (ns); the records hold t >= 0 only."""
    return max(0, int(round(t * NS)))


def _stamp(ns: int) -> str:
    return '{"sec":%d,"nsec":%d}' % divmod(ns, NS)


# %-templates, not json.dumps: every process writes these at its loop's rate
_POSE_FMT = ('{"timestamp":%s,"frame_id":"world","pose":{"position":{"x":%.9g,"y":%.9g,"z":0},'
             '"orientation":{"x":0,"y":0,"z":%.9g,"w":%.9g}}}')
_TF_FMT = ('{"timestamp":%s,"parent_frame_id":"world","child_frame_id":"robot%d",'
           '"translation":{"x":%.9g,"y":%.9g,"z":0},"rotation":{"x":0,"y":0,"z":%.9g,"w":%.9g}}')
_CONTROL_FMT = ('{"k":%d,"t":%.9g,"tau_right":%.9g,"tau_left":%.9g,"s1":%.9g,"s2":%.9g,'
                '"v_ref":%.9g,"w_ref":%.9g,"v_est":%.9g,"w_est":%.9g,"formation_error":%.9g,'
                '"tracking_error":%.9g,"leader_age_ms":%.9g,"mode":"%s","done":%s}')


def _nulls(text: str) -> str:
    # JSON has no NaN: a quantity not computed on a tick is null (no key or mode holds
    # "nan" or "inf", so the replacement touches numbers only)
    if "nan" in text or "inf" in text:
        text = text.replace("-inf", "null").replace("inf", "null").replace("nan", "null")
    return text


def pose_msg(ns: int, x: float, y: float, theta: float) -> bytes:
    return _nulls(_POSE_FMT % (_stamp(ns), x, y, math.sin(0.5 * theta),
                               math.cos(0.5 * theta))).encode()


def tf_msg(ns: int, poses) -> bytes:
    """``poses``: (robot id, x, y, theta) per robot."""
    st = _stamp(ns)
    return _nulls('{"transforms":[%s]}' % ",".join(
        _TF_FMT % (st, rid, x, y, math.sin(0.5 * th), math.cos(0.5 * th))
        for rid, x, y, th in poses)).encode()


def control_msg(k: int, t: float, tau_right: float, tau_left: float, s1: float, s2: float,
                v_ref: float, w_ref: float, v_est: float, w_est: float, formation_error: float,
                tracking_error: float, leader_age_ms: float, mode: str, done: bool) -> bytes:
    return _nulls(_CONTROL_FMT % (k, t, tau_right, tau_left, s1, s2, v_ref, w_ref, v_est, w_est,
                                  formation_error, tracking_error, leader_age_ms, mode,
                                  "true" if done else "false")).encode()


def can_frame_msg(t: float, arb: int, extended: bool, data_hex: str, name: str, node,
                  signals: dict) -> bytes:
    return json_msg({"t": t, "id": arb, "extended": extended, "data": data_hex, "name": name,
                     "node": node, "signals": signals})


def can_frame_of(t: float, msg) -> bytes:
    """formation.CanFrame of a python-can Message at scenario time ``t``, DBC-decoded where
    it is one of the DBC's frames (an E2E frame's CRC is not checked: a bad one is shown as
    it was sent; any other frame has an empty name)."""
    from protocol import can_codec as cc
    try:
        name, node, sig = cc.decode(msg, verify_crc=False)
    except Exception:                   # not one of the DBC's frames, or malformed
        name, node, sig = "", None, {}
    return can_frame_msg(t, msg.arbitration_id, bool(msg.is_extended_id),
                         bytes(msg.data).hex().upper(), name, node, sig)


def json_msg(obj) -> bytes:
    return _nulls(json.dumps(obj, separators=(",", ":"))).encode()


def plant_state_msg(k: int, ids, state, tau) -> bytes:
    """``state`` (N, 5) and ``tau`` (N, 2) as nested lists."""
    return json_msg({"k": k, "ids": list(ids), "state": state, "tau": tau})


def yaw(orientation: dict) -> float:
    return 2.0 * math.atan2(orientation["z"], orientation["w"])


def pose_of(msg: dict) -> tuple[float, float, float]:
    p = msg["pose"]
    return p["position"]["x"], p["position"]["y"], yaw(p["orientation"])


# --- scene ---------------------------------------------------------------------------------
_GREY = {"r": 0.45, "g": 0.45, "b": 0.5, "a": 0.9}
_ROLE = {"leader": {"r": 0.85, "g": 0.15, "b": 0.15, "a": 1.0},
         "follower": {"r": 0.15, "g": 0.35, "b": 0.85, "a": 1.0}}
_GOAL = {"r": 0.1, "g": 0.7, "b": 0.2, "a": 0.8}
_SLOT = {"r": 0.0, "g": 0.0, "b": 0.0, "a": 0.6}
_FLAT = {"x": 0, "y": 0, "z": 0, "w": 1}


def _at(x, y, z=0.0, theta=0.0) -> dict:
    return {"position": {"x": float(x), "y": float(y), "z": float(z)},
            "orientation": {"x": 0, "y": 0, "z": math.sin(0.5 * theta), "w": math.cos(0.5 * theta)}}


def _entity(ns: int, eid: str, **prims) -> dict:
    st = dict(zip(("sec", "nsec"), divmod(ns, NS)))
    e = {"timestamp": st, "frame_id": "world", "id": eid, "lifetime": {"sec": 0, "nsec": 0},
         "frame_locked": False, "metadata": [], "arrows": [], "cubes": [], "spheres": [],
         "cylinders": [], "lines": [], "triangles": [], "texts": [], "models": []}
    e.update(prims)
    return e


def scene_msg(ns: int, obstacles, robots, goal, slots, body_radius: float) -> bytes:
    """``obstacles`` (x, y, r); ``robots`` (id, role, x, y, theta); ``goal`` (x, y) or None;
    ``slots`` (follower id, x, y)."""
    ents = [_entity(ns, "obstacles", cylinders=[
        {"pose": _at(x, y, 0.25), "size": {"x": 2 * r, "y": 2 * r, "z": 0.5},
         "bottom_scale": 1, "top_scale": 1, "color": _GREY} for x, y, r in obstacles])]
    for rid, role, x, y, th in robots:
        d = 2 * body_radius
        ents.append(_entity(ns, f"robot{rid}", cylinders=[
            {"pose": _at(x, y, 0.1, th), "size": {"x": d, "y": d, "z": 0.2}, "bottom_scale": 1,
             "top_scale": 1, "color": _ROLE.get(role, _GREY)}],
            cubes=[{"pose": _at(x + 0.75 * body_radius * math.cos(th),
                                y + 0.75 * body_radius * math.sin(th), 0.22, th),
                    "size": {"x": 0.5 * body_radius, "y": 0.15 * body_radius, "z": 0.05},
                    "color": {"r": 1, "g": 1, "b": 1, "a": 1}}]))
    if goal is not None:
        ents.append(_entity(ns, "goal", spheres=[
            {"pose": _at(goal[0], goal[1], 0.1), "size": {"x": 0.4, "y": 0.4, "z": 0.4},
             "color": _GOAL}]))
    ents.append(_entity(ns, "slots", spheres=[
        {"pose": _at(x, y, 0.05), "size": {"x": 0.12, "y": 0.12, "z": 0.12}, "color": _SLOT}
        for _, x, y in slots]))
    return json_msg({"deletions": [], "entities": ents})


# --- writing -------------------------------------------------------------------------------
class StreamWriter:
    """One process's MCAP stream: channels registered up front, messages appended."""

    def __init__(self, path: Path, topics: dict[str, str], flush_every: float = FLUSH_EVERY,
                 metadata: dict[str, str] | None = None):
        from mcap.writer import CompressionType, IndexType, Writer
        self.path = Path(path)
        self.f = open(self.path, "xb", buffering=BUFFER)
        # no chunks, no index, no statistics: every message is written as it comes, so a
        # truncated file is valid up to its last whole record
        self.w = Writer(self.f, use_chunking=False, compression=CompressionType.NONE,
                        index_types=IndexType.NONE, use_statistics=False,
                        use_summary_offsets=False)
        self.w.start(PROFILE, "formation")
        self.ids: dict[str, int] = {}
        schema_ids: dict[str, int] = {}
        for topic, schema in topics.items():
            if schema not in schema_ids:
                schema_ids[schema] = self.w.register_schema(
                    schema, "jsonschema", json.dumps(SCHEMAS[schema]).encode())
            self.ids[topic] = self.w.register_channel(topic, "json", schema_ids[schema])
        # a metadata record makes the Writer put the channel records out now (it keeps
        # them in its builder until its next record; our messages bypass it)
        self.w.add_metadata("formation", dict(metadata or {}, file=self.path.name))
        self.seq = 0
        self.count = 0
        self.flush_every = flush_every
        self.flushed = time.monotonic()
        self.f.flush()
        self.closed = False

    def write(self, topic: str, ns: int, data: bytes) -> None:
        self.seq += 1
        self.count += 1
        # the MCAP Message record (op 0x05), byte for byte as mcap.Writer writes it
        self.f.write(_MESSAGE.pack(_OP_MESSAGE, 22 + len(data), self.ids[topic],
                                   self.seq & 0xFFFFFFFF, ns, ns))
        self.f.write(data)

    def due(self) -> bool:
        return time.monotonic() - self.flushed >= self.flush_every

    def flush(self) -> None:
        self.f.flush()                 # to the kernel: survives a SIGKILL (not a power cut)
        self.flushed = time.monotonic()

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        try:
            self.w.finish()
        finally:
            self.f.close()


def open_segment(out: Path, stem: str, topics: dict[str, str],
                 metadata: dict[str, str] | None = None) -> StreamWriter:
    """``<stem>.mcap``, or the next free ``<stem>.<i>.mcap`` (a restarted process keeps the
    records of the one before it)."""
    i = 0
    while True:
        p = Path(out) / (f"{stem}.mcap" if i == 0 else f"{stem}.{i}.mcap")
        try:
            return StreamWriter(p, topics, metadata=metadata)
        except FileExistsError:
            i += 1


def segments(out: Path, stem: str) -> list[Path]:
    """The segments of ``stem`` in the order they were written."""
    found = []
    for p in Path(out).glob(f"{stem}*.mcap"):
        m = re.fullmatch(re.escape(stem) + r"(?:\.(\d+))?\.mcap", p.name)
        if m:
            found.append((int(m.group(1) or 0), p))
    return [p for _, p in sorted(found)]


# --- reading -------------------------------------------------------------------------------
def read(path: Path) -> Iterator[tuple[str, str, int, bytes]]:
    """(topic, schema name, log time ns, data) of every message, in file order; a file cut
    short (its process was killed) ends at its last whole record."""
    from mcap.exceptions import McapError
    from mcap.records import Channel, Message, Schema
    from mcap.stream_reader import StreamReader
    schemas: dict[int, str] = {}
    channels: dict[int, tuple[str, str]] = {}
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f, record_size_limit=1 << 26).records:
                if isinstance(rec, Message):
                    ch = channels.get(rec.channel_id)
                    if ch is not None:
                        yield ch[0], ch[1], rec.log_time, rec.data
                elif isinstance(rec, Channel):
                    channels[rec.id] = (rec.topic, schemas.get(rec.schema_id, ""))
                elif isinstance(rec, Schema):
                    schemas[rec.id] = rec.name
        except (McapError, struct.error, ValueError, EOFError):
            return                     # truncated: what came before is whole


class Tail:
    """A stream file that is still being written, read as it grows: ``poll()`` returns the
    (topic, log time ns, data) of the messages whole since the last call.  The records are
    parsed by hand (magic, then opcode u8 + length u64 + body, as StreamWriter writes
    them): the ``mcap`` readers want a finished or at least a seekable, fixed file."""

    _MAGIC = b"\x89MCAP0\r\n"
    _OP_CHANNEL = 0x04

    def __init__(self, path: Path):
        self.path = Path(path)
        self.offset = 0
        self.buf = b""
        self.topics: dict[int, str] = {}

    def poll(self) -> list[tuple[str, int, bytes]]:
        try:
            with open(self.path, "rb") as f:
                f.seek(self.offset)
                new = f.read()
        except OSError:
            return []
        self.offset += len(new)
        buf = self.buf + new
        i = 0
        if self.offset == len(buf) and buf[:8] == self._MAGIC:       # the file's start
            i = 8
        out = []
        while len(buf) - i >= 9:
            op, n = buf[i], int.from_bytes(buf[i + 1:i + 9], "little")
            if len(buf) - i - 9 < n:
                break                              # not whole yet
            body = buf[i + 9:i + 9 + n]
            i += 9 + n
            if op == _OP_MESSAGE and n >= 22:
                cid = int.from_bytes(body[0:2], "little")
                topic = self.topics.get(cid)
                if topic is not None:
                    out.append((topic, int.from_bytes(body[6:14], "little"), body[22:]))
            elif op == self._OP_CHANNEL and n >= 8:
                cid = int.from_bytes(body[0:2], "little")
                ln = int.from_bytes(body[4:8], "little")
                self.topics[cid] = body[8:8 + ln].decode("utf-8", "replace")
        self.buf = buf[i:]
        return out
