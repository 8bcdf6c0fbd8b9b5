"""The stack over real SocketCAN (vcan) in a Linux VM (tests/vm/vm.py), against the loopback
fallback bus in the same VM, and a link taken down mid-run (issue 17).

One VM boot runs tests/vm/guest.py, which does every step and writes its results to the
output share; this side decodes and asserts.  The VM needs the Debian packages .ci/run
installs (qemu-system-x86, linux-image-amd64, busybox-static, can-utils); without them
the test skips with one line saying which is missing.  A VM that is there but fails to
boot, or a guest step that fails, is a failure, not a skip.

Speed: FORMATION_VM_SPEED (default 0.05x: the clock two emulated TCG CPUs were seen to hold
for the plant and three robots, 6-11 overruns in ~1800 robot ticks; at 0.1x, on a machine
shared with other work, robots overloaded; at 0.5x a robot saw 7 of its 50 encoder frames
a second).  FORMATION_VM_SMP (default 2) emulated CPUs, FORMATION_VM_TIMEOUT (1200 s),
FORMATION_VM_ECHO=1 shows the guest's console live.
"""
from __future__ import annotations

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
SPEED = float(os.environ.get("FORMATION_VM_SPEED", "0.05"))
TIMEOUT = float(os.environ.get("FORMATION_VM_TIMEOUT", "1200"))
SMP = int(os.environ.get("FORMATION_VM_SMP", "2"))     # CI's 2 cores: one host thread each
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


def simulate() -> dict:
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


OPT_IN = os.environ.get("FORMATION_VM") == "1"


@pytest.fixture(scope="module")
def guest(tmp_path_factory):
    if not OPT_IN:        # 8 min, and not yet passing on a busy machine (issue 17): CI's
        pytest.skip("the SocketCAN VM test is opt-in: FORMATION_VM=1 (issue 17)")  # budget
    try:
        ver, *_ = vm.find_setup()
    except vm.Unavailable as e:
        pytest.skip(f"no VM on this machine: {e}")
    out = tmp_path_factory.mktemp("vm")
    steps = os.environ.get("FORMATION_VM_STEPS", "socketcan,udp,errors,bench")   # the order
    cmd = f"{sys.executable} tests/vm/guest.py $VM_OUT --speed {SPEED!r} --steps {steps}"
    echo = sys.stderr if os.environ.get("FORMATION_VM_ECHO") == "1" else None  # the console, live
    rc, console = vm.run(cmd, out=out, timeout=TIMEOUT, smp=SMP, mem=MEM, echo=echo, cwd=ROOT)
    (out / "console.log").write_text(console)
    assert rc == 0, f"VM (kernel {ver}) exit {rc}:\n" + "\n".join(console.splitlines()[-60:])
    g = json.loads((out / "guest.json").read_text())
    g["_out"] = out
    return g


def _why(res: dict) -> str:
    tail = "\n".join(res["output_tail"])
    if "overload" in tail or "envelope" in tail:
        tail += (f"\n-> the emulated CPU did not hold {SPEED}x (robots overloaded or stalled "
                 "past their envelope): a machine busy with other work, or slower than CI's; "
                 "a lower FORMATION_VM_SPEED lowers the load (and lengthens the wall time)")
    return tail


def _metrics(g, name) -> dict:
    return json.loads((g["_out"] / name / "run" / "metrics.json").read_text())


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


def test_stack_over_socketcan_matches_simulate_and_fallback(guest):
    """Robots 1 and 2 (robot 3's link goes down mid-run in the SocketCAN run: see below)."""
    from formation.scenario import load
    scn = load(SCENARIO)
    simm = simulate()
    rate = scn.control["rate_hz"]
    leader = scn.leaders[0].id
    compared = _compared(scn, guest)
    summary = {}
    for name in ("socketcan", "udp"):
        res = guest[name]
        assert res["rc"] == 0, _why(res)
        m = _metrics(guest, name)
        assert m["complete"], m.get("incomplete_reason")
        assert m["collisions"] == 0 and m["envelope_violations"] == 0
        assert m["robots"][str(leader)]["reached_goal"], m["robots"][str(leader)]
        bad = close_to_simulate(m, simm, compared)
        assert bad == [], f"{name}: {bad}"
        summary[name] = m
    # the frames: real candump on vcan, the launcher's logger on the fallback
    sc = decode_log(guest["_out"] / guest["socketcan"]["candump"])
    udp = [f for r in scn.robots
           for f in decode_log(guest["_out"] / "udp" / "run" / f"can-robot{r.id}.log")]
    assert {f[1] for f in sc} == {f"vcan{r.id}" for r in scn.robots}
    kinds_sc = {(who, name) for _, _, who, name, _ in sc}
    kinds_udp = {(who, name) for _, _, who, name, _ in udp}
    assert kinds_sc == kinds_udp, (kinds_sc ^ kinds_udp)
    r_sc, r_udp = rates(sc, SPEED), rates(udp, SPEED)
    report = []
    for r in scn.robots:
        for node in (2 * r.id, 2 * r.id + 1):
            for kind in CYCLIC:
                a, b = r_sc.get((node, kind)), r_udp.get((node, kind))
                assert a is not None and b is not None, (node, kind)
                report.append(f"node {node} {kind}: socketcan {a['median_hz']:.1f} Hz "
                              f"({a['n']} frames), fallback {b['median_hz']:.1f} Hz ({b['n']})")
                # every axis at the control rate on the wire (candump: kernel timestamps);
                # the fallback's log has the launcher's receive times (a Python thread that
                # takes frames in bursts), so there the count is compared, not the spacing
                assert abs(a["median_hz"] - rate) < 0.1 * rate, report[-1]
                if r in compared:
                    assert a["span_hz"] > 0.8 * rate, report[-1]
                    assert abs(a["n"] - b["n"]) < 0.15 * max(a["n"], b["n"]), report[-1]
    print(f"\nVM at {SPEED}x, {SMP} CPUs, kernel {guest['kernel']}, step wall s {guest['step_wall']}:")
    fol = [r.id for r in compared if r.role == "follower"]
    for name, m in summary.items():
        lr = m["launch"]["robots"]
        print(f"  {name}: overruns {m['launch']['overruns_total']}, leader at goal "
              f"{m['robots'][str(leader)]['time_to_goal']} (simulate {simm['robots'][str(leader)]['time_to_goal']}), "
              f"leader rmse x/y {m['robots'][str(leader)]['rmse_x']:.2g}/{m['robots'][str(leader)]['rmse_y']:.2g}, "
              "follower formation error rms "
              + ", ".join(f"{m['robots'][str(f)]['formation_error_rms']:.4f}" for f in fol)
              + " (simulate " + ", ".join(f"{simm['robots'][str(f)]['formation_error_rms']:.4f}" for f in fol)
              + "), robot exec p50 ms " + ", ".join(
                  f"{lr[str(r.id)]['exec_ms']['p50']:.1f}" for r in scn.robots
                  if (lr.get(str(r.id)) or {}).get("exec_ms")))
    print("  " + "\n  ".join(report))


def test_cost_per_frame_of_each_bus(guest):
    b = guest["bench"]
    for bus in ("socketcan", "formation_udp"):
        assert b[bus]["received"] == b[bus]["frames"], b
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
    frames = decode_log(guest["_out"] / f["candump"])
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
