"""Records streamed by every process of `formation launch` (MCAP, protocol.records), the
merged run.mcap, and what is left after a SIGKILL of a follower, of the plant, of the
launcher.

Real processes at real time on short paper-static variants.  Synchronisation on events
only: the launcher's progress lines (truth time), its exit, the pids in processes.json.
Every process is ended by pid (procs fixture).  Numbers are printed with -s.
"""
import collections
import json
import os
import signal
import subprocess
import time

import pytest

from formation.run_records import can_msgs
from formation.scenario import load

from fault_helpers import scenario
from mcap_helpers import channels, expected_schemas, summary
from stack_helpers import ROOT, formation_cmd, pid_alive

pytestmark = pytest.mark.slow
FLUSH_LOSS = 1.0     # scenario s a SIGKILL may lose at most (the bound; FLUSH_EVERY 0.5)


def _launch(procs, tmp_path, scn, *args):
    out = tmp_path / "run"
    procs.watch(out)
    return procs.start(formation_cmd("launch", scn, "--out", out, "--no-figures", *args)), out


def _pids(out):
    info = json.loads((out / "processes.json").read_text())
    return [pid for q in info["processes"] for pid in q.get("pids", [q["pid"]])]


def _metrics(out):
    return json.loads((out / "metrics.json").read_text())


def _t_of(line):
    return float(line.split("t=")[1].split("/")[0])


def _progress_past(p, t, timeout):
    return p.wait_line(lambda l: l.startswith("[") and "t=" in l and _t_of(l) >= t, timeout=timeout)


def _figures_from_truth(m):
    assert isinstance(m["collisions"], int) and m["min_robot_distance"] is not None
    for rid in ("1", "2", "3"):
        r = m["robots"][rid]
        assert r["min_obstacle_clearance"] is not None and r["min_robot_distance"] is not None, r
    for rid in ("2", "3"):
        assert m["robots"][rid]["formation_error_rms"] is not None


def test_launch_streams_every_process_and_merges_run_mcap(procs, tmp_path):
    scn = scenario(tmp_path, duration=15.0, name="rec")
    p, out = _launch(procs, tmp_path, scn)
    rc = p.wait(timeout=15.0 + 120)
    assert rc in (0, 3), p.output()
    assert [q for q in _pids(out) if pid_alive(q)] == []
    m = _metrics(out)
    ticks = int(round(m["sim_time"] * 100)) + 1
    for f in ("plant.mcap", "robot1.mcap", "robot2.mcap", "robot3.mcap", "run.mcap"):
        assert (out / f).exists(), f
    want = expected_schemas([1, 2, 3])
    want.update({f"/robot{r}/loop": "formation.LoopTiming" for r in (1, 2, 3)})
    assert channels(out / "run.mcap") == want
    s = summary(out / "run.mcap")
    for rid in (1, 2, 3):
        pose = s[f"/robot{rid}/pose"]
        ts = sorted({round(q["timestamp"]["sec"] + q["timestamp"]["nsec"] / 1e9, 6) for q in pose["msgs"]})
        # 100 Hz truth from the plant: one pose per control tick, none twice, none missing
        assert pose["n"] == len(ts) >= ticks and all(abs(b - a - 0.01) < 1e-6 for a, b in zip(ts, ts[1:]))
        assert pose["first"] == 0.0 and pose["last"] >= m["sim_time"] - 1e-6
        est = s[f"/robot{rid}/estimate"]
        # the robot's own: a tick per period less the ones it skipped after an overrun
        assert est["n"] >= 0.98 * ticks and est["first"] <= 0.05 and est["last"] >= m["sim_time"] - 1e-6
        assert s[f"/robot{rid}/control"]["n"] == est["n"]
    assert s["/tf"]["n"] == s["/robot1/pose"]["n"]
    assert 0.9 * 15.0 * 10 <= s["/scene"]["n"] <= 15.5 * 10 + 2
    assert {st["process"] for st in s["/status"]["msgs"]} == {"plant", "robot1", "robot2", "robot3"}
    # /can/robot<N> (written by `formation report` or a launch with figures): every logged
    # frame, DBC-decoded, on the scenario clock (the logs' wall stamps via wall_epoch)
    cm = can_msgs(out, load(scn))
    for rid in (1, 2, 3):
        mine = [json.loads(d) for _, topic, d in cm if topic == f"/can/robot{rid}"]
        assert len(mine) == len((out / f"can-robot{rid}.log").read_text().splitlines())
        kinds = collections.Counter((q["name"], q["node"]) for q in mine)
        for node in (2 * rid, 2 * rid + 1):
            for name in ("Set_Input_Torque", "Get_Encoder_Estimates"):
                assert kinds[(name, node)] >= 0.9 * ticks, (name, node, kinds[(name, node)])
        torque_t = [q["t"] for q in mine if q["name"] == "Set_Input_Torque"]
        assert -2.0 < min(torque_t) and max(torque_t) < m["sim_time"] + 1.0, (min(torque_t), max(torque_t))
    # the merge reads the streams: the same trajectory as the .npz copies give
    from formation.launch import merge
    import numpy as np
    cols = merge(load(scn), out)
    only = tmp_path / "npz"
    only.mkdir()
    for f in out.glob("*.npz"):
        (only / f.name).write_bytes(f.read_bytes())
    ref = merge(load(scn), only)
    for c in ("x", "y", "theta", "tau_right", "s1", "x_ref"):
        assert np.allclose(cols[c], ref[c], equal_nan=True, atol=1e-6), c
    print(f"\nlaunch 15 s: {ticks} ticks; poses per robot {s['/robot1/pose']['n']}, estimates "
          f"{[s[f'/robot{r}/estimate']['n'] for r in (1, 2, 3)]}, scene {s['/scene']['n']}; "
          f"run.mcap {(out / 'run.mcap').stat().st_size / 1e6:.1f} MB, per process "
          f"{sum((out / f).stat().st_size for f in ('plant.mcap', 'robot1.mcap', 'robot2.mcap', 'robot3.mcap')) / 1e6:.1f} MB")


