"""`formation launch` as a supervisor: a lost liveliness token or an unplanned child exit
does not end the run (unless --on-exit stop), [[process_faults]] from the scenario file
(kill / stop / restart on the scenario clock), the fault report and events in
metrics.json, records of a killed robot from the plant's truth, exit codes.

The launcher runs as a subprocess on short paper-static variants at real time.
Synchronisation on events only: the launcher's own lines (readiness, progress with the
truth time), its exit, files; every process is ended by pid (procs fixture, which also
reads processes.json).  Numbers are printed with -s.
"""
import io
import json
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from fault_helpers import scenario
from stack_helpers import formation_cmd, pid_alive

pytestmark = pytest.mark.slow
SPEED = 1.0
TOL = 0.15           # scenario s: a fault is applied this close to its time (the loop waits
                     # for the due time on the clock; load on a 2-core machine adds latency)


def _launch(procs, tmp_path, scn, *args):
    out = tmp_path / "run"
    procs.watch(out)
    p = procs.start(formation_cmd("launch", scn, "--out", out, "--speed", SPEED, "--no-figures", *args))
    return p, out


def _pids(out):
    """Every pid the launcher started (a restarted process has two)."""
    info = json.loads((out / "processes.json").read_text())
    return [pid for q in info["processes"] for pid in q.get("pids", [q["pid"]])]


def _left(out):
    return [pid for pid in _pids(out) if pid_alive(pid)]


def _left_described(out) -> list[str]:
    """The children still alive, each with its name, state, kernel wait channel and the end
    of its log: a test that fails on one says which process hung and where."""
    info = json.loads((out / "processes.json").read_text())
    procs = {pid: q for q in info["processes"] for pid in q.get("pids", [q["pid"]])}
    res = []
    for pid in _left(out):
        q = procs.get(pid, {})
        name = q.get("role", "?") + (f" {q['robot']}" if q.get("robot") is not None else "")
        try:
            state = Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0]
            wchan = Path(f"/proc/{pid}/wchan").read_text().strip()
            threads = len(list(Path(f"/proc/{pid}/task").iterdir()))
        except OSError:
            state, wchan, threads = "gone", "", 0
        log = Path(q.get("log", "/nonexistent"))
        tail = log.read_text(errors="replace").splitlines()[-3:] if log.is_file() else []
        res.append(f"{name} pid {pid} state {state} wchan {wchan} threads {threads}; log: {tail}")
    return res


def _metrics(out):
    return json.loads((out / "metrics.json").read_text())


def _events(m, process=None):
    return [e for e in m["launch"]["events"] if process is None or e["process"] == process]


def _t_of(line):
    """The truth time of a progress line ('[####--] t=   4.7/15 s wall ...')."""
    return float(line.split("t=")[1].split("/")[0])


def _progress_past(p, t, timeout):
    return p.wait_line(lambda l: l.startswith("[") and "t=" in l and _t_of(l) >= t, timeout=timeout)


