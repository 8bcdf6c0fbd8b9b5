"""The animated GIF of a run (`formation animate`, formation/animate.py): the plane of the
paper's Fig. 4(b) in motion.  Each robot a body circle with a heading line, its path
fading with age, each follower's l-psi slot (eq. 22, from its leader's TRUE pose) with a
dashed line to its leader, obstacles (moving ones at centre + velocity * t), goals and
the scenario clock.  The still part is rendered once; each frame blits the moving artists
over it.
"""
from __future__ import annotations

import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from .scenario import Scenario

# matplotlib is imported when drawing only: the CLI imports formation.animate (and this
# module) for every command.

DEFAULT_FPS = 10
DEFAULT_SPEEDUP = 4.0
HOLD_S = 1.0                 # the last frame is shown this long (wall-clock s) before looping
TRAIL_FADE_S = 20.0          # scenario s over which a path fades to its floor opacity
TRAIL_FLOOR = 0.3            # opacity of the oldest part of a path
FIG_INCHES = 6.4
DPI = 90                     # 576 x 576 px

_LEADER_COLOURS = ("tab:red", "darkred", "salmon", "firebrick")
_FOLLOWER_COLOURS = ("tab:blue", "tab:green", "tab:orange", "tab:purple", "tab:brown",
                     "tab:cyan", "tab:pink", "tab:olive", "navy", "teal", "goldenrod", "gray")
_OBSTACLE = dict(facecolor="0.75", edgecolor="0.35")
_MOVING = "darkviolet"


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
    started = time.monotonic()
    out = Path(out)
    anim = _Animation(scn, grid, fps, speedup)
    total = len(anim.frames)
    on_frame = _progress(progress, total, started)
    dynamic, background, legend_pixels = anim.still()
    out.parent.mkdir(parents=True, exist_ok=True)
    canvas, ax = anim.canvas, anim.ax
    writer = _gif_writer(fps, canvas)
    with writer.saving(anim.fig, str(out), dpi=DPI):
        for n, f in enumerate(anim.frames):
            anim.update(f)
            canvas.restore_region(background)
            for a in dynamic:
                ax.draw_artist(a)
            canvas.restore_region(legend_pixels)
            ax.draw_artist(anim.clock)
            writer.grab_frame()
            on_frame(n, total)
    return {"frames": len(anim.ft), "hold": anim.n_hold, "seconds": time.monotonic() - started,
            "bytes": out.stat().st_size, "path": out}


def _progress(progress: bool, total: int, started: float):
    """on_frame(i, n): a progress line on stderr (one rewritten line on a terminal, else
    one at each quarter)."""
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
    return on_frame


