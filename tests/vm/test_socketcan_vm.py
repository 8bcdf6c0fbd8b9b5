"""The stack over real SocketCAN (vcan) in a Linux VM (tests/vm/vm.py), a link taken down
mid-run, and (FORMATION_VM_FULL=1) the same run on the loopback fallback bus in a second boot
of the same image, compared (issue 17).

It runs the SocketCAN boot (FORMATION_VM=0 leaves it out): tests/vm/guest.py's socketcan
and errors steps write their results to the boot's output share, and this side decodes and
asserts.  The fallback boot (udp and
bench steps) takes as long again, which CI's 25 minutes do not have; run it with
FORMATION_VM_FULL=1 (its figures are in the README).  The VM needs the Debian packages
.ci/run installs (qemu-system-x86, linux-image-amd64, busybox-static, can-utils); without
them, or with FORMATION_VM=0, the test skips with one line saying why.  A VM that is there
but fails to boot, or a guest step that fails, is a failure, not a skip.  make.py runs it
beside the in-process tests, which then run in the background (SCHED_IDLE, nice 19, in an
autogroup at nice 19: make.py).

Speed: FORMATION_VM_SPEED (default 0.03x: 333 ms of wall time per tick; in CI beside the
in-process tests the robots' tick exec p99 was 31-49 ms, the README's SocketCAN section).
FORMATION_VM_SMP (default 2) emulated CPUs per boot, FORMATION_VM_PARALLEL=1 runs the two
boots side by side, FORMATION_VM_TIMEOUT (1200 s), FORMATION_VM_ECHO=1 shows the consoles
live, FORMATION_VM_REUSE=DIR asserts on the output of an earlier run (DIR/<boot>/guest.json)
instead of booting.
"""
from __future__ import annotations

import functools
import json
import os
import re
import sys
from collections import defaultdict
from pathlib import Path

import cantools
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import vm  # noqa: E402

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parents[2]
SCENARIO = ROOT / "tests" / "vm" / "vm-short.toml"
SPEED = float(os.environ.get("FORMATION_VM_SPEED", "0.03"))
TIMEOUT = float(os.environ.get("FORMATION_VM_TIMEOUT", "1200"))
SMP = int(os.environ.get("FORMATION_VM_SMP", "2"))     # per boot
MEM = int(os.environ.get("FORMATION_VM_MEM", "2048"))  # MB; tmpfs /tmp and /dev/shm live in it
QUANTUM = 1e-3                  # m, the Pose frame's position resolution (as tests/stack)
DB = cantools.database.load_file(str(ROOT / "protocol" / "formation.dbc"))
CYCLIC = ("Set_Input_Torque", "Get_Encoder_Estimates")
LINE = re.compile(r"\((\d+\.\d+)\)\s+(\S+)\s+([0-9A-Fa-f]+)#([0-9A-Fa-f]*)")


def decode_log(path: Path) -> list[tuple[float, str, int, str, dict]]:
    """(wall time, channel, node or robot id, DBC message name, signals) per frame of a
    candump -l log (also the launcher's python-can logs, the same format)."""
    out = []
    for line in path.read_text().splitlines():
        m = LINE.match(line.strip())
        if not m:
            continue
        t, ch, arb, data = float(m.group(1)), m.group(2), int(m.group(3), 16), bytes.fromhex(m.group(4))
        if arb >= 0x700:
            frame_id, who = arb & ~0x1F, arb & 0x1F
        else:
            frame_id, who = arb & 0x1F, arb >> 5
        msg = DB.get_message_by_frame_id(frame_id)
        out.append((t, ch, who, msg.name, msg.decode(data, decode_choices=False)))
    return out


