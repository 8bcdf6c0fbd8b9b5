"""`formation launch --respawn`: a robot that died unplanned is started again (the restart
fault's code path: it joins from where it stands) and goes back to its slot; the death
still counts (complete false, exit 1).

Real processes at real time; the kill is ours (not a [[process_faults]] entry, which is
planned), sent once the launcher's progress line says the run is past 5 s."""
import json
import os
import signal

import numpy as np
import pytest

from fault_helpers import scenario
from stack_helpers import formation_cmd, pid_alive

pytestmark = pytest.mark.slow


def _t_of(line):
    return float(line.split("t=")[1].split("/")[0])


def test_a_sigkilled_follower_is_respawned_and_back_in_its_slot(procs, tmp_path):
    scn = scenario(tmp_path, duration=25.0, name="respawn")
    out = tmp_path / "run"
    procs.watch(out)
    p = procs.start(formation_cmd("launch", scn, "--out", out, "--no-figures", "--respawn", "2",
                                  "--respawn-delay", "0.5"))
    assert p.wait_line(lambda l: l.startswith("[") and "t=" in l and _t_of(l) >= 5.0, timeout=90), \
        p.output()
    info = json.loads((out / "processes.json").read_text())
    (r3,) = [q for q in info["processes"] if q["role"] == "robot" and q["robot"] == 3]
    os.kill(r3["pid"], signal.SIGKILL)
    assert p.wait_line(lambda l: "robot3: respawned (1 of 2)" in l, timeout=30), p.output()
    rc = p.wait(timeout=25.0 + 120)
    text = p.output()
    info = json.loads((out / "processes.json").read_text())
    pids = [pid for q in info["processes"] for pid in q["pids"]]
    assert [q for q in pids if pid_alive(q)] == []
    (r3,) = [q for q in info["processes"] if q["role"] == "robot" and q["robot"] == 3]
    assert len(r3["pids"]) == 2, r3
    assert rc == 1, text                       # respawned, but an unplanned death all the same
    m = json.loads((out / "metrics.json").read_text())
    assert m["complete"] is False and "child died: robot3 (SIGKILL), respawned" in m["incomplete_reason"]
    (e,) = m["launch"]["exits"]
    assert e["process"] == "robot3" and e["signal"] == "SIGKILL" and e["respawned"] is True
    ev = [q["what"] for q in m["launch"]["events"] if q["process"] == "robot3"]
    assert any(w.startswith("respawned (1 of 2)") for w in ev) and \
        any("after its restart" in w for w in ev), ev
    log3 = (out / "logs" / "robot3.log").read_text()
    assert log3.count("READY robot 3") == 2
    assert m["sim_time"] >= 25.0 - 0.1 and m["collisions"] == 0
    # back in its slot at the end (formation error from the leader's true pose)
    from formation.metrics import formation_errors
    from formation.report import grid_from_rows, read_trajectory_csv
    from formation.scenario import load
    s = load(scn)
    err = formation_errors(s, grid_from_rows(read_trajectory_csv(out / "trajectory.csv"), [1, 2, 3]))[3]
    assert np.all(err[-100:] < 0.1), err[-100:].max()
    # its records: both segments (the first up to the kill, the respawn's from its join)
    assert (out / "robot3.mcap").exists() and (out / "robot3.1.mcap").exists()
    print(f"\n--respawn: robot 3 SIGKILLed past t=5, respawned; rc {rc}; final formation error "
          f"{err[-1]:.3f} m (max over the last second {err[-100:].max():.3f}); "
          f"formation error rms {m['robots']['3']['formation_error_rms']:.3f} m; events {ev}")
