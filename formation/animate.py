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
import time
from pathlib import Path
from typing import Any

import numpy as np

from .scenario import Scenario, ScenarioError, load

# matplotlib is imported in render() only: the CLI imports this module for every command.

DEFAULT_FPS = 10
DEFAULT_SPEEDUP = 4.0
HOLD_S = 1.0                 # the last frame is shown this long (wall-clock s) before looping
TRAIL_FADE_S = 20.0          # scenario s over which a path fades to its floor opacity
TRAIL_FLOOR = 0.3            # opacity of the oldest part of a path
MAX_FRAMES = 1500            # PillowWriter holds every frame in memory (~0.33 MB each)
FIG_INCHES = 6.4
DPI = 90                     # 576 x 576 px

_LEADER_COLOURS = ("tab:red", "darkred", "salmon", "firebrick")
_FOLLOWER_COLOURS = ("tab:blue", "tab:green", "tab:orange", "tab:purple", "tab:brown",
                     "tab:cyan", "tab:pink", "tab:olive", "navy", "teal", "goldenrod", "gray")
_OBSTACLE = dict(facecolor="0.75", edgecolor="0.35")
_MOVING = "darkviolet"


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


# --- drawing ------------------------------------------------------------------------------------
def _colours(scn: Scenario) -> dict[int, str]:
    out: dict[int, str] = {}
    nl = nf = 0
    for r in scn.robots:
        if r.role == "leader":
            out[r.id] = _LEADER_COLOURS[nl % len(_LEADER_COLOURS)]
            nl += 1
        else:
            out[r.id] = _FOLLOWER_COLOURS[nf % len(_FOLLOWER_COLOURS)]
            nf += 1
    return out


def _extent(scn: Scenario, grid, pad: float = 1.5) -> tuple[float, float, float, float]:
    """Square-ish window over all paths, goals and static obstacles (moving ones clipped)."""
    xs = [np.nanmin(grid["x"]), np.nanmax(grid["x"])]
    ys = [np.nanmin(grid["y"]), np.nanmax(grid["y"])]
    for r in scn.leaders:
        xs.append(r.goal[0])
        ys.append(r.goal[1])
    for r in scn.robots:
        xs.append(r.start[0])
        ys.append(r.start[1])
    for o in scn.obstacles:
        if not o.moving:
            xs += [o.center[0] - o.radius, o.center[0] + o.radius]
            ys += [o.center[1] - o.radius, o.center[1] + o.radius]
    xs = [v for v in xs if math.isfinite(v)]
    ys = [v for v in ys if math.isfinite(v)]
    x0, x1, y0, y1 = min(xs) - pad, max(xs) + pad, min(ys) - pad, max(ys) + pad
    # equal aspect in a square figure: widen the shorter side
    w, h = x1 - x0, y1 - y0
    if w < h:
        x0, x1 = x0 - (h - w) / 2, x1 + (h - w) / 2
    else:
        y0, y1 = y0 - (w - h) / 2, y1 + (w - h) / 2
    return x0, x1, y0, y1


def frame_times(t: np.ndarray, fps: int, speedup: float) -> np.ndarray:
    """Scenario times of the frames: every speedup/fps s from the first sample, the last
    sample included."""
    t0, t1 = float(t[0]), float(t[-1])
    step = speedup / fps
    n = int(math.floor((t1 - t0) / step + 1e-9)) + 1
    ft = t0 + step * np.arange(n)
    if t1 - ft[-1] > 1e-9:
        ft = np.append(ft, t1)
    return ft


def _nearest(t: np.ndarray, when: np.ndarray) -> np.ndarray:
    i = np.clip(np.searchsorted(t, when), 1, max(len(t) - 1, 1))
    if len(t) == 1:
        return np.zeros(len(when), dtype=int)
    left = t[i - 1]
    return np.where(np.abs(when - left) <= np.abs(t[i] - when), i - 1, i)


def _gif_writer(fps: int, canvas):
    """matplotlib's Pillow writer, grabbing the Agg canvas as it stands (the frames are
    blitted: see :func:`render`) instead of re-rendering the whole figure, and quantising
    each frame to its own 256-colour palette WITHOUT dithering (Pillow's default
    Floyd-Steinberg speckles the thin, faded paths)."""
    from matplotlib.animation import PillowWriter
    from PIL import Image

    class _Writer(PillowWriter):
        def grab_frame(self, **savefig_kwargs):
            rgb = np.asarray(canvas.buffer_rgba())[:, :, :3].copy()
            self._frames.append(Image.fromarray(rgb, "RGB").quantize(
                256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE))

    return _Writer(fps=fps)