def rates(frames, speed: float) -> dict[tuple[int, str], dict]:
    """Per (node, message): count, and the rate in scenario Hz over its active span and from
    the median spacing."""
    by = defaultdict(list)
    for t, _, who, name, _ in frames:
        by[(who, name)].append(t)
    res = {}
    for k, ts in by.items():
        ts = np.asarray(ts)
        span = (ts[-1] - ts[0]) * speed
        med = float(np.median(np.diff(ts))) * speed if len(ts) > 2 else float("nan")
        res[k] = {"n": len(ts), "span_hz": (len(ts) - 1) / span if span > 0 else float("nan"),
                  "median_hz": 1.0 / med if med > 0 else float("nan")}
    return res


@functools.lru_cache(maxsize=None)
def simulate() -> dict:
    """`formation simulate`'s metrics of the scenario (once: both comparisons use them)."""
    from formation import sim
    from formation.metrics import compute_metrics
    from formation.scenario import load
    scn = load(SCENARIO)
    r = sim.run(scn)
    return compute_metrics(scn, r.cols, r.wall_time)


def close_to_simulate(m: dict, simm: dict, robots) -> list[str]:
    bad = []
    for r in robots:
        a, b = m["robots"][str(r.id)], simm["robots"][str(r.id)]
        for k in (("rmse_x", "rmse_y") if r.role == "leader" else ("formation_error_rms",)):
            if a[k] > 1.5 * b[k] and a[k] - b[k] > QUANTUM:
                bad.append(f"robot {r.id} {k}: {a[k]:.3g} > 1.5 x simulate {b[k]:.3g}")
    return bad


OFF = os.environ.get("FORMATION_VM", "1") != "1"
FULL = os.environ.get("FORMATION_VM_FULL") == "1"
REUSE = os.environ.get("FORMATION_VM_REUSE")
INSTALL_WAIT = 900.0            # s: .ci/run installs the VM packages while the venv is built


def _wait_for_install() -> None:
    """Until .ci/run's background install of the VM packages is over (its flag file gone)."""
    flag = os.environ.get("FORMATION_VM_PENDING")
    if not flag:
        return
    import time
    deadline = time.monotonic() + INSTALL_WAIT
    while os.path.exists(flag) and time.monotonic() < deadline:
        time.sleep(1.0)


# One VM boot per run, so that neither run inherits what the other left in the guest.
BOOTS = {"socketcan": "socketcan,errors", **({"udp": "udp,bench"} if FULL else {})}
NOT_FULL = "the fallback-bus boot is FORMATION_VM_FULL=1 (as long again as the SocketCAN boot)"
PARALLEL = os.environ.get("FORMATION_VM_PARALLEL", "0") == "1"


def _boot(name: str, steps: str, out: Path, ver: str) -> dict:
    cmd = f"{sys.executable} tests/vm/guest.py $VM_OUT --speed {SPEED!r} --steps {steps}"
    echo = sys.stderr if os.environ.get("FORMATION_VM_ECHO") == "1" else None  # the console, live
    rc, console = vm.run(cmd, out=out, timeout=TIMEOUT, smp=SMP, mem=MEM, echo=echo, cwd=ROOT)
    (out / "console.log").write_text(console)
    assert rc == 0, (f"VM {name} (kernel {ver}) exit {rc}:\n"
                     + "\n".join(console.splitlines()[-60:]))
    g = json.loads((out / "guest.json").read_text())
    g["_out"] = {k: out for k in steps.split(",")}
    return g


def _reused(name: str, out: Path) -> dict:
    g = json.loads((out / "guest.json").read_text())
    g["_out"] = {k: out for k in BOOTS[name].split(",")}
    return g