class _Animation:
    """One run's figure: the frames' instants, the samples of the paths, the artists."""

    def __init__(self, scn: Scenario, grid, fps: int, speedup: float) -> None:
        from .metrics import obstacle_positions, slot_positions

        self.scn = scn
        self.body = float(scn.robot["body_radius"])
        castor = float(scn.robot.get("castor_offset", 0.0))
        self.colour = _colours(scn)
        self.order = order = [r.id for r in scn.robots]
        self.cols = cols = {rid: grid.col(rid) for rid in order}
        self.X, self.Y, self.TH = X, Y, TH = grid["x"], grid["y"], grid["theta"]

        self.ft = ft = frame_times(grid.t, fps, speedup)
        self.ks = _nearest(grid.t, ft)
        self.n_hold = n_hold = max(0, int(round(HOLD_S * fps)))
        self.frames = list(range(len(ft))) + [len(ft) - 1] * n_hold
        # path samples: four per frame interval, so a trail looks smooth at any speed-up
        trail_dt = speedup / fps / 4
        self.tt = tt = np.arange(float(grid.t[0]), float(grid.t[-1]) + 1e-9, trail_dt)
        self.tk = _nearest(grid.t, tt)

        self.followers = followers = [r for r in scn.robots if r.role == "follower"]
        if followers:
            li = np.array([cols[r.leader] for r in followers])
            self.sx, self.sy = slot_positions(X[:, li], Y[:, li], TH[:, li],
                                              np.array([r.separation for r in followers], float),
                                              np.array([r.bearing for r in followers], float),
                                              castor)
        self.moving = [i for i, o in enumerate(scn.obstacles) if o.moving]
        self.ocx, self.ocy, self.orad = obstacle_positions(scn, ft)
        self._axes(grid, speedup)
        self._world()
        self._robots()
        self._legend()

    def _axes(self, grid, speedup: float) -> None:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        scn = self.scn
        self.fig = fig = Figure(figsize=(FIG_INCHES, FIG_INCHES), dpi=DPI, layout="constrained")
        self.canvas = FigureCanvasAgg(fig)     # explicit Agg: no pyplot, no backend switch
        self.ax = ax = fig.add_subplot()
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

    def _world(self) -> None:
        """Obstacles (the moving ones' patches kept), goals with their tolerance, starts."""
        from matplotlib.collections import PatchCollection
        from matplotlib.patches import Circle

        scn, ax, ocx, ocy, orad = self.scn, self.ax, self.ocx, self.ocy, self.orad
        self.static = static = [o for o in scn.obstacles if not o.moving]
        if static:
            ax.add_collection(PatchCollection([Circle(o.center, o.radius) for o in static],
                                              zorder=1, **_OBSTACLE))
        self.moving_patches = []
        for i in self.moving:
            c = Circle((ocx[0, i], ocy[0, i]), orad[i], facecolor=_MOVING, alpha=0.45,
                       edgecolor=_MOVING, lw=1.0, zorder=1)
            ax.add_patch(c)
            self.moving_patches.append((i, c))
        tol = float(scn.planner.get("goal_tolerance", 0.0))
        for r in scn.leaders:
            ax.plot(*r.goal, marker="*", ms=18, color="gold", mec="k", zorder=2, ls="none")
            if tol > 0:
                ax.add_patch(Circle(r.goal, tol, fill=False, ls="--", ec="k", lw=0.8, zorder=2))
        for r in scn.robots:
            ax.plot(r.start[0], r.start[1], "o", ms=3, color=self.colour[r.id], zorder=3)

    def _robots(self) -> None:
        """The moving artists: paths, leader links, bodies and headings, slots, the clock."""
        from matplotlib.collections import LineCollection
        from matplotlib.colors import to_rgba
        from matplotlib.patches import Circle

        scn, ax, order, colour = self.scn, self.ax, self.order, self.colour
        self.trails = trails = {}
        self.base_rgba = {rid: np.array(to_rgba(colour[rid])) for rid in order}
        for rid in order:
            lead = scn.robot_by_id(rid).role == "leader"
            lc = LineCollection([], lw=2.0 if lead else 1.5, zorder=3, capstyle="round")
            ax.add_collection(lc)
            trails[rid] = lc
        self.links = LineCollection([], colors="0.45", lw=0.8, ls="--", zorder=4)
        ax.add_collection(self.links)
        self.bodies = bodies = {}
        self.headings = headings = {}
        for rid in order:
            c = Circle((0, 0), self.body, facecolor=colour[rid], edgecolor="k", lw=0.8, zorder=7)
            ax.add_patch(c)
            bodies[rid] = c
            (h,) = ax.plot([], [], color="k", lw=1.6, zorder=8, solid_capstyle="round")
            headings[rid] = h
        # under the bodies and larger than them: a follower in its slot shows the cross's tips
        (self.slots,) = ax.plot([], [], "x", ms=13, mew=1.2, color="k", zorder=6, ls="none")
        self.clock = ax.text(0.98, 0.02, "", transform=ax.transAxes, ha="right", va="bottom",
                             fontsize=12, family="monospace",
                             bbox=dict(boxstyle="round", fc="white", ec="0.6", alpha=0.9),
                             zorder=10)

    def _legend(self) -> None:
        from matplotlib.lines import Line2D

        scn, colour = self.scn, self.colour
        handles = []
        for r in scn.robots[:8]:
            what = "leader" if r.role == "leader" else f"follower of {r.leader}"
            handles.append(Line2D([], [], marker="o", ls="-", color=colour[r.id], mec="k", ms=8,
                                  label=f"robot {r.id} ({what})"))
        if len(scn.robots) > 8:
            handles.append(Line2D([], [], ls="none", label=f"(+{len(scn.robots) - 8} robots)"))
        if self.followers:
            handles.append(Line2D([], [], marker="x", ls="none", color="k", mew=1.2, ms=9,
                                  label="follower's l-ψ slot (eq. 22)"))
        if self.static:
            handles.append(Line2D([], [], marker="o", ls="none", ms=10, label="obstacle",
                                  mfc=_OBSTACLE["facecolor"], mec=_OBSTACLE["edgecolor"]))
        if self.moving:
            handles.append(Line2D([], [], marker="o", ls="none", ms=10, alpha=0.45,
                                  color=_MOVING, label="moving obstacle"))
        handles.append(Line2D([], [], marker="*", ls="none", ms=12, color="gold", mec="k",
                              label="goal"))
        self.ax.legend(handles=handles, loc="upper left", fontsize=7.5, framealpha=0.9)

    def still(self):
        """(the moving artists in draw order, the still background, the legend's pixels).

        Lay the figure out once (with the widest clock text) and render everything that
        does not move once; each frame then restores that background and draws only the
        moving artists (and the legend's pixels again on top), ~10x faster than a full draw."""
        fig, canvas, clock = self.fig, self.canvas, self.clock
        clock.set_text(f"t = {float(self.ft[-1]):6.1f} s")
        fig.draw_without_rendering()
        fig.set_layout_engine("none")
        dynamic = sorted([*self.trails.values(), self.links, *self.bodies.values(),
                          *self.headings.values(), self.slots,
                          *(c for _, c in self.moving_patches)], key=lambda a: a.get_zorder())
        for a in (*dynamic, clock):
            a.set_animated(True)
        canvas.draw()
        background = canvas.copy_from_bbox(fig.bbox)
        legend = self.ax.get_legend().get_window_extent(canvas.get_renderer())
        legend_pixels = canvas.copy_from_bbox(legend.expanded(1.02, 1.04))
        return dynamic, background, legend_pixels

    def update(self, f: int) -> None:
        """The moving artists at frame f."""
        X, Y, TH, cols, body = self.X, self.Y, self.TH, self.cols, self.body
        k = int(self.ks[f])
        now = float(self.ft[f])
        tt = self.tt
        m = int(np.searchsorted(tt, now, side="right"))
        idx = np.append(self.tk[:m], k)
        age = now - np.append(tt[:m], now)
        alpha = np.clip(1.0 - age[1:] / TRAIL_FADE_S, 0.0, 1.0) * (1 - TRAIL_FLOOR) + TRAIL_FLOOR
        for rid in self.order:
            j = cols[rid]
            px, py = X[idx, j], Y[idx, j]
            pts = np.column_stack([px, py])
            segs = np.stack([pts[:-1], pts[1:]], axis=1) if len(pts) > 1 else np.zeros((0, 2, 2))
            # faded = the colour mixed with the white background, but opaque: the round
            # caps of consecutive segments overlap, and translucent ones would bead
            rgba = np.ones((len(segs), 4))
            rgba[:, :3] = 1.0 - alpha[:len(segs), None] * (1.0 - self.base_rgba[rid][None, :3])
            self.trails[rid].set_segments(segs)
            self.trails[rid].set_color(rgba)
            x, y, th = X[k, j], Y[k, j], TH[k, j]
            ok = bool(np.isfinite([x, y, th]).all())
            self.bodies[rid].set_visible(ok)
            self.headings[rid].set_visible(ok)
            if ok:
                self.bodies[rid].center = (x, y)
                self.headings[rid].set_data([x, x + 2.5 * body * math.cos(th)],
                                            [y, y + 2.5 * body * math.sin(th)])
        if self.followers:
            self.slots.set_data(self.sx[k], self.sy[k])
            self.links.set_segments([[(X[k, cols[r.leader]], Y[k, cols[r.leader]]),
                                      (X[k, cols[r.id]], Y[k, cols[r.id]])]
                                     for r in self.followers])
        for i, c in self.moving_patches:
            c.center = (self.ocx[f, i], self.ocy[f, i])
        self.clock.set_text(f"t = {now:6.1f} s")
