"""Success rate on worlds nobody drew (formation.worlds), in the lock-step simulator.

    python -m benchmarks.worlds [--families clutter,passage,...] [--seeds 0-49]
                                [--jobs 2] [--out results/worlds] [--chain-frame]

Per family: success (leader at its goal, every follower back in its slot, zero
collisions, no envelope violation), failures by cause (stalled / looping / timeout: the
leader not at its goal; obstacle or robot collision; follower not in its slot; envelope),
follower error to the commanded slot and to the nominal l-psi slot (median / p90 / max
over the worlds' per-follower medians and maxima), and time to goal against the
straight-line time at 0.5 m/s, and the worst ratio of a depth's formation error rms to
depth 1's (chains: string stability; in the chain frame with --chain-frame, which runs
every Agent with ``use_chain_frame``).  Writes ``worlds.json`` and ``failed.png`` (the
failed worlds' paths) in --out.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from formation import sim, worlds
from formation.metrics import chain_depths, compute_metrics, frame_errors
from formation.report import grid_from_rows

LOOP_WINDOW = 40.0      # s: the leader's last LOOP_WINDOW s decide stalled / looping / timeout


def cause(scn, cols, m: dict) -> str | None:
    """Why a run failed (None: it succeeded)."""
    if m["collisions_obstacle"]:
        return "obstacle collision"
    if m["collisions_robot"]:
        return "robot collision"
    if m["envelope_violations"]:
        return "envelope"
    lead = scn.leaders[0]
    r = m["robots"][str(lead.id)]
    if not r["reached_goal"] or r["final_distance_to_goal"] > scn.planner["goal_tolerance"]:
        g = grid_from_rows(cols)
        c = g.col(lead.id)
        t = g.t
        w = t >= t[-1] - LOOP_WINDOW
        x, y = g["x"][w, c], g["y"][w, c]
        path = float(np.sum(np.hypot(np.diff(x), np.diff(y))))
        net = math.hypot(x[-1] - x[0], y[-1] - y[0])
        d = np.hypot(g["x"][:, c] - lead.goal[0], g["y"][:, c] - lead.goal[1])
        if path < 1.0:
            return "stalled"
        if net < 0.4 * path or d[w][-1] > d[w][0] - 2.0:
            return "looping"
        return "timeout"
    for spec in scn.robots:
        if spec.role == "follower" and m["robots"][str(spec.id)].get("outcome") != "reached":
            return "follower not in slot"
    return None


def frame_depth_rms(scn, cols) -> dict[str, float]:
    """Per chain depth, the largest rms error in the chain frame (formation.metrics)."""
    depth = chain_depths(scn)
    out: dict[str, float] = {}
    for rid, e in frame_errors(scn, grid_from_rows(cols)).items():
        d = str(depth[rid])
        out[d] = max(out.get(d, 0.0), float(np.sqrt(np.mean(e * e))))
    return dict(sorted(out.items(), key=lambda kv: int(kv[0])))


def depth_ratio(rms: dict | None) -> float | None:
    """The largest rms of a depth over depth 1's (1.0 for a single level)."""
    if not rms or not rms.get("1"):
        return None
    return max(rms.values()) / rms["1"]