# --- faults from the scenario file ---------------------------------------------------------
def test_sigstop_of_a_follower_is_logged_lost_and_back_and_the_run_goes_on(procs, tmp_path):
    scn = scenario(tmp_path, '[[process_faults]]\ntarget = "robot 2"\nkind = "stop"\n'
                             'at = 5.0\nduration = 2.0\n', duration=20.0, name="stop")
    p, out = _launch(procs, tmp_path, scn)
    rc = p.wait(timeout=20.0 / SPEED + 120)
    text = p.output()
    assert rc in (0, 3), text                  # a frozen robot is no failure of the run
    assert _left(out) == []
    m = _metrics(out)
    (f,) = m["faults"]
    assert (f["kind"], f["target"], f["at"], f["duration"]) == ("stop", "robot 2", 5.0, 2.0)
    assert 5.0 <= f["applied_at"] <= 5.0 + TOL, f
    assert 7.0 <= f["ended_at"] <= 7.0 + 2 * TOL, f
    assert abs((f["ended_at"] - f["applied_at"]) - 2.0) < TOL, f
    assert f["pid"] == json.loads((out / "processes.json").read_text())["processes"][2]["pid"]
    ev = _events(m, "robot2")
    lost = [e for e in ev if e["what"] == "liveliness lost (process alive)"]
    back = [e for e in ev if e["what"].startswith("liveliness back after")]
    assert len(lost) == 1 and len(back) == 1, ev                      # once each
    assert f["applied_at"] < lost[0]["t"] < f["ended_at"], ev          # the 1 s lease, frozen
    assert back[0]["t"] >= f["ended_at"], ev
    assert "formation launch: robot2: liveliness lost (process alive)" in text
    assert "formation launch: robot2: liveliness back after" in text
    assert any(e["what"].startswith("fault stop applied") for e in ev)
    assert m["complete"] is True and m["incomplete_reason"] is None
    assert m["sim_time"] >= 20.0 - 0.1
    assert not m["launch"].get("exits")
    # on the scenario clock: robot 2's own record misses the ticks it was frozen
    rec = np.load(out / "robot2.npz")["t"]
    missing = np.nonzero(np.isnan(rec[:int(15.0 * 100)]))[0] / 100.0
    # the frozen stretch is the longest run of missed ticks; an overrun elsewhere (a loaded
    # host: ticks are skipped, not caught up) may miss a tick of its own
    runs = np.split(missing, np.nonzero(np.diff(missing) > 0.015)[0] + 1)
    missing = max(runs, key=len)
    assert len(missing) >= 150, len(missing)
    assert 5.0 - 0.02 <= missing[0] <= 5.0 + TOL and 7.0 - 0.05 <= missing[-1] <= 7.0 + 2 * TOL, \
        (missing[0], missing[-1])
    print(f"\nSIGSTOP robot 2 (5 s, for 2 s) via [[process_faults]]: rc {rc}, applied at "
          f"{f['applied_at']:.3f}, SIGCONT at {f['ended_at']:.3f}; token lost at t={lost[0]['t']:.2f} "
          f"({lost[0]['t'] - f['applied_at']:.2f} s after SIGSTOP), back at t={back[0]['t']:.2f} "
          f"({back[0]['after']:.2f} s after it went); back in slot after {f['back_in_slot_after']}; "
          f"collisions {m['collisions']}; sim_time {m['sim_time']:.2f} s; robot 2's record misses "
          f"t={missing[0]:.2f}..{missing[-1]:.2f}; "
          f"robot 2 formation error rms {m['robots']['2']['formation_error_rms']:.3f} m")


