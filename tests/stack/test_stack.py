"""The real processes: plant, robots, launcher, over the loopback CAN fallback and Zenoh on
127.0.0.1.  Synchronisation on events only (READY lines, liveliness through the
launcher's readiness line, CAN heartbeats); every process is ended by pid.

Speed: FORMATION_TEST_SPEED (default 2x real time).  FORMATION_STRICT_TIMING=1 also
asserts zero overruns (only meaningful on an otherwise idle machine).
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from formation.report import read_trajectory_csv
from formation.scenario import load

from stack_helpers import PY, ROOT, SPEED, formation_cmd, pid_alive

STRICT = os.environ.get("FORMATION_STRICT_TIMING") == "1"
CAN_PREFIX = f"t{os.getpid()}-"          # this test run's own fallback CAN channels


def _simulate(scenario, out: Path) -> dict:
    from formation import sim
    from formation.metrics import compute_metrics
    scn = load(ROOT / scenario)
    r = sim.run(scn)
    return compute_metrics(scn, r.cols, r.wall_time)


# CI's time: the first CUT_AT s of these (moving obstacles dodged, chain-5's depth-2
# followers past the first disc) are what the comparison needs; paper-static runs whole
CUT_AT = {"scenarios/paper-dynamic-fast.toml": 50.0, "scenarios/chain-5.toml": 50.0}


def _cut(scenario: str, tmp: Path) -> Path:
    from formation.generate import cut
    return cut(ROOT / scenario, CUT_AT[scenario], tmp) if scenario in CUT_AT else ROOT / scenario


QUANTUM = 1e-3       # m, the Pose frame's position resolution (protocol/formation.dbc)


def _check_close(launch: dict, simm: dict, scn) -> list[str]:
    """The done-when comparisons: leader rmse and follower formation error within 1.5x, or
    within QUANTUM of simulate (the leader's 1e-4 m rmse is a tenth of the localisation
    fix's 1 mm resolution: a ratio of two such numbers is timing noise, e.g. 1.7e-4 against
    7.9e-5 m for chain-5 at 2x beside a full test run's load)."""
    bad = []
    for r in scn.robots:
        a, b = launch["robots"][str(r.id)], simm["robots"][str(r.id)]
        keys = (("rmse_x", "rmse_y") if r.role == "leader" else ("formation_error_rms",))
        for k in keys:
            if a[k] > 1.5 * b[k] and a[k] - b[k] > QUANTUM:
                bad.append(f"robot {r.id} {k}: launch {a[k]:.3g} > 1.5 x simulate {b[k]:.3g}")
    return bad


def _all_gone(out: Path) -> list[int]:
    info = json.loads((out / "processes.json").read_text())
    return [p["pid"] for p in info["processes"] if pid_alive(p["pid"])]


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["scenarios/paper-static.toml",
                                      "scenarios/paper-dynamic-fast.toml",
                                      "scenarios/chain-5.toml"])
def test_launch_matches_simulate(procs, tmp_path, scenario):
    out = tmp_path / "run"
    procs.watch(out)
    # at real time: at 2x five robots are at the edge of what two cores hold, and the
    # machine's own speed varies by 2x from run to run (formation.capacity measures it);
    # a loop that misses a quarter of its ticks is stopped by the overload monitor, which
    # is right, but not the comparison this test makes
    speed = 1.0
    path = _cut(scenario, tmp_path)
    p = procs.start(formation_cmd("launch", path, "--out", out, "--speed", speed,
                                  "--no-figures"))
    scn = load(path)
    rc = p.wait(timeout=scn.duration / speed + 120)
    assert rc == 0, p.output()
    assert _all_gone(out) == []
    m = json.loads((out / "metrics.json").read_text())
    simm = _simulate(path, tmp_path / "sim")
    leader = scn.leaders[0].id
    if scenario not in CUT_AT:
        assert m["robots"][str(leader)]["reached_goal"], p.output()
    assert m["collisions"] == 0
    assert _check_close(m, simm, scn) == [], p.output()
    ext = m["launch"]
    assert ext["leader_pose_age_ms"]["p50"] > 0 and ext["leader_pose_age_ms"]["p99"] > 0
    worst = max((m["robots"][str(r.id)][k] / simm["robots"][str(r.id)][k], r.id, k) for r in scn.robots
                for k in (("rmse_x", "rmse_y") if r.role == "leader" else ("formation_error_rms",)))
    print(f"\n{scenario} at {speed}x: worst launch/simulate {worst[0]:.3f} (robot {worst[1]} {worst[2]}), "
          f"overruns {ext['overruns_total']}, leader-pose age "
          f"p50 {ext['leader_pose_age_ms']['p50']:.2f} ms p99 {ext['leader_pose_age_ms']['p99']:.2f} ms")
    if STRICT:
        assert ext["overruns_total"] == 0
    cols = read_trajectory_csv(out / "trajectory.csv")
    assert set(np.unique(cols["robot"])) == {r.id for r in scn.robots}
    for r in scn.robots:                                     # one candump log per channel
        log = (out / f"can-robot{r.id}.log").read_text().splitlines()
        assert log and log[0].startswith("(") and f"robot{r.id}" in log[0]
        tm = json.loads((out / f"timing-robot{r.id}.json").read_text())
        assert tm["loop"]["ticks"] > 0 and "p99" in tm["loop"]["jitter_ms"]