@pytest.fixture(scope="module")
def guest(tmp_path_factory):
    if OFF:
        pytest.skip("FORMATION_VM=0: the SocketCAN VM test is left out")
    if REUSE:
        boots = {n: _reused(n, Path(REUSE) / n) for n in BOOTS}
    else:
        _wait_for_install()
        try:
            ver, *_ = vm.find_setup()
        except vm.Unavailable as e:
            pytest.skip(f"no VM on this machine: {e}")
        root = tmp_path_factory.mktemp("vm")
        outs = {name: root / name for name in BOOTS}
        if PARALLEL and len(BOOTS) > 1:
            from concurrent.futures import ThreadPoolExecutor
            with ThreadPoolExecutor(len(BOOTS)) as ex:
                futs = {n: ex.submit(_boot, n, st, outs[n], ver) for n, st in BOOTS.items()}
                boots = {n: f.result() for n, f in futs.items()}
        else:
            boots = {n: _boot(n, st, outs[n], ver) for n, st in BOOTS.items()}
    g = dict(boots["socketcan"])
    if "udp" in boots:
        for k in ("udp", "bench", "before_udp"):
            if k in boots["udp"]:
                g[k] = boots["udp"][k]
        g["step_wall"] = {**boots["socketcan"]["step_wall"], **boots["udp"]["step_wall"]}
        g["_out"] = {**boots["socketcan"]["_out"], **boots["udp"]["_out"]}
    return g


def _why(res: dict) -> str:
    tail = "\n".join(res["output_tail"])
    if "overload" in tail or "envelope" in tail:
        tail += (f"\n-> the emulated CPU did not hold {SPEED}x (robots overloaded or stalled "
                 "past their envelope): a machine busy with other work, or slower than CI's; "
                 "a lower FORMATION_VM_SPEED lowers the load (and lengthens the wall time)")
    return tail


def _metrics(g, name) -> dict:
    return json.loads((g["_out"][name] / name / "run" / "metrics.json").read_text())


def test_missing_vcan_channel_is_one_line_in_the_vm(guest):
    e = guest["error_missing_channel"]
    lines = e["stderr"].strip().splitlines()
    assert e["rc"] == 2 and len(lines) == 1, e
    assert "vcan9" in lines[0] and "docker/vcan-setup.sh up 9" in lines[0], lines
    assert "no such network interface" in lines[0]


def test_vcan_setup_script(guest):
    assert guest["vcan_setup"]["rc"] == 0, guest["vcan_setup"]
    assert guest["vcan_setup"]["stdout"].split() == ["vcan1", "up", "vcan2", "up", "vcan3", "up"]
    assert guest["vcan_check"]["rc"] == 0 and guest["vcan_check"]["stdout"].strip() == "ok"


def _compared(scn, guest):
    return [r for r in scn.robots if r.id != guest["fault_robot"]]


# what a robot and the plant put on a robot's link, per axis node (2 id, 2 id + 1) and per
# robot (the plant's localisation Pose, the robot's Robot_Status)
AXIS_KINDS = {"Heartbeat", "Set_Axis_State", "Set_Controller_Mode", "Clear_Errors",
              "Get_Encoder_Estimates", "Set_Input_Torque"}
ROBOT_KINDS = {"Pose", "Robot_Status"}


def _check_run(guest, name: str, simm: dict, scn) -> dict:
    res = guest[name]
    assert res["rc"] == 0, _why(res)
    m = _metrics(guest, name)
    assert m["complete"], m.get("incomplete_reason")
    assert m["collisions"] == 0 and m["envelope_violations"] == 0
    leader = scn.leaders[0].id
    assert m["robots"][str(leader)]["reached_goal"], m["robots"][str(leader)]
    bad = close_to_simulate(m, simm, _compared(scn, guest))
    # the run's overruns and exec times say whether the emulated CPU held the rate
    assert bad == [], f"{name}: {bad}\n{_summary(name, m, simm, scn, guest)}"
    return m


