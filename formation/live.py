"""The live view: the run's channels over Foxglove's WebSocket protocol, on 127.0.0.1 only.

``formation launch ... --foxglove [PORT]`` (default 8765; 0 = a free port) starts a
Foxglove WebSocket server (package ``foxglove-sdk``) in the launcher before any process
starts, prints one line ``formation launch: live view: ws://127.0.0.1:PORT (Foxglove:
Open connection > Foxglove WebSocket)`` and serves, from what the launcher receives
anyway (nothing is added to the robots' loops):

=========================  =========================  =====================================
``/robot<N>/pose``         foxglove.PoseInFrame       true pose, the plant's truth (10 Hz)
``/tf``                    foxglove.FrameTransforms   world -> robot<N> (10 Hz)
``/scene``                 foxglove.SceneUpdate       obstacles, bodies, goal, slots (10 Hz)
``/robot<N>/control``      formation.Control          10 Hz: wheel torques (the last
                                                      Set_Input_Torque frames the launcher's
                                                      CAN listener saw, wheel side), the
                                                      formation error (from the truth, as
                                                      formation.metrics), mode; the rest null
``/status``                formation.Status           the robots' status samples (Zenoh)
``/faults``                formation.Fault            the launcher's own events (faults
                                                      applied, exits, liveliness)
``/can/robot<N>``          formation.CanFrame         every frame the launcher's CAN
                                                      listener sees, DBC-decoded
``/robot<N>/estimate``     foxglove.PoseInFrame       10 Hz, ``/robot<N>/reference`` too,
``/robot<N>/loop``         formation.LoopTiming       ``/robot<N>/loop`` and ``/plant/state``
``/plant/state``           formation.PlantState       (every batch): read from the streams
                                                      the processes write anyway
                                                      (``robot<N>.mcap``, ``plant.mcap``) as
                                                      they grow, so up to their flush period
                                                      (protocol.records.FLUSH_EVERY) late
=========================  =========================  =====================================

Same topics, schemas and message builders as the MCAP records (protocol.records,
formation.scene), log times on the scenario clock, so ``docs/foxglove-layout.json``
applies live and to ``run.mcap`` opened afterwards.

``formation simulate ... --foxglove [PORT] [--speed X]`` runs the simulation as before,
then plays its ``run.mcap`` back over the same server paced on the wall clock (``--speed``
1 = real time), every channel of the file, until the end (or Ctrl-C).

Bad input (a port out of 0..65535, a port in use) is a one-line UsageError (exit 2),
raised before any process starts.
"""
from __future__ import annotations

import json
import math
import re
import struct
import sys
import threading
import time
from pathlib import Path

from protocol import records

HOST = "127.0.0.1"               # loopback only: never 0.0.0.0
_ROBOT_CHANNEL = re.compile(r"robot(\d+)$")      # the CAN channel's robot (f<pid>-robot<N>)
DEFAULT_PORT = 8765
TOPICS_OF_LAUNCH = ("pose", "control", "estimate", "reference", "loop")
FOLLOWED = ("estimate", "reference", "loop")   # from the robots' streams; plus /plant/state
FOLLOW_EVERY = 0.25          # wall s between reads of the growing streams
DECIMATE = 10                # per-tick topics of the streams: every 10th (10 Hz at 100 Hz)


def add_argument(p) -> None:
    p.add_argument("--foxglove", nargs="?", type=int, const=DEFAULT_PORT, default=None,
                   metavar="PORT",
                   help=f"serve a live view over Foxglove's WebSocket protocol on {HOST}:PORT "
                   f"(default {DEFAULT_PORT}; 0 = a free port, printed); docs/foxglove-layout.json")


def check_port(port: int) -> int:
    from protocol.errors import UsageError
    if not 0 <= port <= 65535:
        raise UsageError(f"--foxglove {port}: a port is 0..65535 (0 = pick a free one)")
    return port