@pytest.mark.slow
def test_sigint_stops_everything_within_3s(procs, tmp_path):
    """Ctrl-C mid-run; the scenario asks for a Zenoh router, which must go too."""
    out = tmp_path / "run"
    procs.watch(out)
    scn = tmp_path / "static-router.toml"
    scn.write_text((ROOT / "scenarios/paper-static.toml").read_text() + "\n[zenoh]\nrouter = true\n")
    p = procs.start(formation_cmd("launch", scn, "--out", out, "--speed", SPEED))
    p.wait_line(lambda l: "processes ready" in l, timeout=90)
    # wait for simulated time to pass 3 s (progress lines carry t=...)
    p.wait_line(lambda l: "t=" in l and float(l.split("t=")[1].split("/")[0]) >= 3.0, timeout=60)
    t0 = time.monotonic()
    os.kill(p.pid, signal.SIGINT)
    try:
        rc = p.wait(timeout=10)
    except subprocess.TimeoutExpired:        # say where the launcher was
        raise AssertionError("launcher still running 10 s after SIGINT; output:\n"
                             + "\n".join(p.lines[-30:])) from None
    elapsed = time.monotonic() - t0
    assert rc == 130, p.output()
    assert elapsed < 3.0, f"took {elapsed:.2f} s"
    assert _all_gone(out) == []
    roles = [q["role"] for q in json.loads((out / "processes.json").read_text())["processes"]]
    assert sorted(roles) == ["plant", "robot", "robot", "robot", "router"]
    json.loads((out / "processes.json").read_text())
    plant = np.load(out / "plant.npz")
    assert len(plant["t"]) > 100
    for rid in (1, 2, 3):
        rec = np.load(out / f"robot{rid}.npz")
        assert np.isfinite(rec["t"]).sum() > 100
        json.loads((out / f"timing-robot{rid}.json").read_text())
    cols = read_trajectory_csv(out / "trajectory.csv")
    assert len(cols["t"]) > 300
    assert json.loads((out / "metrics.json").read_text())["collisions"] == 0


def _one_robot_scenario(tmp_path: Path) -> Path:
    src = (ROOT / "scenarios/paper-static.toml").read_text()
    head = src.split("[[robots]]")[0].replace('name = "paper-static"', 'name = "solo"')
    f = tmp_path / "solo.toml"
    f.write_text(head + '[[robots]]\nid = 1\nrole = "leader"\nstart = [0.0, 0.0, 0.0]\n'
                 'goal = [20.0, 0.0]\n')
    return f


def _plant_and_robot(procs, tmp_path, speed=1.0):
    from protocol.zenoh_config import free_tcp_port
    scn = _one_robot_scenario(tmp_path)
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    epoch = repr(time.monotonic())
    team = f"solo-{os.getpid()}"
    common = ["--speed", str(speed), "--epoch", epoch, "--team", team, "--out", str(tmp_path),
              "--can-prefix", CAN_PREFIX]
    plant = procs.start(formation_cmd("plant", scn, *common, "--listen", ep))
    plant.wait_line(lambda l: l.startswith("READY plant"), timeout=30)
    robot = procs.start(formation_cmd("robot", scn, "--id", 1, *common, "--connect", ep))
    robot.wait_line(lambda l: l.startswith("READY robot 1"), timeout=30)
    return plant, robot


def _heartbeats(bus, node, pred, timeout):
    """Wait for a heartbeat of ``node`` on ``bus`` satisfying pred(error, state)."""
    from protocol import can_codec as cc
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        msg = bus.recv(0.2)
        if msg is None:
            continue
        try:
            name, n, sig = cc.decode(msg)
        except Exception:
            continue
        if name == cc.NAME_HEARTBEAT and n == node and pred(int(sig["axis_error"]), int(sig["axis_state"])):
            return sig
    raise AssertionError("no such heartbeat")


