"""`formation animate DIR [--out FILE] [--fps N] [--speedup X] [--scenario SCENARIO]`.

An animated GIF of a run (the output directory of ``formation simulate`` or ``formation
launch``), the plane of the paper's Fig. 4(b) in motion: each robot a body circle (the
scenario's [robot] body_radius) with a heading line, coloured per robot (leaders in reds,
followers in other colours), its path drawn behind it and fading with age; each
follower's l-psi slot (eq. 22, from its leader's TRUE pose) as a small cross and a dashed
line to its leader; obstacles as discs (moving ones at centre + velocity * t); each
leader's goal with its tolerance circle; and the scenario clock.

Frames are taken every ``speedup / fps`` s of scenario time (default 4x at 10 fps: one
frame per 0.4 s), plus a one-second hold on the last one; written with matplotlib's
Pillow writer to DIR/formation.gif unless ``--out`` says otherwise.

The scenario: ``--scenario`` if given, else the one the run names: the scenario file on
the plant's command line in DIR/processes.json (``formation launch``), else the name in
DIR/metrics.json or DIR/processes.json looked up as scenarios/<name>.toml (relative to
the working directory, then to this checkout), then among scenarios/*.toml by
[scenario] name.
"""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np

from .animation import DEFAULT_FPS, DEFAULT_SPEEDUP, DPI, FIG_INCHES, HOLD_S, frame_times, render  # noqa: F401
from .scenario import Scenario, ScenarioError, load

MAX_FRAMES = 1500            # PillowWriter holds every frame in memory (~0.33 MB each)


def _usage(msg: str) -> Exception:
    from protocol.errors import UsageError
    return UsageError(msg)


# --- finding the scenario of a run ---------------------------------------------------------------
def _read_json(path: Path) -> dict | None:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def _recorded_path(processes: dict | None) -> str | None:
    """The scenario file on the plant's (or a robot's) command line in processes.json."""
    if not processes:
        return None
    for proc in processes.get("processes") or []:
        cmd = proc.get("cmd") if isinstance(proc, dict) else None
        if not isinstance(cmd, list):
            continue
        for mod in ("plant.process", "agents.robot"):
            if mod in cmd:
                i = cmd.index(mod) + 1
                if i < len(cmd) and isinstance(cmd[i], str) and cmd[i].endswith(".toml"):
                    return cmd[i]
    return None


def _scenario_dirs() -> list[Path]:
    dirs = [Path("scenarios"), Path(__file__).resolve().parent.parent / "scenarios"]
    out: list[Path] = []
    for d in dirs:
        if d.is_dir() and all(d.resolve() != o.resolve() for o in out):
            out.append(d)
    return out


def _by_name(name: str) -> Scenario | None:
    dirs = _scenario_dirs()
    named = [d / f"{name}.toml" for d in dirs]              # scenarios/<name>.toml first
    for p in named + [p for d in dirs for p in sorted(d.glob("*.toml"))]:
        if not p.is_file():
            continue
        try:
            scn = load(p)
        except ScenarioError:
            continue
        if scn.name == name:
            return scn
    return None


def find_scenario(run_dir: Path, explicit: str | None = None) -> Scenario:
    """The run's scenario (see the module docstring); UsageError / ScenarioError if none."""
    if explicit:
        return load(explicit)
    processes = _read_json(run_dir / "processes.json")
    metrics = _read_json(run_dir / "metrics.json")
    names = [d.get("scenario") for d in (metrics, processes) if d]
    names = [n for n in names if isinstance(n, str) and n]
    recorded = _recorded_path(processes)
    if recorded:
        for p in (Path(recorded), run_dir / recorded):
            if p.is_file():
                try:
                    scn = load(p)
                except ScenarioError:
                    break
                if not names or scn.name in names:
                    return scn
    for name in dict.fromkeys(names):
        scn = _by_name(name)
        if scn is not None:
            return scn
    if names:
        raise _usage(f"{run_dir}: scenario {names[0]!r} not found (no scenarios/{names[0]}.toml); "
                     "pass --scenario SCENARIO")
    raise _usage(f"{run_dir}: no metrics.json or processes.json naming the scenario; "
                 "pass --scenario SCENARIO")