def launch_topics(scn) -> dict[str, str]:
    topics = {}
    for r in scn.robots:
        for topic, schema in records.robot_topics(r.id).items():
            if topic.rsplit("/", 1)[1] in TOPICS_OF_LAUNCH:
                topics[topic] = schema
    for topic in ("/tf", "/scene", "/status", "/plant/state", "/faults"):
        topics[topic] = records.GLOBAL_TOPICS[topic]
    for r in scn.robots:
        topics[f"/can/robot{r.id}"] = records.schema_of(f"/can/robot{r.id}")
    return topics


def simulate_topics(scn) -> dict[str, str]:
    """The channels of simulate's run.mcap (formation.run_records.write_sim_mcap)."""
    topics = {t: sch for r in scn.robots for t, sch in records.robot_topics(r.id).items()
              if not t.endswith("/loop")}
    topics.update(records.GLOBAL_TOPICS)
    return topics


def start_simulate_view(scn, port: int) -> "Server":
    server = Server(simulate_topics(scn), port, name=f"formation simulate {scn.name}")
    print(f"formation simulate: live view: {server.url} (Foxglove: Open connection > Foxglove "
          "WebSocket; layout docs/foxglove-layout.json); the run plays once it is computed",
          file=sys.stderr, flush=True)
    return server


class Server:
    """A Foxglove WebSocket server on HOST with one JSON channel per topic (schemas from
    protocol.records).  ``log(topic, ns, data)`` is thread-safe (the SDK's)."""

    def __init__(self, topics: dict[str, str], port: int, name: str = "formation"):
        from protocol.errors import UsageError
        check_port(port)
        try:
            import foxglove
        except ImportError:
            raise UsageError("--foxglove needs the package foxglove-sdk (pip install "
                             "foxglove-sdk)") from None
        self.ctx = foxglove.Context()      # our own: nothing else logs to these channels
        self.channels = {}
        schemas = {}
        for topic, schema in topics.items():
            if schema not in schemas:
                schemas[schema] = foxglove.Schema(name=schema, encoding="jsonschema",
                                                  data=json.dumps(records.SCHEMAS[schema]).encode())
            self.channels[topic] = foxglove.Channel(topic, schema=schemas[schema],
                                                    message_encoding="json", context=self.ctx)
        try:
            self.server = foxglove.start_server(name=name, host=HOST, port=port, context=self.ctx)
        except (RuntimeError, OSError, OverflowError) as e:
            why = str(e).split(": ", 1)[-1] if "bind" in str(e) else str(e)
            raise UsageError(f"--foxglove {port}: cannot serve on {HOST}:{port} ({why})") from None
        self.port = int(self.server.port)
        self.url = f"ws://{HOST}:{self.port}"
        self.closed = False

    def log(self, topic: str, ns: int, data: bytes) -> None:
        ch = self.channels.get(topic)
        if ch is not None and not self.closed:
            ch.log(data, log_time=ns)

    def stop(self) -> None:
        if self.closed:
            return
        self.closed = True
        try:
            self.server.stop()
        except Exception:
            pass


