"""Reading a run.mcap back the way a user's tool would: the mcap package's readers only."""
from __future__ import annotations

import collections
import json
from pathlib import Path


def summary(path: Path, stream: bool = False) -> dict:
    """topic -> {"schema", "encoding", "n", "first", "last" (log time s), "msgs" (decoded)}.

    ``stream``: the sequential reader (a file cut short by a kill has no summary)."""
    from mcap.reader import make_reader
    from mcap.records import Channel, Message, Schema
    from mcap.stream_reader import StreamReader
    out = collections.defaultdict(lambda: {"n": 0, "first": None, "last": None, "msgs": []})

    def add(topic, schema, enc, log_time, data):
        d = out[topic]
        d["schema"], d["encoding"] = schema, enc
        d["n"] += 1
        t = log_time / 1e9
        d["first"] = t if d["first"] is None else min(d["first"], t)
        d["last"] = t if d["last"] is None else max(d["last"], t)
        d["msgs"].append(json.loads(data))

    with open(path, "rb") as f:
        if not stream:
            for schema, ch, m in make_reader(f).iter_messages():
                add(ch.topic, schema.name, ch.message_encoding, m.log_time, m.data)
            return dict(out)
        schemas, chans = {}, {}
        try:
            for rec in StreamReader(f).records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec.name
                elif isinstance(rec, Channel):
                    chans[rec.id] = (rec.topic, schemas[rec.schema_id], rec.message_encoding)
                elif isinstance(rec, Message):
                    add(*chans[rec.channel_id], rec.log_time, rec.data)
        except Exception as e:           # the cut: only an end-of-file error may end it
            assert type(e).__name__ == "EndOfFile", repr(e)
    return dict(out)


def expected_schemas(ids) -> dict[str, str]:
    want = {"/tf": "foxglove.FrameTransforms", "/scene": "foxglove.SceneUpdate",
            "/status": "formation.Status", "/faults": "formation.Fault",
            "/plant/state": "formation.PlantState"}
    for rid in ids:
        want.update({f"/robot{rid}/pose": "foxglove.PoseInFrame",
                     f"/robot{rid}/estimate": "foxglove.PoseInFrame",
                     f"/robot{rid}/reference": "foxglove.PoseInFrame",
                     f"/robot{rid}/control": "formation.Control"})
    return want


def channels(path: Path) -> dict[str, str]:
    """Every channel of the file (with or without messages) -> schema name."""
    from mcap.reader import make_reader
    with open(path, "rb") as f:
        s = make_reader(f).get_summary()
    return {ch.topic: s.schemas[ch.schema_id].name for ch in s.channels.values()}
