"""A run directory's records -> the arrays the merge, the metrics and the figures use, and
the one ``run.mcap`` of a run.

Sources, in order: the MCAP segments the processes streamed (protocol.records:
``plant*.mcap``, ``robot<N>*.mcap``), else the ``.npz`` copies they write at exit (a
directory of an older version), and the launcher's 10 Hz truth (``truth-launcher.npz``)
for ticks no plant record holds.  Everything else reads records through here.
"""
from __future__ import annotations

import json
import math
import re
import time
from pathlib import Path

import numpy as np

from protocol import records

TRUTH_FILE = "truth-launcher.npz"
RUN_FILE = "run.mcap"
ROBOT_FIELDS = ("t", "x_ref", "y_ref", "theta_ref", "v_ref", "w_ref", "tau_right", "tau_left",
                "s1", "s2", "x_est", "y_est", "theta_est", "v_est", "w_est", "leader_age", "done")


class DirRecords:
    """Every message of a directory's MCAP segments, read once (topic -> [(ns, data)])."""

    def __init__(self, out: Path):
        self.out = Path(out)
        self.files: dict[str, list[Path]] = {}
        self.topics: dict[str, list[tuple[int, bytes]]] = {}
        self.schemas: dict[str, str] = {}
        self.by_file: dict[Path, list[tuple[str, int, bytes]]] = {}
        for p in sorted(self.out.glob("*.mcap")):
            if p.name == RUN_FILE:
                continue
            msgs = []
            for topic, schema, ns, data in records.read(p):
                msgs.append((topic, ns, data))
                self.schemas[topic] = schema
            self.by_file[p] = msgs
        self._segments("plant")
        for p in list(self.by_file):
            stem = p.name.split(".")[0]
            if stem.startswith("robot"):
                self._segments(stem)

    def _segments(self, stem: str) -> None:
        if stem in self.files:
            return
        segs = [p for p in records.segments(self.out, stem) if p in self.by_file]
        self.files[stem] = segs
        for p in segs:                    # segment order: a restart's records come later
            for topic, ns, data in self.by_file[p]:
                self.topics.setdefault(topic, []).append((ns, data))

    def has(self, stem: str) -> bool:
        return bool(self.files.get(stem))

    def messages(self, topic: str) -> list[tuple[int, dict]]:
        return [(ns, json.loads(d)) for ns, d in self.topics.get(topic, ())]


def _nan(x):
    return math.nan if x is None else x


def plant_record(out: Path, ids: list[int], recs: DirRecords | None = None) -> dict | None:
    """{"state": (K, N, 5), "tau": (K, N, 2)} by control tick (NaN where no tick), or None."""
    recs = recs or DirRecords(out)
    msgs = recs.messages("/plant/state")
    if msgs:
        rows = [m for _, m in msgs if [int(i) for i in m["ids"]] == ids]
        if rows:
            K = max(m["k"] for m in rows) + 1
            state = np.full((K, len(ids), 5), np.nan)
            tau = np.full((K, len(ids), 2), np.nan)
            for m in rows:
                if m["k"] >= 0:
                    state[m["k"]] = np.asarray(m["state"], float)
                    tau[m["k"]] = np.asarray(m["tau"], float)
            return {"state": state, "tau": tau, "source": "mcap"}
    pf = Path(out) / "plant.npz"
    if pf.exists():
        d = np.load(pf)
        return {"state": np.array(d["state"], float),
                "tau": np.array(d["tau"], float) if "tau" in d.files else None, "source": "npz"}
    return None