def test_planned_kill_of_a_follower_runs_to_the_end_with_its_figures_from_truth(procs, tmp_path):
    scn = scenario(tmp_path, '[[process_faults]]\ntarget = "robot 3"\nkind = "kill"\nat = 5.0\n',
                   duration=15.0, name="kill")
    p, out = _launch(procs, tmp_path, scn)
    rc = p.wait(timeout=15.0 / SPEED + 120)
    text = p.output()
    assert rc in (0, 3), text                  # planned: not an unplanned exit (1)
    assert _left(out) == []
    m = _metrics(out)
    assert m["complete"] is True and m["incomplete_reason"] is None, m.get("incomplete_reason")
    assert m["sim_time"] >= 15.0 - 0.1         # the run went to its end
    assert not (out / "robot3.npz").exists()   # SIGKILLed: no record of its own
    (f,) = m["faults"]
    assert f["kind"] == "kill" and f["ended_at"] is None and 5.0 <= f["applied_at"] <= 5.0 + TOL
    assert isinstance(m["collisions"], int) and m["min_robot_distance"] is not None
    for rid in ("1", "2", "3"):                # per-robot figures, robot 3's from the truth
        r = m["robots"][rid]
        assert r["min_obstacle_clearance"] is not None and r["min_robot_distance"] is not None, r
    assert m["robots"]["2"]["formation_error_rms"] is not None
    assert m["robots"]["3"]["formation_error_rms"] is not None
    # its own record streamed up to the kill (protocol.records): its reference until then
    assert m["robots"]["3"]["rmse_x"] is not None
    assert m["robots"]["3"]["torque_rms"] is not None      # the plant's applied torques
    assert any(e["what"] == "exited (SIGKILL, planned)" for e in _events(m, "robot3"))
    assert not m["launch"].get("exits")
    # on the scenario clock: robot 3's axes hold its last torque command from the kill on
    # (a running controller's torque changes every tick) until their watchdog acts
    plant = np.load(out / "plant.npz")
    i3 = [int(i) for i in plant["ids"]].index(3)
    tau3 = plant["tau"][:, i3]
    # the first hold of at least half the watchdog's timeout: an overrun of the running
    # robot (skipped, not caught up) holds a torque for a tick or two, the kill for the
    # watchdog's whole timeout
    held = np.all(tau3[1:] == tau3[:-1], axis=1) & (plant["t"][1:] > 1.0)
    from formation.scenario import load
    sc = load(scn)
    run = int(0.5 * sc.plant["watchdog_timeout"] * sc.control["rate_hz"])
    long_hold = np.convolve(held, np.ones(run, dtype=int), "valid") == run
    t_held = float(plant["t"][1:][np.nonzero(long_hold)[0][0]])
    assert 5.0 <= t_held <= 5.0 + TOL, (t_held, plant["t"][1:][held][:20])
    print(f"\nplanned SIGKILL robot 3 at 5 s: rc {rc}, applied at {f['applied_at']:.3f}; sim_time "
          f"{m['sim_time']:.2f} s; collisions {m['collisions']}, min robot distance "
          f"{m['min_robot_distance']:.3f} m; formation error rms/max robot 2 "
          f"{m['robots']['2']['formation_error_rms']:.3f}/{m['robots']['2']['formation_error_max']:.3f} m, "
          f"robot 3 (truth) {m['robots']['3']['formation_error_rms']:.3f}/"
          f"{m['robots']['3']['formation_error_max']:.3f} m; its axes hold its last command from "
          f"t={t_held:.2f}; back in slot after {f['back_in_slot_after']}")


def test_restart_of_a_follower_and_of_the_plant(procs, tmp_path):
    scn = scenario(tmp_path, '[[process_faults]]\ntarget = "robot 3"\nkind = "restart"\nat = 3.0\n'
                             'duration = 2.0\n\n[[process_faults]]\ntarget = "plant"\nkind = "restart"\n'
                             'at = 9.0\nduration = 1.5\n', duration=20.0, name="restart")
    p, out = _launch(procs, tmp_path, scn)
    rc = p.wait(timeout=20.0 / SPEED + 120)
    text = p.output()
    assert rc in (0, 3), text
    assert _left(out) == []
    info = {(q["role"], q["robot"]): q for q in json.loads((out / "processes.json").read_text())["processes"]}
    m = _metrics(out)
    f3, fp = m["faults"]
    for f, q, (at, dur) in ((f3, info[("robot", 3)], (3.0, 2.0)), (fp, info[("plant", None)], (9.0, 1.5))):
        assert at <= f["applied_at"] <= at + TOL and abs(f["ended_at"] - f["applied_at"] - dur) < TOL, f
        assert q["pids"] == [f["pid"], f["new_pid"]] and q["pid"] == f["new_pid"], (q, f)
    log3 = (out / "logs" / "robot3.log").read_text()
    assert f"restarted (was pid {f3['pid']})" in log3 and log3.count("READY robot 3") == 2
    ready = {e["process"]: e for e in m["launch"]["events"] if "after its restart" in e["what"]}
    assert set(ready) == {"robot3", "plant"}, m["launch"]["events"]
    assert m["complete"] is True and m["sim_time"] >= 20.0 - 0.1
    assert m["launch"]["truth_filled_ticks"] > 0         # the first plant's ticks: launcher truth
    rec = np.load(out / "robot3.npz")["t"]
    first = float(rec[np.nonzero(~np.isnan(rec))[0][0]])
    assert first >= f3["ended_at"]                        # the second process's record
    tp = json.loads((out / "timing-plant.json").read_text())
    assert tp["counters"]["resumed"] == 1                 # went on from its checkpoint
    print(f"\nrestart robot 3 (3 s, 2 s) and plant (9 s, 1.5 s): rc {rc}; robot 3 ready "
          f"{ready['robot3']['t'] - f3['ended_at']:.2f} s after its restart, plant "
          f"{ready['plant']['t'] - fp['ended_at']:.2f} s; robot 3's record from t={first:.2f}; ticks "
          f"filled from the launcher's truth {m['launch']['truth_filled_ticks']}; collisions "
          f"{m['collisions']}; back in slot after: robot fault {f3['back_in_slot_after']}, plant fault "
          f"{fp['back_in_slot_after']}")


