"""Smoke test of ``python -m benchmarks --quick``: every section runs end to end (real
processes: loop-timing children, a Zenoh publisher, a 3-robot ``formation launch``) and
writes a complete results file.  The numbers of a quick run mean nothing; only that they
exist, are finite and consistent is checked."""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.slow
def test_benchmarks_quick(tmp_path):
    out = tmp_path / "results.json"
    runs = tmp_path / "runs"
    p = subprocess.run([sys.executable, "-m", "benchmarks", "--quick", "--out", str(out),
                        "--runs-dir", str(runs)], cwd=ROOT, capture_output=True, text=True, timeout=180)
    assert p.returncode == 0, p.stderr[-3000:]
    res = json.loads(out.read_text())
    assert {"meta", "codec_bus", "simulator", "loop", "pose_age", "scale", "summary"} <= set(res)

    for rate in ("100Hz", "500Hz"):
        r = res["loop"][rate]
        for kind in ("robot", "bare"):
            assert r[kind]["ticks"] > 0.5 * r[kind]["rate_hz"] * r[kind]["duration_s"], (rate, kind)
            assert 0.0 <= r[kind]["jitter_ms"]["p50"] <= r[kind]["jitter_ms"]["p99"] <= r[kind]["jitter_ms"]["max"]
        assert math.isfinite(r["ratio_p99"]) and r["ratio_p99"] > 0

    raw = res["pose_age"]["raw_zenoh_ms"]
    assert raw["received"] == raw["sent"] > 0 and 0 < raw["p50"] <= raw["p99"], raw
    stack = res["pose_age"]["stack_ms"]
    for k in ("pub_rx", "tick_rx", "use", "e2e"):
        assert stack[k]["n"] > 0 and 0 < stack[k]["p50"] <= stack[k]["p99"], k
    # the leader's tick comes before its put, so tick->receive can only be longer
    assert stack["tick_rx"]["p50"] >= stack["pub_rx"]["p50"]

    size = res["scale"]["sizes"][0]
    assert size["robots"] == 3 and size["exit"] == 0 and size["min_ticks"] > 0, size
    assert size["cpu_per_robot_mean"] is not None and 0 < size["cpu_per_robot_mean"] < 2, size
    procs = json.loads((runs / "n3" / "processes.json").read_text())["processes"]
    assert len(procs) == 4 and not [q["pid"] for q in procs if _alive(q["pid"])]

    for n, r in res["simulator"]["sizes"].items():
        assert r["robots"] == int(n) and r["real_time_factor"] > 0 and r["plant_only_rtf"] > 0
    cb = res["codec_bus"]
    assert cb["codec_us"]["Set_Input_Torque"]["sum_us"] > 0 and cb["fallback_bus"]["loss_free_fps"] > 0
    assert 0 < cb["bus_load_one_robot"]["1000k"] < cb["bus_load_one_robot"]["500k"] < 1

    figures = [row["figure"] for row in res["summary"]]
    assert any(f.startswith("loop 100Hz") for f in figures) and any("simulate 3" in f for f in figures)
    assert "| figure" in p.stdout
