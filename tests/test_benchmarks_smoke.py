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


@pytest.mark.slow
def test_floor_process_pulls_poses_and_reports_cpu_by_thread():
    """benchmarks.floor (issue 14, point 5) as benchmarks.scale runs it: a Zenoh peer on
    127.0.0.1 (here the test's session) puts robot 2's leader pose at 100 Hz and a
    neighbour's pose on a near cell around robot 2; the floor copying robot 2's
    subscriptions must tick, pull both, send and receive its UDP datagram every tick and
    report its CPU by thread."""
    import threading
    import time

    from formation.core.neighbourhood import Neighbourhood
    from formation.scenario import load
    from protocol import keys
    from protocol.messages import Pose
    from protocol.zenoh_config import free_tcp_port, open_session, peer_config

    scenario = ROOT / "scenarios" / "paper-static.toml"
    scn = load(scenario)
    x2, y2 = scn.robot_by_id(2).start[:2]
    cell = Neighbourhood.for_scenario(scn).cell_of(x2, y2)
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    team = "floorsmoke"
    session = open_session(peer_config(listen=[ep]))
    epoch = time.monotonic()
    duration = 1.5
    p = subprocess.Popen([sys.executable, "-m", "benchmarks.floor", "--connect", ep, "--team", team,
                          "--scenario", str(scenario), "--as-robot", "2", "--epoch", repr(epoch),
                          "--duration", repr(duration)],
                         cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    done = threading.Event()

    def publish():
        lead = session.declare_publisher(keys.pose_key(team, 1))
        near = keys.near_key(team, 3, *cell)
        k = 0
        while not done.is_set():
            k += 1
            t = time.monotonic() - epoch
            lead.put(Pose(1, k, t, 5.0, 5.0, 0.0, 0.3, 0.0, "run").encode())
            if k % 20 == 0:
                session.put(near, Pose(3, k, t, x2 + 0.5, y2, 0.0, 0.3, 0.0, "run").encode())
            time.sleep(0.01)
    th = threading.Thread(target=publish, daemon=True)
    th.start()
    try:
        out, err = p.communicate(timeout=60)
    finally:
        done.set()
        th.join(timeout=5)
        session.close()
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, err[-3000:]
    r = json.loads(out.strip().splitlines()[-1])
    assert r["kind"] == "floor" and r["full_rate_ids"] == [1] and r["near_cells"] >= 1
    assert r["ticks"] >= 0.5 * r["rate_hz"] * duration, r
    assert r["udp_rx"] >= 0.9 * r["ticks"], r                # one datagram back per tick
    assert r["rx_full"] > 0.3 * r["ticks"] and r["rx_near"] > 0 and r["decode_errors"] == 0, r
    assert r["rx_per_s"] is not None and 30 < r["rx_per_s"] < 300, r
    age = r["leader_age_at_pull_ms"]
    assert age["n"] == r["rx_full"] and 0 < age["p50"] <= age["p99"] <= age["max"], age
    threads = r["cpu_by_thread_s"]
    assert threads.get("main", 0) > 0 and any(t in threads for t in ("rx", "tx", "net", "acc")), threads
    assert r["cpu_loop"] is not None and 0 < r["cpu_loop"] < 1, r


def test_scale_names_a_bad_scenario_or_sizes_in_one_line(capsys, tmp_path):
    from benchmarks import scale
    bad = tmp_path / "bad.toml"
    bad.write_text("[scenario]\nname = 3\n")
    for argv in (["--scenario", str(tmp_path / "missing.toml")], ["--scenario", str(bad)],
                 ["--sizes", "3,x"]):
        with pytest.raises(SystemExit) as e:
            scale.main(argv)
        err = capsys.readouterr().err.strip().splitlines()
        assert e.value.code == 2 and err[-1].startswith("python -m benchmarks.scale: error: --")
        assert "Traceback" not in "\n".join(err)


def _patched(env_skip: str | None) -> list[str]:
    """The names of the tick parts a process started like a tick_parts launch has."""
    import os
    env = {k: v for k, v in os.environ.items() if k not in ("FORMATION_TICK_SKIP", "PYTHONPATH")}
    env["PYTHONPATH"] = str(ROOT / "benchmarks" / "tick_skip")
    if env_skip is not None:
        env["FORMATION_TICK_SKIP"] = env_skip
    code = ("import agents.control as c, agents.recorder as r; "
            "print(c.Control.step.__name__, r.Recorder.row.__name__, r.Recorder.stream_tick.__name__)")
    return subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, check=True,
                          capture_output=True, text=True).stdout.split()


