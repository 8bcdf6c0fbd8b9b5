"""16 robot processes on a 2-core machine: each robot either holds its rate or stops in a
reported, controlled way; never a collision, never a robot beyond its limits.  Before
the overload monitor the same team had 2517 overruns in 14014 ticks, 3 collisions and a
robot at 12.95 m/s, and the launch exited 0."""
import json
import re

import pytest

from stack_helpers import ROOT, formation_cmd

pytestmark = pytest.mark.slow
HELD_SHARE = 0.10        # of a robot's ticks overrun, at most, for one that did not stop


def test_an_overloaded_team_stops_in_a_controlled_way(procs, tmp_path):
    src = (ROOT / "scenarios" / "two-chains-16.toml").read_text()
    scn = tmp_path / "t16.toml"
    scn.write_text(re.sub(r"(?m)^duration = .*$", "duration = 20.0", src, count=1))
    out = tmp_path / "run"
    procs.watch(out)
    p = procs.start(formation_cmd("launch", scn, "--out", out, "--no-figures"))
    rc = p.wait(timeout=240)
    m = json.loads((out / "metrics.json").read_text())
    log = "\n".join(p.lines)
    ticks = {rid: v.get("ticks") or 0 for rid, v in m["launch"]["robots"].items()}
    overruns = {rid: v.get("overruns") or 0 for rid, v in m["launch"]["robots"].items()}
    stopped = {rid for rid in ticks
               if "controlled stop: overload" in (out / "logs" / f"robot{rid}.log").read_text()}
    print(f"\n16 robots: rc {rc}, collisions {m['collisions']}, envelope violations "
          f"{m['envelope_violations']}, max speed "
          f"{max(r['max_speed'] for r in m['robots'].values()):.2f} m/s, overruns "
          f"{sum(overruns.values())} in {sum(ticks.values())} ticks, {len(stopped)} in overload")
    assert m["collisions"] == 0 and m["envelope_violations"] == 0
    assert rc == 0, log[-2000:]
    # held its rate, or stopped and said so.  "Held" is what the controller is built for:
    # the overload monitor lets random overruns well below its trip share pass, and the
    # skipped-tick scaling keeps a loop that misses a tenth of its ticks at random damped
    # (benchmarks.skipped_ticks); a robot that misses more must have stopped.
    for rid in ticks:
        assert rid in stopped or overruns[rid] <= HELD_SHARE * max(1, ticks[rid]), \
            (rid, overruns[rid], ticks[rid])
    from formation.capacity import estimate
    from formation.scenario import load
    if not estimate(load(scn), 1.0)["fits"]:          # warned before it started
        assert any("need about" in line for line in p.lines), log[-2000:]