class LaunchView:
    """The launcher's live view: fed from its Zenoh callbacks (truth, status) and its CAN
    listener (torque frames).  A callback that fails disables the view with one line (it
    must never disturb the run)."""

    def __init__(self, scn, port: int, out: Path | None = None, speed: float = 1.0):
        self.scn = scn
        self.speed = float(speed)
        self._truth_at: tuple[float, float] | None = None     # (scenario t, wall time) last
        self.server = Server(launch_topics(scn), port, name=f"formation launch {scn.name}")
        self.url = self.server.url
        self.rate = float(scn.control["rate_hz"])
        self.tau: dict[int, tuple[float, float]] = {}           # robot -> (right, left) wheel
        self.modes: dict[int, str] = {}
        self.t0: float | None = None                             # clock time of t = 0
        self.d = float(scn.robot.get("castor_offset", 0.0))
        self.followers = [(s.id, s.leader, float(s.separation), float(s.bearing))
                          for s in scn.robots if s.role == "follower"]
        self.failed = False
        self._lock = threading.Lock()
        from protocol import can_codec as cc
        self._torque_cmd = 0x0E            # Set_Input_Torque (arbitration id = node << 5 | cmd)
        self._node_role = cc.node_role
        self._sign = cc.WHEEL_SIGN
        self._tau_raw: dict[int, list[float]] = {}
        self._stop = threading.Event()
        self._follower = None
        if out is not None:
            self._follower = threading.Thread(target=self._follow, args=(Path(out),),
                                              name="live-follow", daemon=True)
            self._follower.start()

    def _follow(self, out: Path) -> None:
        """Forward what the processes' streams add (robot<N>*.mcap, plant*.mcap; a restarted
        process's next segment is picked up as it appears) until stop()."""
        tails: dict[Path, records.Tail] = {}
        count: dict[str, int] = {}
        while not self._stop.wait(FOLLOW_EVERY):
            try:
                for p in sorted(out.glob("*.mcap")):
                    if p.name != "run.mcap" and p not in tails:
                        tails[p] = records.Tail(p)
                for tail in tails.values():
                    for topic, ns, data in tail.poll():
                        if topic.rsplit("/", 1)[-1] not in FOLLOWED and topic != "/plant/state":
                            continue
                        if not topic.endswith("/loop"):           # per tick: decimated
                            k = count[topic] = count.get(topic, -1) + 1
                            if k % DECIMATE:
                                continue
                        self.server.log(topic, ns, data)
            except Exception as e:
                self._fail("streams", e)
                return

    def _fail(self, what: str, e: Exception) -> None:
        if not self.failed:
            self.failed = True
            print(f"formation launch: live view stopped ({what}: {e})", file=sys.stderr)

    def on_truth(self, tr) -> None:
        """A Truth sample (protocol.messages.Truth): poses, tf, scene, control (10 Hz)."""
        if self.failed:
            return
        try:
            if tr.t > 0:
                self.t0 = tr.stamp - tr.t
                self._truth_at = (tr.t, time.time())
            from .scene import scene_msg
            ns = records.log_time(tr.t)
            log = self.server.log
            poses = {}
            for rid, s in zip(tr.robot_ids, tr.states):
                poses[rid] = s
                log(f"/robot{rid}/pose", ns, records.pose_msg(ns, s[0], s[1], s[2]))
            log("/tf", ns, records.tf_msg(ns, [(rid, s[0], s[1], s[2]) for rid, s in poses.items()]))
            log("/scene", ns, scene_msg(self.scn, tr.t, poses))
            ferr = {}
            for fid, lid, sep, psi in self.followers:
                f, ld = poses.get(fid), poses.get(lid)
                if f is not None and ld is not None:
                    sx = ld[0] - self.d * math.cos(ld[2]) + sep * math.cos(psi + ld[2])
                    sy = ld[1] - self.d * math.sin(ld[2]) + sep * math.sin(psi + ld[2])
                    ferr[fid] = math.hypot(f[0] - sx, f[1] - sy)
            k = int(round(tr.t * self.rate))
            nan = math.nan
            for rid, s in poses.items():
                tr_, tl = self.tau.get(rid, (nan, nan))
                log(f"/robot{rid}/control", ns, records.control_msg(
                    k, tr.t, tr_, tl, nan, nan, nan, nan, s[3], s[4], ferr.get(rid, nan), nan,
                    nan, self.modes.get(rid, "starting"), self.modes.get(rid) == "done"))
        except Exception as e:
            self._fail("truth", e)

    def on_status(self, st) -> None:
        """A robot's Status sample (protocol.messages.Status)."""
        if self.failed:
            return
        try:
            self.modes[st.robot_id] = st.mode
            t = 0.0 if self.t0 is None else max(0.0, st.stamp - self.t0)
            self.server.log("/status", records.log_time(t), records.json_msg(
                {"process": f"robot{st.robot_id}", "t": t, "mode": st.mode, "reason": st.reason,
                 "overruns": st.stats.overruns, "counters": dict(st.counters)}))
        except Exception as e:
            self._fail("status", e)

    def on_event(self, ev: dict) -> None:
        """A launcher event (formation.launch.supervisor): a fault applied, an exit, ..."""
        if self.failed:
            return
        try:
            t = ev.get("t")
            self.server.log("/faults", records.log_time(max(0.0, t)) if t is not None else 0,
                            records.json_msg({"t": t, "what": ev.get("what", ""),
                                              "process": ev.get("process", ""),
                                              "pid": ev.get("pid")}))
        except Exception as e:
            self._fail("event", e)

    def on_can(self, msg) -> None:
        """A CAN frame the launcher's passive listener saw: /can/robot<N>, and the last
        wheel torques for /robot<N>/control."""
        self._log_can(msg)
        aid = msg.arbitration_id
        if aid & 0x1F != self._torque_cmd or len(msg.data) != 4:
            return
        try:
            rid, side = self._node_role(aid >> 5)
        except Exception:
            return
        tau = self._sign[side] * struct.unpack("<f", bytes(msg.data))[0]   # axis -> wheel
        raw = self._tau_raw.setdefault(rid, [math.nan, math.nan])
        raw[0 if side == "right" else 1] = tau
        self.tau[rid] = (raw[0], raw[1])

    def _log_can(self, msg) -> None:
        at = self._truth_at
        if self.failed or at is None:           # no scenario clock before the plant's truth
            return
        try:
            m = _ROBOT_CHANNEL.search(str(msg.channel or ""))
            if m is None:
                return
            # the frame's wall stamp onto the scenario clock through the last truth sample
            t = at[0] + (float(msg.timestamp) - at[1]) * self.speed
            self.server.log(f"/can/robot{m.group(1)}", records.log_time(max(0.0, t)),
                            records.can_frame_of(t, msg))
        except Exception as e:
            self._fail("can", e)

    def stop(self) -> None:
        self._stop.set()
        if self._follower is not None:
            self._follower.join(timeout=2.0)
        self.server.stop()