def test_tick_parts_leave_out_only_what_they_name_and_nothing_without_the_variable():
    assert _patched(None) == ["step", "row", "stream_tick"]
    assert _patched("") == ["step", "row", "stream_tick"]
    assert _patched("core") == ["_sparse_step", "row", "stream_tick"]
    assert _patched("records") == ["step", "_nothing", "_nothing"]
    assert _patched("core,records") == ["_sparse_step", "_nothing", "_nothing"]


def test_the_sparse_core_steps_every_core_every_th_tick_and_repeats_its_output():
    import importlib.util
    spec = importlib.util.spec_from_file_location(
        "tick_skip_site", ROOT / "benchmarks" / "tick_skip" / "sitecustomize.py")
    calls = []

    class Fake:
        def step(self, t, *rest):
            calls.append(t)
            return ("out", t)

    import os
    from agents import control
    saved, os.environ["FORMATION_TICK_SKIP"] = os.environ.get("FORMATION_TICK_SKIP"), "core"
    real = control.Control.step
    try:
        control.Control.step = Fake.step          # what the hook wraps
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        wrapped = control.Control.step
        c = Fake()
        outs = [wrapped(c, k, None, None, None, None, None) for k in range(2 * mod.CORE_EVERY + 1)]
    finally:
        control.Control.step = real
        if saved is None:
            os.environ.pop("FORMATION_TICK_SKIP", None)
        else:
            os.environ["FORMATION_TICK_SKIP"] = saved
    every = mod.CORE_EVERY
    assert calls == [0, every, 2 * every]
    assert outs[every - 1] == ("out", 0) and outs[every] == ("out", every)


def test_tick_parts_names_a_bad_variant_in_one_line(capsys):
    from benchmarks import tick_parts
    assert tick_parts.main(["--variants", "full,nope"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nope" in err[0] and "Traceback" not in err[0]


def test_sim_speed_split_times_the_core_apart_and_puts_agent_step_back():
    from benchmarks import sim_speed
    from formation.core.agent import Agent
    from formation.generate import v_formation
    step = Agent.step
    r = sim_speed.measure(v_formation(3, duration=2.0), 2.0, split=True)
    assert Agent.step is step
    assert 0 < r["core_us_per_robot_tick"] < r["us_per_robot_tick"]
    assert math.isclose(r["core_us_per_robot_tick"] + r["rest_us_per_robot_tick"],
                        r["us_per_robot_tick"], rel_tol=1e-9)
    assert math.isclose(r["rest_over_plant"] * r["plant_us_per_robot_tick"],
                        r["rest_us_per_robot_tick"], rel_tol=1e-9)
    with pytest.raises(SystemExit) as e:
        sim_speed.main(["--sizes", "3,x"])
    assert e.value.code == 2


def test_worlds_diff_counts_changed_worlds_and_outcomes(tmp_path, capsys):
    from benchmarks import worlds_diff

    def world(name, cause=None, ttg=10.0, med=0.01):
        return {"world": name, "family": name.split("-")[0], "cause": cause, "sim_time": 20.0,
                "time_to_goal": ttg, "final_distance_to_goal": 0.1, "commanded_median": [med],
                "commanded_max": [0.1], "nominal_max": [0.2]}
    before = [world("team-1"), world("team-2", "stalled", None), world("clutter-3")]
    after = [world("team-1"), world("team-2", None, 12.0), world("clutter-3", med=0.02)]
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps({"worlds": before}))
    b.write_text(json.dumps({"worlds": after}))
    r = worlds_diff.compare([(str(a), str(b))])
    assert r["worlds"] == 3 and r["changed"] == {"clutter": ["clutter-3"], "team": ["team-2"]}
    assert r["outcome_changed"] == [("team-2", "stalled", None)]
    assert r["deltas"]["worst_median"] == [pytest.approx(0.01)]
    assert worlds_diff.main([str(a), str(b)]) == 0
    assert "2 of 3 worlds changed" in capsys.readouterr().out
    assert worlds_diff.main([str(a)]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
    with pytest.raises(SystemExit) as e:
        worlds_diff.main([str(tmp_path / "missing.json"), str(b)])
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(err) == 1 and "missing.json" in err[0]