def robot_record(out: Path, rid: int, recs: DirRecords | None = None,
                 length: int = 0) -> dict | None:
    """The robot's per-tick arrays (the fields of ROBOT_FIELDS by tick index, at least
    ``length`` long, NaN where no tick), ``leader_ages_ms`` and the loop samples
    ``loop_latency/exec/wake``; or None."""
    recs = recs or DirRecords(out)
    if recs.has(f"robot{rid}"):
        ctrl = recs.messages(f"/robot{rid}/control")
        est = recs.messages(f"/robot{rid}/estimate")
        ref = recs.messages(f"/robot{rid}/reference")
        K = max([m["k"] for _, m in ctrl] + [length - 1]) + 1
        r = {f: np.full(K, np.nan) for f in ROBOT_FIELDS}
        T_of = {}
        for ns, m in ctrl:
            k = m["k"]
            T_of[ns] = k
            r["t"][k] = m["t"]
            for f in ("tau_right", "tau_left", "s1", "s2", "v_ref", "w_ref", "v_est", "w_est"):
                r[f][k] = _nan(m[f])
            r["leader_age"][k] = _nan(m["leader_age_ms"]) / 1e3
            r["done"][k] = 1.0 if m["done"] else 0.0
        for src, names in ((est, ("x_est", "y_est", "theta_est")),
                           (ref, ("x_ref", "y_ref", "theta_ref"))):
            for ns, m in src:
                k = T_of.get(ns)
                if k is None:              # its control message was lost with the process
                    continue
                for f, v in zip(names, records.pose_of(m)):
                    r[f][k] = v
        ages = r["leader_age"] * 1e3
        r["leader_ages_ms"] = ages[np.isfinite(ages)]
        loop = {"latency": [], "exec": [], "wake": []}
        for _, m in recs.messages(f"/robot{rid}/loop"):
            for f in loop:
                loop[f].extend(m[f])
        r.update({f"loop_{f}": np.asarray(v, float) for f, v in loop.items()})
        r["source"] = "mcap"
        return r
    f = Path(out) / f"robot{rid}.npz"
    if f.exists():
        d = np.load(f)
        r = {k: d[k] for k in d.files}
        for k in ROBOT_FIELDS:
            if k in r and len(r[k]) < length:
                r[k] = np.concatenate([r[k], np.full(length - len(r[k]), np.nan)])
        r["source"] = "npz"
        return r
    return None


def truth_record(out: Path, ids: list[int]) -> dict | None:
    """The launcher's 10 Hz truth samples: {"t": (M,), "state": (M, N, 5)}, or None."""
    tf = Path(out) / TRUTH_FILE
    if not tf.exists():
        return None
    d = np.load(tf)
    if [int(i) for i in d["ids"]] != ids:
        return None
    return {"t": np.asarray(d["t"], float), "state": np.asarray(d["state"], float)}


def has_plant(out: Path) -> bool:
    out = Path(out)
    return bool(records.segments(out, "plant")) or (out / "plant.npz").exists()


def has_robot(out: Path, rid: int) -> bool:
    out = Path(out)
    return bool(records.segments(out, f"robot{rid}")) or (out / f"robot{rid}.npz").exists()


# --- run.mcap ----------------------------------------------------------------------------------
def _writer(path: Path):
    from mcap.writer import CompressionType, Writer
    f = open(path, "wb")
    w = Writer(f, compression=CompressionType.ZSTD, chunk_size=1 << 20)
    w.start(records.PROFILE, "formation")
    return f, w


class _Out:
    """run.mcap being written: channels made on first use, schemas from protocol.records."""

    def __init__(self, path: Path):
        self.path = path
        self.f, self.w = _writer(path)
        self.schema_ids: dict[str, int] = {}
        self.channel_ids: dict[str, int] = {}

    def channel(self, topic: str) -> int:
        cid = self.channel_ids.get(topic)
        if cid is None:
            schema = records.schema_of(topic)
            sid = self.schema_ids.get(schema)
            if sid is None:
                sid = self.schema_ids[schema] = self.w.register_schema(
                    schema, "jsonschema", json.dumps(records.SCHEMAS[schema]).encode())
            cid = self.channel_ids[topic] = self.w.register_channel(topic, "json", sid)
        return cid

    def write_all(self, msgs) -> None:
        """``msgs``: (ns, topic, data), any order (written by log time)."""
        msgs = sorted(msgs, key=lambda m: m[0])
        seq = 0
        for ns, topic, data in msgs:
            seq += 1
            self.w.add_message(self.channel(topic), ns, data, ns, seq)

    def close(self, metadata: dict[str, str]) -> Path:
        self.w.add_metadata("formation", metadata)
        self.w.finish()
        self.f.close()
        return self.path


