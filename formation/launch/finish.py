"""The end of a launch: the merged records -> trajectory.csv, metrics.json (with the
launch's extras: loop timing, leader-pose age, fault report), run.mcap and the figures."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from .merge import merge


def launch_extras(scn, out: Path, recs=None) -> dict:
    """Loop timing, overruns and leader-pose age of every process (metrics.json 'launch')."""
    from .. import run_records as rr
    recs = recs if recs is not None else rr.DirRecords(out)
    ext: dict = {"robots": {}}
    ages = []
    for r in scn.robots:
        f = out / f"timing-robot{r.id}.json"
        if not f.exists():
            continue
        tm = json.loads(f.read_text())
        loop = tm.get("loop", {})
        filled = None
        rec = rr.robot_record(out, r.id, recs)
        if rec is not None:
            t_rec = rec["t"]
            valid = np.nonzero(~np.isnan(t_rec))[0]
            if len(valid):
                filled = int(np.isnan(t_rec[:valid[-1] + 1]).sum())
        ext["robots"][str(r.id)] = {
            "skipped_ticks_filled": filled,
            "overruns": loop.get("overruns"), "ticks": loop.get("ticks"),
            "jitter_ms": loop.get("jitter_ms"), "latency_ms": loop.get("latency_ms"),
            "exec_ms": loop.get("exec_ms"), "leader_pose_age_ms": tm.get("leader_pose_age_ms"),
            "counters": tm.get("counters")}
        if rec is not None and r.role == "follower":
            ages.append(np.asarray(rec["leader_ages_ms"], float))
    if ages:
        a = np.concatenate(ages)
        a = a[np.isfinite(a)]
        if len(a):
            ext["leader_pose_age_ms"] = {"p50": float(np.percentile(a, 50)),
                                         "p99": float(np.percentile(a, 99)),
                                         "max": float(a.max()), "n": int(len(a))}
    f = out / "timing-plant.json"
    if f.exists():
        tm = json.loads(f.read_text())
        ext["plant"] = {"sensor_latency_ms": tm.get("sensor_latency_ms"),
                        "counters": tm.get("counters")}
    ext["overruns_total"] = int(sum((v.get("overruns") or 0) for v in ext["robots"].values()))
    return ext


def write_loop_figure(scn, out: Path, recs=None) -> Path | None:
    import matplotlib
    matplotlib.use("Agg", force=True)
    from matplotlib.figure import Figure

    from .. import run_records as rr
    recs = recs if recs is not None else rr.DirRecords(out)
    series = []
    for r in scn.robots:
        d = rr.robot_record(out, r.id, recs)
        if d is not None:
            if "loop_exec" in d and len(d["loop_exec"]):
                series.append((r.id, d["loop_latency"], d["loop_exec"], d["loop_wake"]))
    if not series:
        return None
    speed = 1.0
    tp = out / "timing-plant.json"
    if tp.exists():
        speed = float(json.loads(tp.read_text()).get("clock", {}).get("speed", 1.0))
    fig = Figure(figsize=(9, 7))
    ax1, ax2, ax3 = fig.subplots(3, 1)
    period = 1.0 / scn.control["rate_hz"]
    for rid, lat, ex, wake in series:
        ax1.plot(np.arange(len(lat)), lat / speed * 1e3, lw=0.5, label=f"robot {rid}")
        ax2.plot(np.arange(len(ex)), ex / speed * 1e3, lw=0.5, label=f"robot {rid}")
        jit = np.abs(np.diff(wake) - period) / speed * 1e3
        if len(jit):
            ax3.hist(jit, bins=100, histtype="step", label=f"robot {rid}", log=True)
    ax1.set_ylabel("wake latency (ms)")
    ax2.set_ylabel("exec time (ms)")
    ax2.axhline(period / speed * 1e3, color="r", lw=0.8, ls="--", label="period")
    ax2.set_xlabel("tick")
    ax3.set_xlabel("period jitter |dt - T| (ms)")
    ax3.set_ylabel("ticks")
    for ax in (ax1, ax2, ax3):
        ax.legend(fontsize=7, loc="upper right")
        ax.grid(alpha=0.3)
    fig.suptitle(f"{scn.name}: robot control-loop timing (wall clock, speed {speed:g}x)")
    fig.tight_layout()
    p = out / "loop_timing.png"
    fig.savefig(p, dpi=100)
    return p


IN_SLOT = 0.1            # m: a follower is back in its slot below this formation error


def fault_report(scn, cols: dict | None, faults: list[dict]) -> list[dict]:
    """metrics.json 'faults': the launcher's entries plus, per follower, back_in_slot_after:
    the first time from the end of the fault (its SIGCONT / restart; for a kill the
    kill) at which the follower's formation error (to its slot from the leader's TRUE
    pose) is < IN_SLOT, minus that time (None if never)."""
    out = [dict(f) for f in faults]
    if cols is None:
        return out
    from ..metrics import formation_errors
    from ..report import grid_from_rows
    grid = grid_from_rows(cols, [r.id for r in scn.robots])
    ferr = formation_errors(scn, grid)
    t = grid.t
    for f in out:
        ref = f.get("applied_at") if f.get("kind") == "kill" else f.get("ended_at")
        back = {}
        for rid, e in ferr.items():
            if ref is None:
                back[str(rid)] = None
                continue
            hit = np.nonzero((t >= ref - 1e-9) & (e < IN_SLOT))[0]
            back[str(rid)] = float(t[hit[0]] - ref) if len(hit) else None
        f["back_in_slot_after"] = back
    return out


def finish(scn, out: Path, wall: float, figures: bool = True, run: dict | None = None) -> dict | None:
    """Merge the records, write trajectory.csv, metrics.json (+ launch extras), figures.

    ``run`` (from the launcher): ``gone`` (robot ids not running at the end), ``faults``
    (the applied [[process_faults]]), ``events`` (liveliness, exits, faults), ``complete``
    and ``incomplete_reason``; metrics.json gets ``faults``, ``launch.events``,
    ``complete`` and ``incomplete_reason``."""
    from .. import run_records as rr
    from ..metrics import compute_metrics
    from ..report import write_metrics_json, write_trajectory_csv
    run = run or {}
    info: dict = {}
    recs = rr.DirRecords(out)
    cols = merge(scn, out, gone=run.get("gone", ()), info=info, recs=recs)
    extras = launch_extras(scn, out, recs)
    if "truth_filled_ticks" in info:
        extras["truth_filled_ticks"] = info["truth_filled_ticks"]
    extras["events"] = list(run.get("events", []))
    if run.get("exits") is not None:
        extras["exits"] = list(run["exits"])
    complete = bool(run.get("complete", True))
    reason = run.get("incomplete_reason")
    faults = fault_report(scn, cols, run.get("faults", []))
    if recs.by_file:
        try:
            rr.write_run_mcap(out, scn, recs, events=extras["events"], faults=faults,
                              can=figures)
        except Exception as e:            # run.mcap must not lose the metrics
            print(f"formation launch: run.mcap failed: {e}", file=sys.stderr)
    if cols is None:
        if complete:
            complete, reason = False, ("no plant record" if not rr.has_plant(out)
                                       else "records could not be merged")
        write_metrics_json(out / "metrics.json", {
            "scenario": scn.name, "complete": False, "incomplete_reason": reason,
            "faults": faults, "launch": extras})
        return None
    write_trajectory_csv(out / "trajectory.csv", cols)
    metrics = compute_metrics(scn, cols, wall)
    metrics["launch"] = extras
    metrics["faults"] = faults
    metrics["complete"] = complete
    metrics["incomplete_reason"] = None if complete else reason
    write_metrics_json(out / "metrics.json", metrics)
    if figures:
        try:
            from ..figures import write_figures
            write_figures(scn, cols, out, metrics=metrics)
        except Exception as e:            # figures must not lose the run's data
            print(f"formation launch: figures failed: {e}", file=sys.stderr)
        try:
            write_loop_figure(scn, out, recs)
        except Exception as e:
            print(f"formation launch: loop figure failed: {e}", file=sys.stderr)
    return metrics


def print_summary(metrics: dict, rejected: dict) -> None:
    """The summary table and the launch's lines (loop timing, pose age, rejects, faults)."""
    from ..report import summary_table
    print(summary_table(metrics))
    ext = metrics.get("launch", {})
    pa = ext.get("leader_pose_age_ms")
    lines = [f"overruns: {ext.get('overruns_total')}"]
    for rid, v in ext.get("robots", {}).items():
        j = v.get("jitter_ms") or {}
        lines.append(f"robot {rid}: jitter p50 {j.get('p50', 0):.3f} ms p99 {j.get('p99', 0):.3f} ms "
                     f"max {j.get('max', 0):.3f} ms, exec p99 {(v.get('exec_ms') or {}).get('p99', 0):.3f} ms, "
                     f"overruns {v.get('overruns')}")
    if pa:
        lines.append(f"leader-pose age seen by followers: p50 {pa['p50']:.3f} ms, "
                     f"p99 {pa['p99']:.3f} ms (wall, publish to use)")
    if rejected:
        lines.append("rejected samples: " + ", ".join(f"{k} {v}" for k, v in sorted(rejected.items())))
    for f in metrics.get("faults", []):
        back = ", ".join(f"{k}: {'never' if v is None else f'{v:.2f} s'}"
                         for k, v in (f.get("back_in_slot_after") or {}).items())
        lines.append(f"fault {f['kind']} {f['target']} at {f['at']:g} s: applied "
                     f"{f['applied_at']}, ended {f['ended_at']}; back in slot after: {back or '-'}")
    print("\n".join(lines))