def test_planned_kill_of_the_plant_the_run_goes_on_on_the_clock(procs, tmp_path):
    """No plant: no truth, no plant.npz; the robots hold ('feedback silent') and the run
    ends at the duration on the shared clock; metrics from the plant's streamed truth up to
    the kill (the launcher's truth samples fill the last flush period)."""
    scn = scenario(tmp_path, '[[process_faults]]\ntarget = "plant"\nkind = "kill"\nat = 4.0\n',
                   duration=12.0, name="plant-kill")
    p, out = _launch(procs, tmp_path, scn)
    p.wait_line(lambda l: "processes ready" in l, timeout=90)
    ready = time.monotonic()
    rc = p.wait(timeout=12.0 / SPEED + 120)
    wall = time.monotonic() - ready
    text = p.output()
    assert rc in (0, 3), text
    assert _left(out) == []
    assert not (out / "plant.npz").exists()
    m = _metrics(out)
    (f,) = m["faults"]
    assert f["target"] == "plant" and 4.0 <= f["applied_at"] <= 4.0 + TOL
    assert m["complete"] is True
    assert wall >= 12.0 / SPEED                            # went on to the duration
    assert 3.8 <= m["sim_time"] <= 4.0 + TOL, m["sim_time"]   # truth up to the kill
    # the plant's own stream (plant.mcap) holds its truth up to within a flush of the kill:
    # at most a second of ticks comes from the launcher's 10 Hz samples
    assert m["launch"].get("truth_filled_ticks", 0) <= 100, m["launch"].get("truth_filled_ticks")
    for rid in ("1", "2", "3"):
        assert m["robots"][rid]["min_obstacle_clearance"] is not None
        assert m["robots"][rid]["rmse_x"] is not None    # their own records up to then
    print(f"\nplanned SIGKILL of the plant at 4 s: rc {rc}, applied at {f['applied_at']:.3f}; run "
          f"{wall:.1f} s wall from readiness; {m['launch'].get('truth_filled_ticks', 0)} ticks "
          f"of launcher truth, sim_time {m['sim_time']:.2f} s, collisions {m['collisions']}")


# --- unplanned exits -------------------------------------------------------------------------
def _kill_robot3_once_running(p, out, at=3.0):
    """SIGKILL robot 3 (pid from processes.json) once the launcher reports truth time >= at."""
    p.wait_line(lambda l: "processes ready" in l, timeout=90)
    _progress_past(p, at, timeout=60)
    pid = next(q["pid"] for q in json.loads((out / "processes.json").read_text())["processes"]
               if q["robot"] == 3)
    os.kill(pid, signal.SIGKILL)
    return pid, time.monotonic()


def test_unplanned_death_is_recorded_and_the_run_goes_on_to_its_end(procs, tmp_path):
    scn = scenario(tmp_path, duration=15.0, name="death")
    p, out = _launch(procs, tmp_path, scn)
    pid, killed = _kill_robot3_once_running(p, out, at=4.0)
    rc = p.wait(timeout=15.0 / SPEED + 120)
    wall_after = time.monotonic() - killed
    text = p.output()
    assert rc == 1, text
    assert _left(out) == []
    m = _metrics(out)
    assert m["sim_time"] >= 15.0 - 0.1, m["sim_time"]       # the others went on
    (e,) = m["launch"]["exits"]
    assert (e["process"], e["pid"], e["signal"], e["status"]) == ("robot3", pid, "SIGKILL", None), e
    assert 4.0 <= e["t"] <= 15.0, e
    assert m["complete"] is False and m["incomplete_reason"] == "child died: robot3 (SIGKILL)"
    assert any(ev["what"] == "exited unplanned (SIGKILL)" for ev in _events(m, "robot3"))
    assert f"robot3 (pid {pid}) exited with status -9; last lines of" in text
    assert "  | READY robot 3" in text                      # its log's last lines
    assert m["robots"]["3"]["formation_error_rms"] is not None     # from the truth
    print(f"\nunplanned SIGKILL of robot 3 (pid {pid}) at t={e['t']:.2f}: rc {rc}, launcher ended "
          f"{wall_after:.1f} s wall later, sim_time {m['sim_time']:.2f} s, collisions {m['collisions']}, "
          f"reason '{m['incomplete_reason']}'")