def _summary(name: str, m: dict, simm: dict, scn, guest) -> str:
    leader = str(scn.leaders[0].id)
    fol = [r.id for r in _compared(scn, guest) if r.role == "follower"]
    lr = m["launch"]["robots"]
    return (f"  {name}: overruns {m['launch']['overruns_total']}, leader at goal "
            f"{m['robots'][leader]['time_to_goal']} (simulate {simm['robots'][leader]['time_to_goal']}), "
            f"leader rmse x/y {m['robots'][leader]['rmse_x']:.2g}/{m['robots'][leader]['rmse_y']:.2g}, "
            "follower formation error rms "
            + ", ".join(f"{m['robots'][str(f)]['formation_error_rms']:.4f}" for f in fol)
            + " (simulate " + ", ".join(f"{simm['robots'][str(f)]['formation_error_rms']:.4f}" for f in fol)
            + "), robot exec p50 / p99 ms " + ", ".join(
                f"{lr[str(r.id)]['exec_ms']['p50']:.1f} / {lr[str(r.id)]['exec_ms']['p99']:.1f}"
                for r in scn.robots if (lr.get(str(r.id)) or {}).get("exec_ms")))


def test_stack_over_socketcan_matches_simulate(guest):
    """Robots 1 and 2 (robot 3's link goes down mid-run: see below) against `formation
    simulate`; the frames of every axis on the wire, from can-utils' candump."""
    from formation.scenario import load
    scn = load(SCENARIO)
    simm = simulate()
    m = _check_run(guest, "socketcan", simm, scn)
    rate = scn.control["rate_hz"]
    sc = decode_log(guest["_out"]["socketcan"] / guest["socketcan"]["candump"])
    assert {f[1] for f in sc} == {f"vcan{r.id}" for r in scn.robots}
    kinds = {(who, name) for _, _, who, name, _ in sc}
    r_sc = rates(sc, SPEED)
    report = []
    for r in scn.robots:
        missing = {k for k in ROBOT_KINDS if (r.id, k) not in kinds}
        assert not missing, f"robot {r.id}: no {sorted(missing)} on vcan{r.id}"
        for node in (2 * r.id, 2 * r.id + 1):
            missing = {k for k in AXIS_KINDS if (node, k) not in kinds}
            assert not missing, f"robot {r.id} node {node}: no {sorted(missing)} on vcan{r.id}"
            for kind in CYCLIC:
                a = r_sc[(node, kind)]
                report.append(f"node {node} {kind}: {a['median_hz']:.1f} Hz median, "
                              f"{a['span_hz']:.1f} Hz over its span ({a['n']} frames)")
                # every axis at the control rate on the wire (candump: kernel timestamps)
                assert abs(a["median_hz"] - rate) < 0.1 * rate, report[-1]
                if r in _compared(scn, guest):
                    assert a["span_hz"] > 0.8 * rate, report[-1]
    print(f"\nVM at {SPEED}x, {SMP} CPUs, kernel {guest['kernel']}, step wall s {guest['step_wall']}:")
    print(_summary("socketcan", m, simm, scn, guest))
    print("  " + "\n  ".join(report))


def test_socketcan_and_fallback_agree(guest):
    """The same scenario and speed on the loopback fallback bus, in its own boot of the same
    image: the same metrics (within the launch-vs-simulate tolerance), frame kinds and counts."""
    if "udp" not in guest:
        pytest.skip(NOT_FULL)
    from formation.scenario import load
    scn = load(SCENARIO)
    simm = simulate()
    # the SocketCAN run is checked by test_stack_over_socketcan_matches_simulate
    summary = {"socketcan": _metrics(guest, "socketcan"), "udp": _check_run(guest, "udp", simm, scn)}
    # the frames: real candump on vcan, the launcher's logger on the fallback
    sc = decode_log(guest["_out"]["socketcan"] / guest["socketcan"]["candump"])
    udp = [f for r in scn.robots
           for f in decode_log(guest["_out"]["udp"] / "udp" / "run" / f"can-robot{r.id}.log")]
    kinds_sc = {(who, name) for _, _, who, name, _ in sc}
    kinds_udp = {(who, name) for _, _, who, name, _ in udp}
    assert kinds_sc == kinds_udp, (kinds_sc ^ kinds_udp)
    r_sc, r_udp = rates(sc, SPEED), rates(udp, SPEED)
    report = []
    for r in _compared(scn, guest):
        for node in (2 * r.id, 2 * r.id + 1):
            for kind in CYCLIC:
                a, b = r_sc[(node, kind)], r_udp[(node, kind)]
                report.append(f"node {node} {kind}: socketcan {a['median_hz']:.1f} Hz "
                              f"({a['n']} frames), fallback {b['median_hz']:.1f} Hz ({b['n']})")
                # the fallback's log has the launcher's receive times (a Python thread that
                # takes frames in bursts), so the count is compared, not the spacing
                assert abs(a["n"] - b["n"]) < 0.15 * max(a["n"], b["n"]), report[-1]
    print(f"\nVM at {SPEED}x, {SMP} CPUs, kernel {guest['kernel']}, step wall s {guest['step_wall']}:")
    for name, m in summary.items():
        print(_summary(name, m, simm, scn, guest))
    print("  " + "\n  ".join(report))