def _event_msgs(events=(), faults=()):
    out = []
    for e in events:
        ns = records.log_time(e["t"]) if e.get("t") is not None else 0
        out.append((ns, "/faults", records.json_msg(
            {"t": e.get("t"), "what": e.get("what", ""), "process": e.get("process", ""),
             "pid": e.get("pid")})))
    for f in faults:
        t = f.get("applied_at")
        if t is None:
            continue
        out.append((records.log_time(t), "/faults", records.json_msg(
            {"t": t, "what": f"injected {f['kind']} ({f['target']}, at {f['at']:g} s)",
             "process": f["target"].replace(" ", ""), "pid": f.get("pid")})))
    return out


_CAN_LINE = re.compile(r"\((\d+\.\d+)\)\s+(\S+)\s+([0-9A-Fa-f]+)#([0-9A-Fa-f]*)")


def _can_clock(out: Path) -> tuple[float, float, float] | None:
    """(wall time of the shared clock's zero, speed, the plant's start t0 on that clock) of a
    launch directory: scenario t = (wall - wall0) * speed - t0.  From processes.json (its
    ``wall_epoch``; a directory without it: its monotonic epoch moved to the wall clock by
    the two clocks' offset now, exact on the same boot if the clock was not stepped) and
    the plant's checkpoint (or timing) file."""
    try:
        info = json.loads((out / "processes.json").read_text())
        wall0 = info.get("wall_epoch")
        if wall0 is None:
            wall0 = float(info["epoch"]) + (time.time() - time.monotonic())
        speed = float(info["speed"])
    except (OSError, ValueError, KeyError, TypeError):
        return None
    for name in ("plant-checkpoint.json", "timing-plant.json"):
        try:
            t0 = json.loads((out / name).read_text()).get("t0")
        except (OSError, ValueError):
            continue
        if t0 is not None:
            return float(wall0), speed, float(t0)
    return None                          # the plant never started: no scenario clock


def can_msgs(out: Path, scn) -> list[tuple[int, str, bytes]]:
    """``/can/robot<N>``: every frame of the launcher's candump logs (``can-robot<N>.log``) on
    the scenario clock, with its DBC message name, node and signals when it is one of the
    DBC's frames (the CRC of an E2E frame is not checked here: a bad one is shown as sent)."""
    import can

    clock = _can_clock(out)
    if clock is None:
        return []
    wall0, speed, t0 = clock
    msgs = []
    for r in scn.robots:
        path = out / f"can-robot{r.id}.log"
        if not path.is_file():
            continue
        topic = f"/can/robot{r.id}"
        with open(path) as f:
            for line in f:
                m = _CAN_LINE.match(line)
                if m is None:
                    continue
                ts, arb_hex = float(m.group(1)), m.group(3)
                frame = can.Message(arbitration_id=int(arb_hex, 16),
                                    data=bytes.fromhex(m.group(4)), is_extended_id=len(arb_hex) > 3)
                t = (ts - wall0) * speed - t0
                msgs.append((records.log_time(max(t, 0.0)), topic, records.can_frame_of(t, frame)))
    return msgs