def test_sigkill_of_a_follower_leaves_its_records_up_to_the_kill(procs, tmp_path):
    scn = scenario(tmp_path, '[[process_faults]]\ntarget = "robot 3"\nkind = "kill"\nat = 6.0\n',
                   duration=12.0, name="reckill")
    p, out = _launch(procs, tmp_path, scn)
    rc = p.wait(timeout=12.0 + 120)
    assert rc in (0, 3), p.output()
    m = _metrics(out)
    (f,) = m["faults"]
    kill_t = f["applied_at"]
    own = summary(out / "robot3.mcap", stream=True)         # cut short: no summary
    last = own["/robot3/control"]["last"]
    assert kill_t - FLUSH_LOSS <= last <= kill_t + 0.05, (last, kill_t)
    s = summary(out / "run.mcap")
    assert s["/robot3/control"]["last"] == last and s["/robot3/estimate"]["n"] >= 0.95 * (last * 100)
    assert s["/robot3/pose"]["last"] >= 12.0 - 0.1           # the plant's truth goes on
    assert any("kill" in q["what"] for q in s["/faults"]["msgs"])
    _figures_from_truth(m)
    assert m["robots"]["3"]["rmse_x"] is not None            # its reference up to the kill
    print(f"\nSIGKILL robot 3 at t={kill_t:.3f}: its stream ends at t={last:.2f} "
          f"({kill_t - last:.2f} s lost); collisions {m['collisions']}")


def test_sigkill_of_the_plant_leaves_the_truth_up_to_the_kill(procs, tmp_path):
    scn = scenario(tmp_path, '[[process_faults]]\ntarget = "plant"\nkind = "kill"\nat = 6.0\n',
                   duration=12.0, name="recplant")
    p, out = _launch(procs, tmp_path, scn)
    rc = p.wait(timeout=12.0 + 120)
    assert rc in (0, 1, 3), p.output()
    m = _metrics(out)
    kill_t = m["faults"][0]["applied_at"]
    own = summary(out / "plant.mcap", stream=True)
    last = own["/plant/state"]["last"]
    assert kill_t - FLUSH_LOSS <= last <= kill_t + 0.05, (last, kill_t)
    assert own["/robot2/pose"]["n"] == own["/plant/state"]["n"]
    _figures_from_truth(m)
    assert m["sim_time"] >= last - 0.2                        # the merge rests on the stream
    s = summary(out / "run.mcap")
    assert s["/plant/state"]["last"] == last and s["/robot2/control"]["last"] >= 12.0 - 0.5
    print(f"\nSIGKILL plant at t={kill_t:.3f}: its stream ends at t={last:.2f} "
          f"({kill_t - last:.2f} s lost); sim_time {m['sim_time']:.2f}; collisions {m['collisions']}")


def test_sigkill_of_the_launcher_then_report_rebuilds_from_the_streams(procs, tmp_path):
    scn = scenario(tmp_path, duration=30.0, name="reclauncher")
    p, out = _launch(procs, tmp_path, scn)
    assert _progress_past(p, 6.0, timeout=90), p.output()
    pids = _pids(out)
    os.kill(p.pid, signal.SIGKILL)
    p.wait(timeout=10)
    deadline = time.monotonic() + 15.0          # PR_SET_PDEATHSIG: every child ends
    while time.monotonic() < deadline and any(pid_alive(q) for q in pids):
        time.sleep(0.05)
    assert [q for q in pids if pid_alive(q)] == []
    assert not (out / "metrics.json").exists() and not (out / "run.mcap").exists()
    r = subprocess.run(formation_cmd("report", out, "--scenario", scn, "--no-figures"), cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode in (0, 3), r.stderr
    m = _metrics(out)
    assert m["complete"] is False and m["sim_time"] >= 6.0 - 0.5
    _figures_from_truth(m)
    s = summary(out / "run.mcap")
    for rid in (1, 2, 3):
        assert s[f"/robot{rid}/pose"]["last"] >= 6.0 - FLUSH_LOSS
        assert s[f"/robot{rid}/control"]["last"] >= 6.0 - FLUSH_LOSS
    print(f"\nSIGKILL launcher past t=6: report rebuilt sim_time {m['sim_time']:.2f} s, "
          f"collisions {m['collisions']}, run.mcap poses {s['/robot1/pose']['n']}")