def test_cost_per_frame_of_each_bus(guest):
    if "bench" not in guest:
        pytest.skip(NOT_FULL)
    b = guest["bench"]
    for bus in ("socketcan", "formation_udp"):
        for path in ("message", "raw"):
            r = b[f"{bus} {path}"]
            assert r["received"] == r["frames"], (bus, path, r)
    print("\nper frame (send + receive, one process, in the VM, best round): "
          + ", ".join(f"{k} {v['wall_us_per_frame']:.0f} us wall / {v['cpu_us_per_frame']:.0f} us CPU"
                      for k, v in b.items()))


def test_link_down_holds_that_robot_only(guest):
    from formation.scenario import load
    scn = load(SCENARIO)
    f = guest["socketcan"]
    down = guest["fault_robot"]
    assert "fault_at" in f and f["fault_cmd_rc"] == 0, "\n".join(f["output_tail"])
    m = _metrics(guest, "socketcan")
    changes = f.get("status_changes", [])
    hold = [c for c in changes if c["robot"] == down and c["mode"] == "hold"
            and c["reason"] == "feedback silent"]
    assert hold, changes
    # the others: no CAN-side hold (feedback, fix, axes), no fault, halt or overload; a
    # leader-liveliness hold is Zenoh's 1 s lease against a VM stall, not the link (reported)
    others = [c for c in changes if c["robot"] != down]
    blips = [c for c in others if c["mode"] == "hold" and c["reason"].startswith("leader")]
    assert not [c for c in others if c["mode"] in ("fault", "halted", "overload")
                or (c["mode"] == "hold" and c not in blips)], others
    assert m["launch"].get("exits", []) == [], m["launch"].get("exits")
    cnt = {r.id: (m["launch"]["robots"][str(r.id)]["counters"] or {}) for r in scn.robots}
    assert cnt[down].get("hold_ticks", 0) > 0, cnt[down]
    assert all(cnt[r.id].get("hold_ticks", 0) == 0 for r in _compared(scn, guest)), cnt
    # candump (-D) went on on the other links; vcan3 fell silent at the fault
    frames = decode_log(guest["_out"]["socketcan"] / f["candump"])
    last = {c: max(t for t, ch, *_ in frames if ch == c) for c in {fr[1] for fr in frames}}
    for r in _compared(scn, guest):
        assert last[f"vcan{r.id}"] - last[f"vcan{down}"] > 1.0 / SPEED, last   # > 1 s of clock
    lat = hold[0]["clock"] - f["fault_clock"] if "fault_clock" in f else float("nan")
    print(f"\nvcan{down} down at t={f['fault_at']:.1f} s: robot {down} {hold[0]['mode']} "
          f"{lat:.2f} s of clock later "
          f"({hold[0]['reason']}), {cnt[down]['hold_ticks']} hold ticks; the others: no CAN hold "
          f"({len(blips)} leader-liveliness blips), "
          f"frames on vcan1 for {(last['vcan1'] - last[f'vcan{down}']) * SPEED:.1f} s of clock "
          "after vcan3's last")
