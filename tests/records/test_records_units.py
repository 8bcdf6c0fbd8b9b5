"""The record stream (protocol.records) and formation simulate's run.mcap, in one process."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from fault_helpers import scenario
from mcap_helpers import channels, expected_schemas, summary
from protocol import records

ROOT = Path(__file__).resolve().parents[2]


def test_a_stream_cut_anywhere_reads_back_to_its_last_whole_record(tmp_path):
    w = records.open_segment(tmp_path, "robot7", records.robot_topics(7))
    for k in range(300):
        ns = records.log_time(k / 100)
        w.write("/robot7/estimate", ns, records.pose_msg(ns, k * 0.01, 2.0, 0.5))
        w.write("/robot7/control", ns, records.control_msg(
            k, k / 100, 1.0, -1.0, 0.1, 0.2, float("nan"), 0.0, 0.3, 0.0, 0.05, 0.01, 1.5, "run", False))
    w.flush()                                        # what a kill leaves: no summary, no footer
    data = (tmp_path / "robot7.mcap").read_bytes()
    whole = list(records.read(tmp_path / "robot7.mcap"))
    assert len(whole) == 600
    msg = json.loads(whole[1][3])
    assert msg["v_ref"] is None and msg["tau_left"] == -1.0 and msg["mode"] == "run"
    for cut in (len(data) - 1, len(data) // 2 + 3, len(data) // 3):
        p = tmp_path / "cut.mcap"
        p.write_bytes(data[:cut])
        got = list(records.read(p))
        assert 0 < len(got) < 600 and got == whole[:len(got)]
        s = summary(p, stream=True)                  # and so does the mcap package's reader
        assert s["/robot7/estimate"]["n"] == (len(got) + 1) // 2
    # a second process of the same robot (a restart) writes the next segment
    w2 = records.open_segment(tmp_path, "robot7", records.robot_topics(7))
    w2.close()
    w.close()
    assert [p.name for p in records.segments(tmp_path, "robot7")] == ["robot7.mcap", "robot7.1.mcap"]
    x, y, th = records.pose_of(json.loads(whole[0][3]))
    assert abs(th - 0.5) < 1e-9 and y == 2.0


def test_simulate_writes_run_mcap_with_the_channels_and_a_pose_per_tick(tmp_path):
    scn = scenario(tmp_path, duration=6.0, name="sim6")
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "formation.cli", "simulate", str(scn), "--out", str(out),
                        "--no-figures", "--quiet"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    m = json.loads((out / "metrics.json").read_text())
    ticks = int(round(m["sim_time"] * 100)) + 1
    ch = channels(out / "run.mcap")
    assert ch == expected_schemas([1, 2, 3]), ch
    s = summary(out / "run.mcap")
    for rid in (1, 2, 3):
        for name in ("pose", "estimate", "reference", "control"):
            d = s[f"/robot{rid}/{name}"]
            assert d["n"] == ticks and d["encoding"] == "json", (name, d["n"], ticks)
            assert d["first"] == 0.0 and abs(d["last"] - m["sim_time"]) < 1e-6
    assert s["/tf"]["n"] == ticks and len(s["/tf"]["msgs"][0]["transforms"]) == 3
    assert 0.9 * ticks / 10 <= s["/scene"]["n"] <= ticks / 10 + 1
    ents = {e["id"]: e for e in s["/scene"]["msgs"][0]["entities"]}
    assert {"obstacles", "robot1", "robot2", "robot3", "goal", "slots"} <= set(ents)
    assert len(ents["obstacles"]["cylinders"]) == 3 and len(ents["slots"]["spheres"]) == 2
    # the poses are the trajectory's
    traj = np.genfromtxt(out / "trajectory.csv", delimiter=",", names=True)
    last = traj[traj["robot"] == 2][-1]
    x, y, _ = records.pose_of(s["/robot2/pose"]["msgs"][-1])
    assert abs(x - last["x"]) < 1e-6 and abs(y - last["y"]) < 1e-6
    fe = [c["formation_error"] for c in s["/robot2/control"]["msgs"]]
    assert abs(np.sqrt(np.mean(np.square(fe))) - m["robots"]["2"]["formation_error_rms"]) < 1e-6


def test_tail_reads_a_growing_stream_in_whole_records(tmp_path):
    """The live view's reader: byte by byte the same messages as the finished file's."""
    src = tmp_path / "robot1.mcap"
    w = records.StreamWriter(src, records.robot_topics(1))
    for k in range(30):
        ns = k * 10_000_000
        w.write("/robot1/estimate" if k % 2 else "/robot1/reference", ns,
                records.pose_msg(ns, 0.1 * k, -0.2 * k, 0.01 * k))
    w.close()
    data = src.read_bytes()
    grow = tmp_path / "grow.mcap"
    tail = records.Tail(grow)
    got = []
    for end in list(range(0, len(data), 37)) + [len(data)]:    # cuts inside records, too
        grow.write_bytes(data[:end])
        got += tail.poll()
    want = [(topic, ns, d) for topic, _, ns, d in records.read(src)]
    assert got == want and len(got) == 30