def run_world(job: tuple) -> dict:
    family, seed, chain_frame = (*job, False)[:3]
    scn = worlds.world(family, seed)
    r = sim.run(scn, configure=(lambda a: a.use_chain_frame()) if chain_frame else None)
    m = compute_metrics(scn, r.cols, r.wall_time, slots=r.slots)
    lead = scn.leaders[0]
    straight = math.dist(lead.start[:2], lead.goal) / 0.5
    fol = {k: v for k, v in m["robots"].items() if v["role"] == "follower"}
    frame_rms = frame_depth_rms(scn, r.cols)
    out = {"family": family, "seed": seed, "world": scn.name, "cause": cause(scn, r.cols, m),
           "wall_time": r.wall_time, "sim_time": r.sim_time,
           "time_to_goal": m["robots"][str(lead.id)]["time_to_goal"], "straight_time": straight,
           "final_distance_to_goal": m["robots"][str(lead.id)]["final_distance_to_goal"],
           "collisions": m["collisions"],
           "commanded_median": [v.get("slot_error_median") for v in fol.values()],
           "commanded_max": [v.get("slot_error_max") for v in fol.values()],
           "nominal_median": [v.get("formation_error_median") for v in fol.values()],
           "nominal_max": [v["formation_error_max"] for v in fol.values()],
           "depth_rms": m.get("formation_error_rms_by_depth"),
           "frame_depth_rms": frame_rms,
           "depth_ratio": depth_ratio(frame_rms if chain_frame
                                      else m.get("formation_error_rms_by_depth")),
           "outcomes": {k: v.get("outcome") for k, v in m["robots"].items()}}
    g = grid_from_rows(r.cols)
    step = max(1, len(g.t) // 400)
    out["path"] = {str(rid): [g["x"][::step, g.col(rid)].round(2).tolist(),
                              g["y"][::step, g.col(rid)].round(2).tolist()] for rid in g.ids}
    return out


def _stats(vals) -> dict:
    a = np.asarray([v for v in vals if v is not None], dtype=float)
    if not len(a):
        return {"median": None, "p90": None, "max": None}
    return {"median": float(np.median(a)), "p90": float(np.percentile(a, 90)), "max": float(a.max())}


def summary(results: list[dict]) -> dict:
    fams: dict[str, dict] = {}
    for fam in dict.fromkeys(r["family"] for r in results):
        rs = [r for r in results if r["family"] == fam]
        ok = [r for r in rs if r["cause"] is None]
        causes: dict[str, int] = {}
        for r in rs:
            if r["cause"]:
                causes[r["cause"]] = causes.get(r["cause"], 0) + 1
        ratio = [r["time_to_goal"] / r["straight_time"] for r in ok if r["time_to_goal"]]
        fams[fam] = {
            "worlds": len(rs), "succeeded": len(ok), "causes": causes,
            "collisions": sum(r["collisions"] for r in rs),
            "commanded_median": _stats(x for r in rs for x in r["commanded_median"]),
            "commanded_max": _stats(x for r in rs for x in r["commanded_max"]),
            "nominal_median": _stats(x for r in rs for x in r["nominal_median"]),
            "nominal_max": _stats(x for r in rs for x in r["nominal_max"]),
            "time_over_straight": _stats(ratio),
            "depth_ratio": _stats(r["depth_ratio"] for r in rs),
            "failed": [r["world"] for r in rs if r["cause"]],
        }
    return fams


def table(fams: dict) -> str:
    def f(v):
        return "-" if v is None else f"{v:.3f}"
    lines = [f"{'family':<8} {'success':>9} {'coll':>5}  {'cmd med/p90/max (m)':<22} "
             f"{'nominal med/p90 (m)':<20} {'t/straight':>10} {'depth/1':>7}  failures"]
    for fam, s in fams.items():
        c, nm = s["commanded_median"], s["nominal_median"]
        lines.append(f"{fam:<8} {s['succeeded']:>4}/{s['worlds']:<4} {s['collisions']:>5}  "
                     f"{f(c['median'])}/{f(c['p90'])}/{f(s['commanded_max']['max']):<10} "
                     f"{f(nm['median'])}/{f(nm['p90']):<13} "
                     f"{f(s['time_over_straight']['median']):>10} "
                     f"{f(s['depth_ratio']['max']):>7}  "
                     + (", ".join(f"{k} {v}" for k, v in s["causes"].items()) or "-"))
    return "\n".join(lines)


def failed_sheet(results: list[dict], path: Path) -> Path | None:
    bad = [r for r in results if r["cause"]]
    if not bad:
        return None
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle
    bad = bad[:24]
    cols = min(4, len(bad))
    rows = math.ceil(len(bad) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 4 * rows), squeeze=False)
    for ax, r in zip(axes.flat, bad):
        scn = worlds.world(r["family"], r["seed"])
        for o in scn.obstacles:
            ax.add_patch(Circle(o.center, o.radius, color="0.6" if not any(o.velocity) else "tab:orange"))
        for rid, (x, y) in r["path"].items():
            ax.plot(x, y, lw=0.8)
        g = scn.leaders[0].goal
        ax.plot(*g, "k*")
        ax.set_title(f"{r['world']}: {r['cause']}", fontsize=9)
        ax.set_aspect("equal")
    for ax in list(axes.flat)[len(bad):]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.worlds", description=__doc__.split("\n")[0])
    ap.add_argument("--families", default=",".join(worlds.FAMILIES))
    ap.add_argument("--seeds", default="0-49")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--out", default="results/worlds")
    ap.add_argument("--chain-frame", action="store_true",
                    help="every slot of a chain turned by its root leader (Agent.use_chain_frame)")
    a = ap.parse_args(argv)
    fams = [f.strip() for f in a.families.split(",") if f.strip()]
    bad = [f for f in fams if f not in worlds.FAMILIES]
    if bad:
        print(f"benchmarks.worlds: error: unknown family {bad[0]!r} (one of {', '.join(worlds.FAMILIES)})",
              file=sys.stderr)
        return 2
    try:
        seeds = worlds.parse_seeds(a.seeds)
    except ValueError as e:
        print(f"benchmarks.worlds: error: {e}", file=sys.stderr)
        return 2
    jobs = [(f, s, a.chain_frame) for f in fams for s in seeds]
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    results = []
    with ProcessPoolExecutor(max_workers=max(1, a.jobs)) as ex:
        for k, r in enumerate(ex.map(run_world, jobs, chunksize=1), 1):
            results.append(r)
            mark = "ok" if r["cause"] is None else r["cause"]
            print(f"\r  {k}/{len(jobs)} worlds ({time.perf_counter() - t0:.0f} s) {r['world']}: {mark:<24}",
                  end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    fam_sum = summary(results)
    print(table(fam_sum))
    (out / "worlds.json").write_text(json.dumps({"seeds": a.seeds, "chain_frame": a.chain_frame,
                                                 "families": fam_sum,
                                                 "worlds": [{k: v for k, v in r.items() if k != "path"}
                                                            for r in results]}, indent=1))
    sheet = failed_sheet(results, out / "failed.png")
    print(f"wrote {out / 'worlds.json'}" + (f" and {sheet}" if sheet else "")
          + f" ({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