@pytest.mark.slow
def test_watchdog_trips_when_the_robot_stalls_and_the_robot_rearms(procs, tmp_path):
    from protocol import can_codec as cc
    from agents.runtime import open_can
    bus = open_can("auto", 1, CAN_PREFIX)
    try:
        plant, robot = _plant_and_robot(procs, tmp_path)
        left, right = cc.axis_nodes(1)
        _heartbeats(bus, right, lambda e, s: s == cc.AXIS_STATE_CLOSED_LOOP_CONTROL, 5)
        os.kill(robot.pid, signal.SIGSTOP)           # the robot stops sending torque
        try:
            _heartbeats(bus, right, lambda e, s: e & cc.AXIS_ERROR_WATCHDOG_TIMER_EXPIRED
                        and s == cc.AXIS_STATE_IDLE, 5)
        finally:
            os.kill(robot.pid, signal.SIGCONT)
        _heartbeats(bus, right, lambda e, s: e == 0 and s == cc.AXIS_STATE_CLOSED_LOOP_CONTROL, 5)
        os.kill(robot.pid, signal.SIGINT)
        assert robot.wait(10) == 0
        os.kill(plant.pid, signal.SIGINT)
        assert plant.wait(10) == 0
    finally:
        bus.shutdown()
    tr = json.loads((tmp_path / "timing-robot1.json").read_text())
    tp = json.loads((tmp_path / "timing-plant.json").read_text())
    assert tr["counters"]["watchdog_rearms"] >= 1
    assert tp["counters"]["watchdog_trips"] >= 1


@pytest.mark.slow
def test_estop_faults_the_robot_which_leaves_its_axes_idle(procs, tmp_path):
    from protocol import can_codec as cc
    from agents.runtime import open_can
    bus = open_can("auto", 1, CAN_PREFIX)
    try:
        plant, robot = _plant_and_robot(procs, tmp_path)
        left, right = cc.axis_nodes(1)
        _heartbeats(bus, left, lambda e, s: s == cc.AXIS_STATE_CLOSED_LOOP_CONTROL, 5)
        bus.send(cc.estop(left))
        assert robot.wait(10) == 1                    # fault: zero torque, IDLE, exit 1
        assert "fault" in robot.output()
        _heartbeats(bus, right, lambda e, s: s == cc.AXIS_STATE_IDLE, 5)
        os.kill(plant.pid, signal.SIGINT)
        assert plant.wait(10) == 0
    finally:
        bus.shutdown()


def test_cli_mistakes_are_one_line_exit_2(tmp_path):
    import subprocess
    for args in (["launch", "no/such.toml"], ["robot", "scenarios/paper-static.toml", "--id", "9"],
                 ["plant", "no/such.toml"], ["launch", "scenarios/paper-static.toml", "--speed", "-1"]):
        r = subprocess.run(formation_cmd(*args), cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert r.returncode == 2, (args, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr, r.stderr


def _wait_gone(pids, timeout: float) -> list[int]:
    deadline = time.monotonic() + timeout
    alive = list(pids)
    while alive and time.monotonic() < deadline:
        alive = [p for p in alive if pid_alive(p)]
        if alive:
            time.sleep(0.05)            # polling pid state: the event is "process gone"
    return alive


@pytest.mark.slow
def test_a_dead_robot_fails_the_run_with_its_log(procs, tmp_path):
    out = tmp_path / "run"
    procs.watch(out)
    p = procs.start(formation_cmd("launch", "scenarios/paper-static.toml", "--out", out,
                                  "--speed", SPEED, "--no-figures", "--on-exit", "stop"))
    p.wait_line(lambda l: "processes ready" in l, timeout=90)
    info = json.loads((out / "processes.json").read_text())["processes"]
    victim = next(q for q in info if q["role"] == "robot" and q["robot"] == 2)
    os.kill(victim["pid"], signal.SIGKILL)
    rc = p.wait(timeout=30)
    assert rc == 1
    assert "robot2" in p.output() and "READY robot 2" in p.output()    # its last log lines
    assert _all_gone(out) == []


@pytest.mark.slow
def test_no_child_outlives_a_killed_launcher(procs, tmp_path):
    out = tmp_path / "run"
    procs.watch(out)
    p = procs.start(formation_cmd("launch", "scenarios/paper-static.toml", "--out", out,
                                  "--speed", SPEED, "--no-figures"))
    p.wait_line(lambda l: "processes ready" in l, timeout=90)
    pids = [q["pid"] for q in json.loads((out / "processes.json").read_text())["processes"]]
    os.kill(p.pid, signal.SIGKILL)                 # no chance to clean up: PDEATHSIG does
    p.wait(timeout=10)
    assert _wait_gone(pids, 10.0) == []