def write_run_mcap(out: Path, scn, recs: DirRecords | None = None, events=(), faults=(),
                   can: bool = True) -> Path:
    """The launch's ``run.mcap``: every process's streamed messages (all segments) in log-time
    order, ``/faults`` from the launcher's events and fault entries, and (``can``)
    ``/can/robot<N>`` from the launcher's candump logs: about 20 us a frame, 3 s for
    paper-static, so a launch with ``--no-figures`` leaves them to ``formation report``."""
    out = Path(out)
    recs = recs or DirRecords(out)
    o = _Out(out / (RUN_FILE + ".tmp"))
    o.channel("/faults")
    msgs = [(ns, topic, data) for topic, lst in recs.topics.items() for ns, data in lst]
    msgs += _event_msgs(events, faults)
    if can:
        msgs += can_msgs(out, scn)
    o.write_all(msgs)
    o.close({"scenario": scn.name, "source": "formation launch",
             "segments": ",".join(p.name for segs in recs.files.values() for p in segs)})
    final = out / RUN_FILE
    o.path.replace(final)
    return final


SCENE_EVERY = 10          # control ticks between /scene messages (10 Hz at 100 Hz)


def write_sim_mcap(out: Path, scn, cols: dict, halted: dict | None = None) -> Path:
    """``formation simulate``'s ``run.mcap`` from its result (the same channels as a launch;
    the simulator's robots know their true state, so estimate = pose)."""
    from .metrics import formation_errors
    from .report import grid_from_rows
    from .scene import scene_msg
    out = Path(out)
    ids = [r.id for r in scn.robots]
    g = grid_from_rows(cols, ids)
    t = g.t
    ferr = formation_errors(scn, g)
    X, Y, TH, V, W = (np.asarray(g[c], float) for c in ("x", "y", "theta", "v", "w"))
    XR, YR, THR = (np.asarray(g[c], float) for c in ("x_ref", "y_ref", "theta_ref"))
    TR, TL, S1, S2 = (np.asarray(g[c], float) for c in ("tau_right", "tau_left", "s1", "s2"))
    o = _Out(out / (RUN_FILE + ".tmp"))
    o.channel("/faults")                 # the channel set of a launch (none injected here)
    msgs = []
    halted = halted or {}
    for k in range(len(t)):
        ns = records.log_time(t[k])
        poses = []
        for i, rid in enumerate(ids):
            x, y, th = X[k, i], Y[k, i], TH[k, i]
            poses.append((rid, x, y, th))
            pm = records.pose_msg(ns, x, y, th)
            msgs.append((ns, f"/robot{rid}/pose", pm))
            msgs.append((ns, f"/robot{rid}/estimate", pm))
            msgs.append((ns, f"/robot{rid}/reference", records.pose_msg(ns, XR[k, i], YR[k, i], THR[k, i])))
            fe = ferr[rid][k] if rid in ferr else math.nan
            msgs.append((ns, f"/robot{rid}/control", records.control_msg(
                k, t[k], TR[k, i], TL[k, i], S1[k, i], S2[k, i], math.nan, math.nan, V[k, i],
                W[k, i], fe, math.hypot(XR[k, i] - x, YR[k, i] - y), math.nan,
                "halted" if rid in halted else "run", False)))
        msgs.append((ns, "/tf", records.tf_msg(ns, poses)))
        msgs.append((ns, "/plant/state", records.plant_state_msg(
            k, ids, [[X[k, i], Y[k, i], TH[k, i], V[k, i], W[k, i]] for i in range(len(ids))],
            [[TR[k, i], TL[k, i]] for i in range(len(ids))])))
        if k % SCENE_EVERY == 0:
            msgs.append((ns, "/scene", scene_msg(scn, float(t[k]), {p[0]: p[1:] for p in poses})))
    end = records.log_time(t[-1]) if len(t) else 0
    msgs.append((0, "/status", records.json_msg({"process": "simulate", "t": 0.0, "mode": "run",
                                                 "reason": "", "overruns": None, "counters": {}})))
    msgs.append((end, "/status", records.json_msg({"process": "simulate", "t": float(t[-1]) if len(t) else 0.0,
                                                   "mode": "done", "reason": "", "overruns": None,
                                                   "counters": {}})))
    o.write_all(msgs)
    o.close({"scenario": scn.name, "source": "formation simulate"})
    final = out / RUN_FILE
    o.path.replace(final)
    return final