def test_on_exit_stop_ends_the_run_at_the_first_unplanned_exit(procs, tmp_path):
    scn = scenario(tmp_path, duration=15.0, name="death-stop")
    p, out = _launch(procs, tmp_path, scn, "--on-exit", "stop")
    pid, killed = _kill_robot3_once_running(p, out, at=4.0)
    rc = p.wait(timeout=60)
    wall_after = time.monotonic() - killed
    text = p.output()
    assert rc == 1, text
    assert _left(out) == []
    m = _metrics(out)
    (e,) = m["launch"]["exits"]
    assert e["process"] == "robot3" and e["signal"] == "SIGKILL"
    assert m["sim_time"] <= e["t"] + 1.0, (m["sim_time"], e)      # stopped at once
    assert m["sim_time"] < 15.0 - 5.0
    assert m["complete"] is False and "child died: robot3 (SIGKILL)" in m["incomplete_reason"]
    assert wall_after < 10.0, wall_after       # stop (<= 3.5 s of bounded waits) + the merge
    print(f"\n--on-exit stop, SIGKILL of robot 3 at t={e['t']:.2f}: rc {rc}, sim_time "
          f"{m['sim_time']:.2f} s, launcher ended {wall_after:.1f} s wall after the kill")


# --- units: merge without a robot's record, the progress line without a terminal -------------
def _fake_run(tmp_path, with_robot3: bool, with_plant: bool = True):
    """An out dir as a launch leaves it: plant.npz (or only the launcher's truth), robot
    records (robot 3's missing when not with_robot3), on paper-static's robots."""
    from formation.scenario import load
    scn = load(scenario(tmp_path, duration=3.0, name="fake"))
    out = tmp_path / "fake"
    out.mkdir()
    K, rate = 301, scn.control["rate_hz"]
    t = np.arange(K) / rate
    ids = [r.id for r in scn.robots]
    state = np.zeros((K, 3, 5))
    for i, r in enumerate(scn.robots):
        state[:, i, 0] = r.start[0] + 0.5 * t * np.cos(r.start[2])
        state[:, i, 1] = r.start[1] + 0.5 * t * np.sin(r.start[2])
        state[:, i, 2] = r.start[2]
        state[:, i, 3] = 0.5
    tau = np.full((K, 3, 2), 0.25)
    if with_plant:
        np.savez(out / "plant.npz", ids=np.asarray(ids), t=t, state=state, tau=tau)
    else:                                  # the launcher's 10 Hz truth samples only
        from formation.launch import save_truth
        save_truth(scn, out, [(float(tk), tuple(ids), state[k].tolist()) for k, tk in enumerate(t)
                              if k % 10 == 0])
    for i, r in enumerate(scn.robots):
        if r.id == 3 and not with_robot3:
            continue
        rec = {n: np.full(K, np.nan) for n in ("t", "x_ref", "y_ref", "theta_ref", "tau_right",
                                                "tau_left", "s1", "s2", "done")}
        rec["t"][:] = t
        rec["x_ref"][:], rec["y_ref"][:] = state[:, i, 0], state[:, i, 1]
        rec["theta_ref"][:] = r.start[2]
        rec["tau_right"][:] = rec["tau_left"][:] = 0.1
        rec["s1"][:] = rec["s2"][:] = 0.0
        rec["done"][:] = 0.0
        np.savez(out / f"robot{r.id}.npz", **rec)
    return scn, out, state


