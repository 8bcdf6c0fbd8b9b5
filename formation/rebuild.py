"""`formation report DIR [--scenario S] [--no-figures]`: metrics.json, trajectory.csv and the
figures rebuilt from whatever records a launch directory holds (formation.run_records:
the processes' streamed MCAP segments, else their .npz copies, and the launcher's 10 Hz
truth), and ``run.mcap`` merged again from the segments.

For a run whose launcher was killed (no metrics.json), or to redraw.  The records are
merged as the launcher merges them (formation.launch.finish: the plant's truth, the
launcher's 10 Hz truth where the plant's record has gaps, each robot's record where it
has one); the fault entries and events of an earlier metrics.json are kept.  A run
rebuilt without the launcher's own metrics.json is marked incomplete.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path


def run(args) -> int:
    from .animate import find_scenario
    from protocol.errors import UsageError

    from .cli import safety_exit
    from .launch import finish
    from .report import summary_table
    out = Path(args.dir)
    if not out.is_dir():
        raise UsageError(f"{out}: not a directory")
    from .run_records import TRUTH_FILE, has_plant, has_robot
    if not has_plant(out) and not (out / TRUTH_FILE).exists():
        raise UsageError(f"{out}: no plant record (plant.mcap, plant.npz) or {TRUTH_FILE}: "
                         "nothing to rebuild from")
    scn = find_scenario(out, args.scenario)
    old = {}
    try:
        old = json.loads((out / "metrics.json").read_text())
    except (OSError, ValueError):
        pass
    gone = [r.id for r in scn.robots if not has_robot(out, r.id)]
    launch_old = old.get("launch", {}) if isinstance(old, dict) else {}
    complete = bool(old.get("complete", False)) and not gone
    reason = old.get("incomplete_reason") or (
        "rebuilt by formation report (the launcher wrote no metrics.json)" if not old else
        f"no record of robot(s) {gone}" if gone else None)
    runinfo = {"gone": gone, "faults": old.get("faults", []), "events": launch_old.get("events", []),
               "exits": launch_old.get("exits"), "complete": complete,
               "incomplete_reason": None if complete else reason}
    metrics = finish(scn, out, float(old.get("wall_time") or 0.0), figures=not args.no_figures,
                     run=runinfo)
    if metrics is None:
        print(f"formation report: {out}: records could not be merged (see metrics.json)",
              file=sys.stderr)
        return 1
    print(summary_table(metrics))
    if not metrics.get("complete"):
        print(f"formation report: incomplete: {metrics.get('incomplete_reason')}", file=sys.stderr)
    return safety_exit("report", metrics)


def register_cli(sub) -> None:
    p = sub.add_parser("report", help="rebuild metrics, trajectory and figures of a launch dir")
    p.add_argument("dir", help="a `formation launch` output directory")
    p.add_argument("--scenario", help="the scenario file (default: found from the directory)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures and run.mcap's /can channels")
    p.set_defaults(func=run)
