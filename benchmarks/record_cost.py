"""The cost of streaming records: robot-process CPU and overruns with and without the MCAP
stream, ``python -m benchmarks.record_cost [--duration S] [--pairs N] [--speed X]``.

Runs ``formation launch`` of paper-static (shortened to --duration) in pairs, back to back,
with the robots' stream on and off (``formation robot --no-records``; the plant streams
in both), alternating which goes first, and prints per robot: the loop thread's CPU per
tick, the process's CPU per scenario second, overruns, and exec p50/p99 (wall ms).
Shared machines are noisy: compare within a pair.
"""
from __future__ import annotations

import argparse
import json
import re
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _scenario(tmp: Path, duration: float) -> Path:
    src = (ROOT / "scenarios/paper-static.toml").read_text()
    src = re.sub(r"(?m)^duration = .*$", f"duration = {duration}", src, count=1)
    p = tmp / "record-cost.toml"
    p.write_text(src)
    return p


def _run(scn: Path, out: Path, speed: float, stream: bool) -> dict:
    from formation.launch import launch
    rc = launch(str(scn), out, speed=speed, figures=False, quiet=True,
                extra_robot_args=[] if stream else ["--no-records"])
    rows = {}
    for f in sorted(out.glob("timing-robot*.json")):
        tm = json.loads(f.read_text())
        loop = tm.get("loop") or {}
        ticks = loop.get("ticks") or 0
        rows[tm["robot"]] = {
            "loop_cpu_us_per_tick": (tm.get("loop_cpu_s") or 0) / max(1, ticks) * 1e6,
            "cpu_s": tm.get("cpu_s"), "ticks": ticks, "overruns": loop.get("overruns"),
            "exec_p50_ms": (loop.get("exec_ms") or {}).get("p50"),
            "exec_p99_ms": (loop.get("exec_ms") or {}).get("p99"),
            "messages": (tm.get("records") or {}).get("messages", 0)}
    return {"rc": rc, "robots": rows}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.record_cost", description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--pairs", type=int, default=1)
    ap.add_argument("--speed", type=float, default=1.0)
    ap.add_argument("--out", default=None, help="write the figures as JSON here")
    a = ap.parse_args(argv)
    results = []
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        scn = _scenario(tmp, a.duration)
        for i in range(a.pairs):
            for stream in ((True, False) if i % 2 == 0 else (False, True)):
                r = _run(scn, tmp / f"run{i}-{int(stream)}", a.speed, stream)
                r.update(pair=i, stream=stream)
                results.append(r)
                print(f"pair {i} stream {'on ' if stream else 'off'} rc {r['rc']}", file=sys.stderr)
    print(f"{'pair':>4} {'stream':>6} {'robot':>5} {'loop CPU us/tick':>16} {'process CPU s':>13} "
          f"{'ticks':>6} {'overruns':>8} {'exec p50 ms':>11} {'exec p99 ms':>11} {'messages':>8}")
    for r in results:
        for rid, v in sorted(r["robots"].items()):
            print(f"{r['pair']:>4} {'on' if r['stream'] else 'off':>6} {rid:>5} "
                  f"{v['loop_cpu_us_per_tick']:>16.1f} {v['cpu_s']:>13.2f} {v['ticks']:>6} "
                  f"{v['overruns']:>8} {v['exec_p50_ms']:>11.3f} {v['exec_p99_ms']:>11.3f} {v['messages']:>8}")
    on = [v for r in results if r["stream"] for v in r["robots"].values()]
    off = [v for r in results if not r["stream"] for v in r["robots"].values()]
    if on and off:
        mean = lambda xs, k: sum(x[k] for x in xs) / len(xs)       # noqa: E731
        print(f"loop CPU per tick: on {mean(on, 'loop_cpu_us_per_tick'):.1f} us, off "
              f"{mean(off, 'loop_cpu_us_per_tick'):.1f} us ({mean(on, 'loop_cpu_us_per_tick') - mean(off, 'loop_cpu_us_per_tick'):+.1f} us); "
              f"overruns on {sum(v['overruns'] or 0 for v in on)}, off {sum(v['overruns'] or 0 for v in off)}")
    if a.out:
        Path(a.out).write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