def test_merge_without_a_killed_robots_record_uses_the_plant_truth(tmp_path):
    from formation.launch import merge
    from formation.metrics import compute_metrics
    from formation.report import grid_from_rows
    scn, out, state = _fake_run(tmp_path, with_robot3=False)
    cols = merge(scn, out)                                 # before: None (no robot3.npz)
    assert cols is not None
    g = grid_from_rows(cols, [1, 2, 3])
    assert len(g.t) == 301
    assert np.isnan(g["x_ref"][:, 2]).all() and np.isnan(g["s1"][:, 2]).all()
    assert np.all(g["tau_right"][:, 2] == 0.25)            # the plant's applied torque
    assert np.allclose(g["x"][:, 2], state[:, 2, 0])       # its truth
    assert np.all(g["tau_right"][:, 0] == 0.1)             # the others' own records
    m = compute_metrics(scn, cols, 1.0)
    assert m["robots"]["3"]["rmse_x"] is None and m["robots"]["3"]["formation_error_rms"] < 1e-6
    assert m["robots"]["1"]["rmse_x"] < 1e-9 and m["collisions"] == 0
    json.dumps(m, allow_nan=False)


def test_merge_falls_back_on_the_launchers_truth_without_plant_npz(tmp_path):
    from formation.launch import merge
    from formation.report import grid_from_rows
    scn, out, state = _fake_run(tmp_path, with_robot3=True, with_plant=False)
    info = {}
    cols = merge(scn, out, info=info)                      # before: None (no plant.npz)
    g = grid_from_rows(cols, [1, 2, 3])
    assert info["truth_filled_ticks"] == len(g.t) == 301
    assert np.abs(g["x"] - state[:, :, 0]).max() < 1e-9    # linear motion: exact interpolation


def test_progress_line_on_a_terminal_stream_without_a_terminal_stdout(tmp_path):
    """stderr a tty, stdout redirected (as under pytest's capture): os.get_terminal_size()
    raised OSError there."""
    from formation.launch import Progress
    from formation.scenario import load

    class Tty(io.StringIO):
        def isatty(self):
            return True
    s = Tty()
    pr = Progress(load(scenario(tmp_path, duration=3.0, name="tty")), stream=s)
    with open(os.devnull, "w") as null:
        fd = os.dup(1)
        os.dup2(null.fileno(), 1)                         # fd 1: not a terminal
        try:
            pr.show(1.0, force=True)
        finally:
            os.dup2(fd, 1)
            os.close(fd)
    assert s.getvalue().startswith("\r[")


@pytest.mark.parametrize("router", [False, True])
def test_launcher_killed_leaves_no_process_and_report_rebuilds_the_run(procs, tmp_path, router):
    """SIGKILL of the launcher mid-run (with and without a Zenoh router): every child,
    the router included, ends (PR_SET_PDEATHSIG; SIGTERM makes them write their records),
    and `formation report DIR` rebuilds metrics.json with collisions and per-robot figures,
    marked incomplete."""
    scn = scenario(tmp_path, duration=20.0, name="launcher-kill")
    p, out = _launch(procs, tmp_path, scn, *(["--router"] if router else []))
    _progress_past(p, 4.0, timeout=90)
    pids = _pids(out)
    os.kill(p.pid, signal.SIGKILL)
    deadline = time.monotonic() + 10.0
    while _left(out) and time.monotonic() < deadline:
        time.sleep(0.05)                  # bounded wait for the children's own exit
    assert not _left(out), _left_described(out)
    assert not (out / "metrics.json").exists()
    r = procs.start(formation_cmd("report", out, "--no-figures"))
    rc = r.wait(timeout=60)
    m = _metrics(out)
    print(f"\nlauncher SIGKILL (router {router}): {len(pids)} children gone; report rc {rc}, "
          f"sim_time {m['sim_time']:.2f}, collisions {m['collisions']}, complete {m['complete']} "
          f"({m['incomplete_reason']})")
    assert rc in (0, 3)
    assert m["complete"] is False and "report" in m["incomplete_reason"]
    assert m["sim_time"] >= 4.0 and set(m["robots"]) == {"1", "2", "3"}
    assert m["collisions"] == 0 and m["robots"]["2"]["formation_error_rms"] is not None
