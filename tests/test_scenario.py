"""Scenario validation: every mistake is one line naming the file and the key, exit 2."""
import subprocess
import sys
from pathlib import Path

import pytest

from formation.scenario import ScenarioError, load

ROOT = Path(__file__).resolve().parents[1]
BASE = (ROOT / "scenarios" / "paper-static.toml").read_text()


@pytest.mark.parametrize("name", ["paper-static", "paper-dynamic-slow", "paper-dynamic-fast",
                                  "trap"])
def test_shipped_scenarios_load(name):
    scn = load(ROOT / "scenarios" / f"{name}.toml")
    assert scn.name == name and scn.leaders


def test_dynamic_scenarios_add_the_moving_obstacle():
    slow = load(ROOT / "scenarios" / "paper-dynamic-slow.toml")
    fast = load(ROOT / "scenarios" / "paper-dynamic-fast.toml")
    assert [o.velocity for o in slow.obstacles if o.moving] == [(0.2, 0.0)]
    assert [o.velocity for o in fast.obstacles if o.moving] == [(0.5, 0.0)]
    assert [o.center for o in fast.obstacles if o.moving] == [(3.0, 10.0)]


CASES = [
    (BASE.replace("rate_hz = 100", "rate_hz = 100\nrate = 3"), "control.rate: unknown key"),
    (BASE.replace("mass = 4.0", 'mass = "heavy"', 1), "robot.mass: expected a number"),
    (BASE.replace("leader = 1\nstart = [5.0, 3.0", "leader = 7\nstart = [5.0, 3.0"),
     "robots[1].leader: robot 7 does not exist"),
    (BASE.replace("leader = 1\nstart = [5.0, 3.0", "leader = 3\nstart = [5.0, 3.0")
         .replace("leader = 1\nstart = [3.0, 5.0", "leader = 2\nstart = [3.0, 5.0"),
     "cycle of leaders"),
    (BASE.replace("start = [5.0, 5.0, 0.7853981634]", "start = [12.0, 12.5, 0.0]"),
     "robots[0].start: robot 1 starts inside obstacles[1]"),
    (BASE.replace("duration = 120.0\n", ""), "scenario.duration: missing required key"),
    (BASE + "\n[wheels]\nsize = 1\n", "wheels: unknown section"),
    (BASE.replace("start = [5.0, 3.0, 0.7853981634]", "start = [5.0, 3.0]"),
     "robots[1].start: expected a list of 3 numbers"),
    ("[scenario\nname=1", "not valid TOML"),
]


@pytest.mark.parametrize("text,message", CASES)
def test_bad_scenarios_name_file_and_key(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ScenarioError) as e:
        load(path)
    assert str(path) in str(e.value) and message in str(e.value)
    assert "\n" not in str(e.value)


def test_cli_reports_one_line_and_exit_2(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text(CASES[2][0])
    p = subprocess.run([sys.executable, "-m", "formation.cli", "simulate", str(path),
                        "--out", str(tmp_path / "out")], capture_output=True, text=True)
    assert p.returncode == 2
    assert p.stderr.strip().splitlines()[-1].startswith("formation: error: ")
    assert "Traceback" not in p.stderr and "robot 7 does not exist" in p.stderr
    p = subprocess.run([sys.executable, "-m", "formation.cli", "simulate",
                        str(tmp_path / "missing.toml")], capture_output=True, text=True)
    assert p.returncode == 2 and "no such file" in p.stderr and "Traceback" not in p.stderr


# --- [[process_faults]] (executed by `formation launch`) ------------------------------------
def _pf(body: str) -> str:
    return BASE + "\n[[process_faults]]\n" + body + "\n"


PROCESS_FAULT_CASES = [
    (_pf('target = "robot 7"\nkind = "stop"\nat = 1.0\nduration = 2.0'),
     "process_faults[0].target: no robot 7"),
    (_pf('target = "motor 1"\nkind = "stop"\nat = 1.0\nduration = 2.0'),
     "process_faults[0].target: expected \"robot N\" or \"plant\""),
    (_pf('target = "plant"\nkind = "freeze"\nat = 1.0\nduration = 2.0'),
     "process_faults[0].kind: expected one of 'kill', 'stop', 'restart'"),
    (_pf('target = "robot 2"\nkind = "stop"\nat = -1.0\nduration = 2.0'),
     "process_faults[0].at: expected a number >= 0"),
    (_pf('target = "robot 2"\nkind = "kill"\nat = 120.0'),
     "process_faults[0].at: expected a time < the scenario duration 120 s"),
    (_pf('target = "robot 2"\nkind = "stop"\nat = 1.0'),
     "process_faults[0].duration: missing required key for kind = \"stop\""),
    (_pf('target = "plant"\nkind = "restart"\nat = 1.0\nduration = 0'),
     "process_faults[0].duration: expected a number > 0"),
    (_pf('target = "robot 2"\nkind = "kill"\nat = 1.0\nduration = 2.0'),
     "process_faults[0].duration: only kind = \"stop\" or \"restart\" has a duration"),
    (_pf('target = "robot 2"\nkind = "kill"\nat = 1.0\nwhen = 3'),
     "process_faults[0].when: unknown key"),
    (_pf('target = "robot 2"\nkind = "stop"\nat = 1.0\nduration = 5.0')
     + '\n[[process_faults]]\ntarget = "robot 2"\nkind = "kill"\nat = 3.0\n',
     "process_faults[1].at: robot 2 is still under process_faults[0] (until 6 s)"),
    ('process_faults = 3\n' + BASE, "process_faults: expected an array of tables"),
]


@pytest.mark.parametrize("text,message", PROCESS_FAULT_CASES)
def test_bad_process_faults_name_file_and_key(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ScenarioError) as e:
        load(path)
    assert str(path) in str(e.value) and message in str(e.value), str(e.value)
    assert "\n" not in str(e.value)


def test_process_faults_land_in_extra_as_a_tuple_of_dicts(tmp_path):
    path = tmp_path / "ok.toml"
    path.write_text(_pf('target = "robot2"\nkind = "stop"\nat = 5\nduration = 2')
                    + '\n[[process_faults]]\ntarget = "plant"\nkind = "kill"\nat = 9.5\n')
    pf = load(path).extra["process_faults"]
    assert pf == ({"target": "robot 2", "kind": "stop", "at": 5.0, "duration": 2.0},
                  {"target": "plant", "kind": "kill", "at": 9.5, "duration": None})
    assert load(ROOT / "scenarios" / "paper-static.toml").extra["process_faults"] == ()


def test_launch_rejects_bad_process_faults_in_one_line_exit_2(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text(PROCESS_FAULT_CASES[0][0])
    p = subprocess.run([sys.executable, "-m", "formation.cli", "launch", str(path),
                        "--out", str(tmp_path / "out")], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2, p.stderr
    err = p.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("formation: error: "), p.stderr
    assert f"{path}: process_faults[0].target: no robot 7" in err[0]
    assert not (tmp_path / "out").exists()                  # nothing was started