def start_launch_view(scn, port: int, out: Path | None = None, speed: float = 1.0) -> LaunchView:
    view = LaunchView(scn, port, out, speed)
    print(f"formation launch: live view: {view.url} (Foxglove: Open connection > "
          "Foxglove WebSocket; layout docs/foxglove-layout.json)", file=sys.stderr, flush=True)
    return view


# --- simulate: play run.mcap back at wall-clock pace ------------------------------------------
def replay(path: Path, port: int, speed: float = 1.0, stop: threading.Event | None = None,
           prog: str = "formation simulate", server: Server | None = None) -> int:
    """Serve every channel of ``path`` (an MCAP file of protocol.records) and play its
    messages at their log times / ``speed`` on the wall clock.  Returns the count sent."""
    stop = stop or threading.Event()
    if server is None:
        from mcap.reader import make_reader
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
        topics = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        server = Server({t: s for t, s in topics.items() if s in records.SCHEMAS}, port,
                        name=f"{prog} {Path(path).parent.name}")
        print(f"{prog}: live view: {server.url} (Foxglove: Open connection > Foxglove "
              "WebSocket)", file=sys.stderr, flush=True)
    print(f"{prog}: playing {Path(path).name} at {speed:g}x on the live view (Ctrl-C ends it)",
          file=sys.stderr, flush=True)
    n = 0
    start = time.monotonic()
    try:
        for topic, _, ns, data in records.read(path):
            due = start + ns / records.NS / speed
            rest = due - time.monotonic()
            if rest > 0 and stop.wait(rest):
                break
            if stop.is_set():
                break
            server.log(topic, ns, data)
            n += 1
    finally:
        server.stop()
    return n
