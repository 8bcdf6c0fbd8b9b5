"""The scenario's [link] and [[outages]] on the followers' leader-pose links in the robot
processes (formation.core.link.Link, seeded scn.seed * 1009 + robot id as in the
simulator): a short gap is held through, a long one ends in a controlled stop once the
newest sample is older than the staleness limit, and the follower rejoins when fresh
samples return.  And the issue's link case through `formation launch`."""
import json
import re

import numpy as np
import pytest

from fault_helpers import SPEED, Stack, first_time, formation_error, safety, scenario
from stack_helpers import ROOT, formation_cmd
from stack_helpers import SPEED as LAUNCH_SPEED          # FORMATION_TEST_SPEED, default 2

pytestmark = pytest.mark.slow


def test_short_gap_held_long_gap_stops_and_rejoins(procs, tmp_path):
    g0, short, long_ = 3.0, 0.3, 2.0
    s = Stack(procs, tmp_path, scenario(tmp_path, f"""
[link]
latency = 0.05
jitter = 0.01

[[outages]]
robot = 2
start = {g0}
duration = {short}

[[outages]]
robot = 3
start = {g0}
duration = {long_}
"""))
    try:
        s.start(run_until=1.0)
        limit = s.scn.follower["staleness_limit"]
        mono, st = s.wait_status(3, lambda st: st.reason == "leader stale", timeout=g0 / SPEED + 10)
        t_stale = st.stamp - s.t0
        _, back = s.wait_status(3, lambda st: st.mode == "run" and st.reason == "", 10, after=mono)
        t_back = back.stamp - s.t0
        s.wait_time(g0 + long_ + 8.0, timeout=12 / SPEED + 10)
        statuses2 = [st for _, st in s.status[2] if st.stamp - s.t0 <= g0 + long_ + 8.0]
        c2, c3 = s.latest_status(2).counters, s.latest_status(3).counters
        rcs = s.stop()
    finally:
        s.close()
    assert set(rcs.values()) == {0}, rcs
    t, state, tau, ids = s.plant_record()
    fe = formation_error(s.scn, state, ids)
    sf = safety(s.scn, state)
    i3 = ids.index(3)
    rest = (np.abs(state[:, i3, 3]) < 0.02) & (np.abs(state[:, i3, 4]) < 0.02)
    t_rest = first_time(t, rest, g0)
    end = g0 + long_
    rejoin = first_time(t, fe[3] < 0.1, end)
    gap_max2 = float(fe[2][(t >= g0) & (t < g0 + 2.0)].max())
    print(f"\noutage {short} s on robot 2: no hold, slot error max {gap_max2:.3f} m; outage {long_} s on "
          f"robot 3: stale {t_stale - g0:.3f} s after the gap start (limit {limit} s + latency 0.05), "
          f"at rest {t_rest - g0:.2f} s after it, running {t_back - end:.3f} s after the link is back, "
          f"in slot (< 0.1 m) {rejoin - end:.2f} s after; link counters 2: "
          f"{ {k: v for k, v in c2.items() if k.startswith(('link', 'leader'))} }, 3: "
          f"{ {k: v for k, v in c3.items() if k.startswith(('link', 'leader'))} }; {sf}")
    assert all(st.mode != "hold" for st in statuses2)
    assert gap_max2 < 0.05                                 # prediction holds the slot
    # the newest sample (sent at ~g0 - latency) is older than the limit at g0 - 0.05 + limit
    assert limit - 0.05 - 0.03 <= t_stale - g0 <= limit + 0.03
    assert t_rest - g0 <= limit + 1.5                      # controlled stop from 0.5 m/s
    assert 0.0 <= t_back - end <= 0.05 + 0.05              # first sample after the gap + latency
    assert rejoin - end <= 8.0
    assert c3["link_dropped"] >= long_ * 100 - 5 and c2["link_dropped"] >= short * 100 - 5
    assert sf["collisions"] == 0


def test_paper_static_with_latency_jitter_loss_in_launch(procs, tmp_path):
    """The issue's case: latency 0.1 s, jitter 0.02 s, drop 0.2 on every leader-pose link."""
    scn = tmp_path / "static-link.toml"
    src = (ROOT / "scenarios/paper-static.toml").read_text()     # its first 50 s: CI's time
    scn.write_text(re.sub(r"(?m)^duration = .*$", "duration = 50.0", src, count=1)
                   + "\n[link]\nlatency = 0.1\njitter = 0.02\ndrop = 0.2\n")
    out = tmp_path / "run"
    procs.watch(out)
    speed = LAUNCH_SPEED
    p = procs.start(formation_cmd("launch", scn, "--out", out, "--speed", speed, "--no-figures"))
    rc = p.wait(timeout=120 / speed + 120)
    assert rc == 0, p.output()
    m = json.loads((out / "metrics.json").read_text())
    rms = {rid: m["robots"][str(rid)]["formation_error_rms"] for rid in (2, 3)}
    tm = {rid: json.loads((out / f"timing-robot{rid}.json").read_text())["counters"] for rid in (2, 3)}
    drop = {rid: tm[rid]["link_dropped"] / tm[rid]["link_sent"] for rid in (2, 3)}
    print(f"\nlaunch paper-static, link 0.1 s / 0.02 s / 20 %: collisions {m['collisions']}, "
          f"formation error rms {rms}, link loss {drop}, leader "
          f"{m['robots']['1']['outcome']}, overruns {m['launch']['overruns_total']}")
    assert m["collisions"] == 0
    assert max(rms.values()) <= 0.2
    assert m["robots"]["1"]["outcome"] == "timeout"          # still on its way at 50 s
    for rid in (2, 3):
        assert 0.15 < drop[rid] < 0.25                      # the link really dropped 20 %