def render(scn: Scenario, grid, out: str | Path, fps: int = DEFAULT_FPS,
           speedup: float = DEFAULT_SPEEDUP, progress: bool = True) -> dict[str, Any]:
    """Write the GIF; returns {"frames" (distinct instants), "hold" (repeats of the last
    one), "seconds", "bytes", "path"}."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.collections import LineCollection, PatchCollection
    from matplotlib.colors import to_rgba
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D
    from matplotlib.patches import Circle

    from .metrics import obstacle_positions, slot_positions

    started = time.monotonic()
    out = Path(out)
    body = float(scn.robot["body_radius"])
    castor = float(scn.robot.get("castor_offset", 0.0))
    colour = _colours(scn)
    order = [r.id for r in scn.robots]
    cols = {rid: grid.col(rid) for rid in order}
    X, Y, TH = grid["x"], grid["y"], grid["theta"]

    ft = frame_times(grid.t, fps, speedup)
    ks = _nearest(grid.t, ft)
    n_hold = max(0, int(round(HOLD_S * fps)))
    frames = list(range(len(ft))) + [len(ft) - 1] * n_hold
    # path samples: four per frame interval, so a trail looks smooth at any speed-up
    trail_dt = speedup / fps / 4
    tt = np.arange(float(grid.t[0]), float(grid.t[-1]) + 1e-9, trail_dt)
    tk = _nearest(grid.t, tt)

    followers = [r for r in scn.robots if r.role == "follower"]
    if followers:
        li = np.array([cols[r.leader] for r in followers])
        sx, sy = slot_positions(X[:, li], Y[:, li], TH[:, li],
                                np.array([r.separation for r in followers], float),
                                np.array([r.bearing for r in followers], float), castor)
    moving = [i for i, o in enumerate(scn.obstacles) if o.moving]
    ocx, ocy, orad = obstacle_positions(scn, ft)

    fig = Figure(figsize=(FIG_INCHES, FIG_INCHES), dpi=DPI, layout="constrained")
    canvas = FigureCanvasAgg(fig)          # explicit Agg: no pyplot, no backend switch
    ax = fig.add_subplot()
    x0, x1, y0, y1 = _extent(scn, grid)
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal", adjustable="box")
    ax.grid(True, alpha=0.3)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    n_obs = len(scn.obstacles)
    ax.set_title(f"scenario {scn.name}: {len(scn.robots)} robots, "
                 f"{n_obs} obstacle{'' if n_obs == 1 else 's'}, {speedup:g}x real time",
                 fontsize=10)

    static = [o for o in scn.obstacles if not o.moving]
    if static:
        ax.add_collection(PatchCollection([Circle(o.center, o.radius) for o in static],
                                          zorder=1, **_OBSTACLE))
    moving_patches = []
    for i in moving:
        c = Circle((ocx[0, i], ocy[0, i]), orad[i], facecolor=_MOVING, alpha=0.45,
                   edgecolor=_MOVING, lw=1.0, zorder=1)
        ax.add_patch(c)
        moving_patches.append((i, c))
    tol = float(scn.planner.get("goal_tolerance", 0.0))
    for r in scn.leaders:
        ax.plot(*r.goal, marker="*", ms=18, color="gold", mec="k", zorder=2, ls="none")
        if tol > 0:
            ax.add_patch(Circle(r.goal, tol, fill=False, ls="--", ec="k", lw=0.8, zorder=2))
    for r in scn.robots:
        ax.plot(r.start[0], r.start[1], "o", ms=3, color=colour[r.id], zorder=3)

    trails = {}
    base_rgba = {rid: np.array(to_rgba(colour[rid])) for rid in order}
    for rid in order:
        lead = scn.robot_by_id(rid).role == "leader"
        lc = LineCollection([], lw=2.0 if lead else 1.5, zorder=3, capstyle="round")
        ax.add_collection(lc)
        trails[rid] = lc
    links = LineCollection([], colors="0.45", lw=0.8, ls="--", zorder=4)
    ax.add_collection(links)
    bodies = {}
    headings = {}
    for rid in order:
        c = Circle((0, 0), body, facecolor=colour[rid], edgecolor="k", lw=0.8, zorder=7)
        ax.add_patch(c)
        bodies[rid] = c
        (h,) = ax.plot([], [], color="k", lw=1.6, zorder=8, solid_capstyle="round")
        headings[rid] = h
    # under the bodies and larger than them: a follower in its slot shows the cross's tips
    (slots,) = ax.plot([], [], "x", ms=13, mew=1.2, color="k", zorder=6, ls="none")
    clock = ax.text(0.98, 0.02, "", transform=ax.transAxes, ha="right", va="bottom",
                    fontsize=12, family="monospace",
                    bbox=dict(boxstyle="round", fc="white", ec="0.6", alpha=0.9), zorder=10)

    handles = []
    for r in scn.robots[:8]:
        what = "leader" if r.role == "leader" else f"follower of {r.leader}"
        handles.append(Line2D([], [], marker="o", ls="-", color=colour[r.id], mec="k", ms=8,
                              label=f"robot {r.id} ({what})"))
    if len(scn.robots) > 8:
        handles.append(Line2D([], [], ls="none", label=f"(+{len(scn.robots) - 8} robots)"))
    if followers:
        handles.append(Line2D([], [], marker="x", ls="none", color="k", mew=1.2, ms=9,
                              label="follower's l-ψ slot (eq. 22)"))
    if static:
        handles.append(Line2D([], [], marker="o", ls="none", ms=10, label="obstacle",
                              mfc=_OBSTACLE["facecolor"], mec=_OBSTACLE["edgecolor"]))
    if moving:
        handles.append(Line2D([], [], marker="o", ls="none", ms=10, alpha=0.45,
                              color=_MOVING, label="moving obstacle"))
    handles.append(Line2D([], [], marker="*", ls="none", ms=12, color="gold", mec="k",
                          label="goal"))
    ax.legend(handles=handles, loc="upper left", fontsize=7.5, framealpha=0.9)

    def update(f: int) -> None:
        k = int(ks[f])
        now = float(ft[f])
        m = int(np.searchsorted(tt, now, side="right"))
        idx = np.append(tk[:m], k)
        age = now - np.append(tt[:m], now)
        alpha = np.clip(1.0 - age[1:] / TRAIL_FADE_S, 0.0, 1.0) * (1 - TRAIL_FLOOR) + TRAIL_FLOOR
        for rid in order:
            j = cols[rid]
            px, py = X[idx, j], Y[idx, j]
            pts = np.column_stack([px, py])
            segs = np.stack([pts[:-1], pts[1:]], axis=1) if len(pts) > 1 else np.zeros((0, 2, 2))
            # faded = the colour mixed with the white background, but opaque: the round
            # caps of consecutive segments overlap, and translucent ones would bead
            rgba = np.ones((len(segs), 4))
            rgba[:, :3] = 1.0 - alpha[:len(segs), None] * (1.0 - base_rgba[rid][None, :3])
            trails[rid].set_segments(segs)
            trails[rid].set_color(rgba)
            x, y, th = X[k, j], Y[k, j], TH[k, j]
            ok = bool(np.isfinite([x, y, th]).all())
            bodies[rid].set_visible(ok)
            headings[rid].set_visible(ok)
            if ok:
                bodies[rid].center = (x, y)
                headings[rid].set_data([x, x + 2.5 * body * math.cos(th)],
                                       [y, y + 2.5 * body * math.sin(th)])
        if followers:
            slots.set_data(sx[k], sy[k])
            links.set_segments([[(X[k, cols[r.leader]], Y[k, cols[r.leader]]),
                                 (X[k, cols[r.id]], Y[k, cols[r.id]])] for r in followers])
        for i, c in moving_patches:
            c.center = (ocx[f, i], ocy[f, i])
        clock.set_text(f"t = {now:6.1f} s")

    total = len(frames)
    marks = {max(1, math.ceil(total * q / 4)) for q in (1, 2, 3, 4)}
    tty = sys.stderr.isatty()

    def on_frame(i: int, _n: int) -> None:
        if not progress:
            return
        done = i + 1
        if tty:
            print(f"\r  animate: frame {done}/{total}", end="", file=sys.stderr, flush=True)
            if done == total:
                print(file=sys.stderr)
        elif done in marks:
            print(f"  animate: frame {done}/{total} ({100 * done // total} %, "
                  f"{time.monotonic() - started:.0f} s)", file=sys.stderr, flush=True)

    # Lay the figure out once (with the widest clock text) and render everything that
    # does not move once; each frame then restores that background and draws only the
    # moving artists (and the legend's pixels again on top), ~10x faster than a full draw.
    clock.set_text(f"t = {float(ft[-1]):6.1f} s")
    fig.draw_without_rendering()
    fig.set_layout_engine("none")
    dynamic = sorted([*trails.values(), links, *bodies.values(), *headings.values(), slots,
                      *(c for _, c in moving_patches)], key=lambda a: a.get_zorder())
    for a in (*dynamic, clock):
        a.set_animated(True)
    canvas.draw()
    background = canvas.copy_from_bbox(fig.bbox)
    legend = ax.get_legend().get_window_extent(canvas.get_renderer())
    legend_pixels = canvas.copy_from_bbox(legend.expanded(1.02, 1.04))

    out.parent.mkdir(parents=True, exist_ok=True)
    writer = _gif_writer(fps, canvas)
    with writer.saving(fig, str(out), dpi=DPI):
        for n, f in enumerate(frames):
            update(f)
            canvas.restore_region(background)
            for a in dynamic:
                ax.draw_artist(a)
            canvas.restore_region(legend_pixels)
            ax.draw_artist(clock)
            writer.grab_frame()
            on_frame(n, total)
    return {"frames": len(ft), "hold": n_hold, "seconds": time.monotonic() - started,
            "bytes": out.stat().st_size, "path": out}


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