# --- loading the run ----------------------------------------------------------------------------
def load_run(run_dir: str | Path, scenario: str | None = None):
    """(scenario, grid) of a run directory; one-line UsageError / ScenarioError on bad input."""
    from .report import grid_from_rows, read_trajectory_csv
    d = Path(run_dir)
    if not d.exists():
        raise _usage(f"{d}: no such directory")
    if not d.is_dir():
        raise _usage(f"{d}: not a directory (expected a run's output directory)")
    csv = d / "trajectory.csv"
    if not csv.is_file():
        raise _usage(f"{d}: no trajectory.csv (not a `formation simulate` / `launch` output directory?)")
    try:
        cols = read_trajectory_csv(csv)
    except (OSError, ValueError, UnicodeDecodeError) as e:
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        msg = msg.removeprefix(f"{csv}: ")
        raise _usage(f"{csv}: unreadable trajectory: {msg}") from None
    if not len(cols["t"]):
        raise _usage(f"{csv}: no rows")
    scn = find_scenario(d, scenario)
    ids = [r.id for r in scn.robots]
    present = set(np.unique(cols["robot"]).tolist())
    if present != set(ids):
        hint = "wrong --scenario?" if scenario else "pass --scenario SCENARIO"
        raise _usage(f"{csv}: robots {sorted(present)} do not match scenario {scn.name!r} "
                     f"(robots {ids}); {hint}")
    try:
        grid = grid_from_rows(cols, ids=ids)
    except ValueError as e:
        raise _usage(f"{csv}: {e}") from None
    if not np.isfinite(grid.t).all():
        raise _usage(f"{csv}: non-finite times")
    return scn, grid


# --- command line -------------------------------------------------------------------------------
def cmd_animate(args) -> int:
    if args.fps <= 0 or args.fps > 50:
        raise _usage(f"--fps: expected an integer in 1..50, got {args.fps}")
    if not (args.speedup > 0 and math.isfinite(args.speedup)):
        raise _usage(f"--speedup: expected a number > 0, got {args.speedup}")
    out = Path(args.out) if args.out else Path(args.dir) / "formation.gif"
    if out.suffix.lower() != ".gif":
        raise _usage(f"--out: expected a .gif file name, got {out}")
    scn, grid = load_run(args.dir, args.scenario)
    n = len(frame_times(grid.t, args.fps, args.speedup))
    if n > MAX_FRAMES:
        need = args.speedup * n / MAX_FRAMES
        raise _usage(f"{n} frames ({grid.t[-1] - grid.t[0]:.0f} s at {args.speedup:g}x, "
                     f"{args.fps} fps) is more than {MAX_FRAMES} (all held in memory): "
                     f"use --speedup {math.ceil(need)} or more, or a lower --fps")
    print(f"formation animate: {scn.name}, {grid.t[-1] - grid.t[0]:.1f} s at "
          f"{args.speedup:g}x, {args.fps} fps ({n} frames) -> {out}", file=sys.stderr)
    res = render(scn, grid, out, fps=args.fps, speedup=args.speedup, progress=not args.quiet)
    print(f"wrote {out} ({res['frames']} frames + {HOLD_S:g} s hold on the last, "
          f"{res['bytes'] / 1e6:.1f} MB, {res['seconds']:.1f} s)")
    return 0


def register_cli(sub) -> None:
    p = sub.add_parser("animate", help="animated GIF of a run's plane (paper Fig. 4(b), moving)")
    p.add_argument("dir", metavar="DIR", help="output directory of formation simulate / launch")
    p.add_argument("--out", help="GIF file (default DIR/formation.gif)")
    p.add_argument("--fps", type=int, default=DEFAULT_FPS, help=f"frames per second (default {DEFAULT_FPS})")
    p.add_argument("--speedup", type=float, default=DEFAULT_SPEEDUP,
                   help=f"scenario seconds per wall-clock second (default {DEFAULT_SPEEDUP:g})")
    p.add_argument("--scenario", help="scenario TOML (default: the one DIR's run names)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=cmd_animate)
