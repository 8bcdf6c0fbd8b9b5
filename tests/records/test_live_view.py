"""`formation launch --foxglove [PORT]`: the live view over Foxglove's WebSocket protocol
(formation/live.py), served by the launcher on 127.0.0.1 from the plant's truth samples
and the robots' status.

The slow test launches a short paper-static variant with PORT 0, reads the ws:// URL from
the launcher's one line, connects a WebSocket client (tests/records/ws_client.py),
waits for the advertisement, subscribes to every channel and waits for a message on
``/scene`` and on each ``/robot<N>/pose`` -- events, bounded by timeouts, no sleeps.
Every process is ended by pid (procs fixture: the launcher and its processes.json).
"""
import json
import re
import socket
import subprocess
import time

import pytest

from fault_helpers import scenario
from stack_helpers import PY, ROOT, formation_cmd, pid_alive
from ws_client import FoxgloveClient

from protocol import records

URL = re.compile(r"ws://([0-9.]+):(\d+)")
IDS = (1, 2, 3)


@pytest.mark.slow
def test_launch_serves_scene_and_poses_over_foxglove_websocket(procs, tmp_path):
    # a short SIGSTOP of robot 3: the launcher's event on /faults
    scn = scenario(tmp_path, '[[process_faults]]\ntarget = "robot 3"\nkind = "stop"\n'
                   'at = 2.0\nduration = 0.3\n', duration=10.0, name="live")
    out = tmp_path / "run"
    procs.watch(out)
    p = procs.start(formation_cmd("launch", scn, "--out", out, "--no-figures", "--foxglove", "0"))
    line = p.wait_line(lambda l: URL.search(l) is not None, timeout=60)
    host, port = URL.search(line).groups()
    assert host == "127.0.0.1" and int(port) > 0, line
    c = FoxgloveClient(f"ws://{host}:{port}", timeout=30)
    try:
        assert c.subprotocol in ("foxglove.sdk.v1", "foxglove.websocket.v1"), c.subprotocol
        channels = {}
        deadline = time.monotonic() + 30
        want_topics = {"/scene", "/tf", "/status", "/plant/state", "/faults",
                       *(f"/can/robot{r}" for r in IDS),
                       *(f"/robot{r}/{name}" for r in IDS
                         for name in ("pose", "control", "estimate", "reference", "loop"))}
        while not want_topics <= set(channels):
            assert time.monotonic() < deadline, channels
            m = c.recv()
            if isinstance(m, dict) and m.get("op") == "advertise":
                for ch in m["channels"]:
                    channels[ch["topic"]] = ch
        for topic in want_topics:
            ch = channels[topic]
            assert ch["encoding"] == "json" and ch["schemaEncoding"] == "jsonschema", ch
            assert ch["schemaName"] == records.schema_of(topic), ch
            assert json.loads(ch["schema"]) == records.SCHEMAS[ch["schemaName"]]
        subs = {i: topic for i, topic in enumerate(sorted(channels), start=1)}
        c.send_json({"op": "subscribe", "subscriptions": [
            {"id": i, "channelId": channels[t]["id"]} for i, t in subs.items()]})
        got: dict[str, dict] = {}
        want = {"/scene", "/plant/state", "/faults", *(f"/can/robot{r}" for r in IDS),
                *(f"/robot{r}/{name}" for r in IDS
                                            for name in ("pose", "control", "estimate", "reference"))}
        deadline = time.monotonic() + 60      # the plant's truth comes after readiness
        while not want <= set(got):
            assert time.monotonic() < deadline, sorted(got)
            m = c.recv()
            if isinstance(m, tuple):
                sub, ns, data = m
                msg = json.loads(data)
                topic = subs[sub]
                if topic.endswith("/control"):
                    # torques from the launcher's CAN listener, formation error from truth
                    if msg["tau_right"] is None or msg["tau_left"] is None:
                        continue
                    if topic != "/robot1/control" and msg["formation_error"] is None:
                        continue
                if topic == "/faults" and "applied" not in msg["what"]:
                    continue                    # liveliness lost/back of the same fault
                got.setdefault(topic, msg)
        for r in IDS:
            x, y, th = records.pose_of(got[f"/robot{r}/pose"])
            assert all(map(lambda v: abs(v) < 1e3, (x, y, th)))
            # the robot's own estimate and reference, from its stream as it grows
            for name in ("estimate", "reference"):
                assert all(abs(v) < 1e3 for v in records.pose_of(got[f"/robot{r}/{name}"]))
        assert sorted(got["/plant/state"]["ids"]) == sorted(IDS)
        assert got["/faults"]["process"] == "robot3" and "stop" in got["/faults"]["what"], got["/faults"]
        for r in IDS:                           # a frame of the robot's own channel
            f = got[f"/can/robot{r}"]
            assert f["name"] == "" or f["node"] in (r, 2 * r, 2 * r + 1), f
        for r in IDS:
            print(f"robot{r}: control", got[f"/robot{r}/control"])
        ents = {e["id"] for e in got["/scene"]["entities"]}
        assert {"obstacles", *(f"robot{r}" for r in IDS)} <= ents, ents
    finally:
        c.close()
    rc = p.wait(timeout=10.0 + 120)
    assert rc in (0, 3), p.output()
    info = json.loads((out / "processes.json").read_text())
    assert [q for q in info["processes"] if pid_alive(q["pid"])] == []


def _cli(*args):
    return subprocess.run([PY, "-m", "formation.cli", *map(str, args)], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)


def test_foxglove_bad_port_is_one_line_and_exit_2(tmp_path):
    scn = scenario(tmp_path, duration=5.0, name="liveport")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        busy = s.getsockname()[1]
        for port, text in ((70000, "--foxglove"), (-1, "--foxglove"), (busy, str(busy))):
            out = tmp_path / f"o{port}"
            r = _cli("launch", scn, "--out", out, "--no-figures", "--foxglove", port)
            lines = r.stderr.strip().splitlines()
            assert r.returncode == 2 and len(lines) == 1 and text in lines[0], (port, r.stderr)
            assert "Traceback" not in r.stderr
            assert not (out / "processes.json").exists()     # nothing was started


def test_layout_is_json_and_names_only_recorded_channels():
    layout = json.loads((ROOT / "docs" / "foxglove-layout.json").read_text())
    cfg = layout["configById"]
    assert {k.split("!")[0] for k in cfg} >= {"3D", "Plot", "StateTransitions"}
    ids = set()

    def leaves(node):
        if isinstance(node, str):
            ids.add(node)
        else:
            leaves(node["first"])
            leaves(node["second"])
    leaves(layout["layout"])
    assert ids == set(cfg)
    paths = [p["value"] for c in cfg.values() for p in c.get("paths", [])]
    paths += [t for c in cfg.values() for t in c.get("topics", {})]
    paths += [c["topicPath"] for c in cfg.values() if "topicPath" in c]
    for path in paths:
        topic, _, field = path.partition(".")
        schema = records.SCHEMAS[records.schema_of(topic)]
        if field:
            assert field in schema["properties"], path
