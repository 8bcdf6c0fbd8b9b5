"""What every figure of formation/figures.py is drawn with: each robot's colour and label,
decimation of long series (min/max envelope, so chattering stays visible), new figures on
the Agg canvas, and the plane: obstacles (static, moving at instants), footprints, goals.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg", force=True)

import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection, PatchCollection  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.patches import Circle  # noqa: E402

from formation.report import Grid  # noqa: E402
from formation.scenario import Scenario  # noqa: E402

DPI = 110
MAX_POINTS = 4000
MAX_LEGEND = 10          # robots named in a legend; the rest are summarised

_LEADER_COLOURS = ("tab:red", "darkred", "salmon", "firebrick")
_FOLLOWER_COLOURS = ("tab:blue", "tab:green", "tab:orange", "tab:purple", "tab:brown",
                     "tab:cyan", "tab:pink", "tab:olive", "navy", "teal", "goldenrod", "gray")
_OBSTACLE = dict(facecolor="0.75", edgecolor="0.35")
_MOVING = "darkviolet"


# --- helpers ----------------------------------------------------------------------------------
def _stride(n: int, max_points: int = MAX_POINTS) -> np.ndarray:
    """Indices of an evenly strided subset of range(n) (always including the last)."""
    if n <= max_points:
        return np.arange(n)
    idx = np.arange(0, n, int(math.ceil(n / max_points)))
    return idx if idx[-1] == n - 1 else np.append(idx, n - 1)


def _envelope(t: np.ndarray, y: np.ndarray, max_points: int = MAX_POINTS
              ) -> tuple[np.ndarray, np.ndarray]:
    """Min/max-per-bucket decimation: at most ~max_points samples, extremes preserved."""
    n = len(t)
    if n <= max_points:
        return t, y
    k = int(math.ceil(n / (max_points // 2)))
    m = (n // k) * k
    yb = y[:m].reshape(-1, k)
    base = np.arange(0, m, k)
    with np.errstate(invalid="ignore"):
        lo = base + np.nanargmin(np.where(np.isnan(yb), np.inf, yb), axis=1)
        hi = base + np.nanargmax(np.where(np.isnan(yb), -np.inf, yb), axis=1)
    idx = np.unique(np.concatenate([lo, hi, np.arange(m, n)]))
    return t[idx], y[idx]


class _Style:
    """Colour and label of each robot, fixed across all figures of a run."""

    def __init__(self, scn: Scenario):
        self.colour: dict[int, str] = {}
        self.label: dict[int, str] = {}
        nl = nf = 0
        for r in scn.robots:
            if r.role == "leader":
                self.colour[r.id] = _LEADER_COLOURS[nl % len(_LEADER_COLOURS)]
                self.label[r.id] = f"robot {r.id} (leader)"
                nl += 1
            else:
                self.colour[r.id] = _FOLLOWER_COLOURS[nf % len(_FOLLOWER_COLOURS)]
                self.label[r.id] = f"robot {r.id} (follower of {r.leader})"
                nf += 1
        self.order = [r.id for r in scn.robots]
        self.named = set(self.order[:MAX_LEGEND])

    def lab(self, rid: int, suffix: str = "") -> str | None:
        return self.label[rid] + suffix if rid in self.named else None

    def legend(self, ax: Any, **kw: Any) -> None:
        handles, labels = ax.get_legend_handles_labels()
        if not handles:
            return
        extra = len(self.order) - len(self.named)
        title = f"(+{extra} robots not listed)" if extra > 0 else None
        kw.setdefault("fontsize", "small")
        if len(handles) > 6 and "bbox_to_anchor" not in kw:   # many: outside, right of the axes
            kw.update(loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
        ax.legend(handles, labels, title=title, title_fontsize="small", **kw)


def _new(nrows: int = 1, size: tuple[float, float] = (8.0, 4.5), sharex: bool = True):
    fig = Figure(figsize=size, dpi=DPI, layout="constrained")
    axes = fig.subplots(nrows, 1, sharex=sharex, squeeze=False)[:, 0]
    for ax in axes:
        ax.grid(True, alpha=0.3)
    return fig, list(axes)


def _save(fig: Figure, path: Path) -> Path:
    fig.savefig(path, dpi=DPI)
    return path


def _series(ax: Any, t: np.ndarray, y: np.ndarray, **kw: Any) -> None:
    tt, yy = _envelope(t, y)
    ax.plot(tt, yy, **kw)


def _time_axis(ax: Any) -> None:
    ax.set_xlabel("t (s)")


def _title(scn: Scenario, what: str) -> str:
    return f"{what} — scenario {scn.name}"


def _no_data(fig: Figure, ax: Any, text: str) -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes)


# --- obstacles and footprints -------------------------------------------------------------------
def _draw_static_obstacles(ax: Any, scn: Scenario, alpha: float = 1.0, label: bool = True) -> None:
    static = [o for o in scn.obstacles if not o.moving]
    if not static:
        return
    pc = PatchCollection([Circle(o.center, o.radius) for o in static], alpha=alpha,
                         zorder=1, **_OBSTACLE)
    ax.add_collection(pc)
    if label:
        ax.plot([], [], "o", color=_OBSTACLE["facecolor"], mec=_OBSTACLE["edgecolor"], ms=10,
                label="static obstacle")


def _draw_moving_obstacles(ax: Any, scn: Scenario, times: np.ndarray, t_span: tuple[float, float],
                           label_times: bool = True) -> None:
    """Each moving obstacle at the given instants (fading in with time), its swept centre
    path over the run, and an arrow along its velocity."""
    moving = [o for o in scn.obstacles if o.moving]
    if not moving:
        return
    t0, t1 = t_span
    first = True
    for o in moving:
        c0, v = np.array(o.center), np.array(o.velocity)
        a, b = c0 + v * t0, c0 + v * t1
        ax.plot([a[0], b[0]], [a[1], b[1]], ls=":", color=_MOVING, lw=1.0, zorder=1,
                label="moving obstacle: swept centre" if first else None)
        for k, tk in enumerate(times):
            c = c0 + v * tk
            frac = (k + 1) / len(times)
            ax.add_patch(Circle(c, o.radius, facecolor=_MOVING, alpha=0.15 + 0.35 * frac,
                                edgecolor=_MOVING, lw=0.8, zorder=2))
            if label_times:
                ax.annotate(f"{tk:.0f}s", c, xytext=(0, o.radius * 0 + 2),
                            textcoords="offset points", ha="center", va="bottom",
                            fontsize=6.5, color=_MOVING, clip_on=True)
        speed = float(np.hypot(*v))
        tip = a + v / speed * max(1.5, 2.5 * o.radius)
        ax.annotate("", xy=tip, xytext=a, zorder=3, annotation_clip=True,
                    arrowprops=dict(arrowstyle="-|>", color=_MOVING, lw=1.5))
        ax.plot([], [], "o", color=_MOVING, alpha=0.4, ms=10,
                label=f"moving obstacle ({speed:.2f} m/s) at snapshot times" if first else None)
        first = False


def _draw_footprints(ax: Any, scn: Scenario, grid: Grid, style: _Style, ticks: np.ndarray) -> None:
    body = float(scn.robot["body_radius"])
    patches, colours, segs, seg_colours, links = [], [], [], [], []
    X, Y, TH = grid["x"], grid["y"], grid["theta"]
    for k in ticks:
        for rid in style.order:
            j = grid.col(rid)
            x, y, th = X[k, j], Y[k, j], TH[k, j]
            if not np.isfinite(x):
                continue
            patches.append(Circle((x, y), body))
            colours.append(style.colour[rid])
            segs.append([(x, y), (x + 2.2 * body * math.cos(th), y + 2.2 * body * math.sin(th))])
            seg_colours.append(style.colour[rid])
        for r in scn.robots:
            if r.role == "follower":
                i, j = grid.col(r.leader), grid.col(r.id)
                links.append([(X[k, i], Y[k, i]), (X[k, j], Y[k, j])])
    ax.add_collection(LineCollection(links, colors="0.5", lw=0.6, ls="--", zorder=3))
    ax.add_collection(PatchCollection(patches, facecolors="none", edgecolors=colours, lw=1.0,
                                      zorder=4))
    ax.add_collection(LineCollection(segs, colors=seg_colours, lw=1.6, zorder=4))
    lead = grid.col(scn.leaders[0].id)
    last = None
    for k in ticks:
        p = np.array([X[k, lead], Y[k, lead]])
        if np.isfinite(p).all() and (last is None or np.hypot(*(p - last)) > 4 * body):
            last = p
            ax.annotate(f"t={grid.t[k]:.0f}s", (X[k, lead], Y[k, lead]), xytext=(6, 6),
                        textcoords="offset points", fontsize=7, color="0.2", clip_on=True)
    ax.plot([], [], "o", mfc="none", mec="0.3", ms=8,
            label="footprint (actual pose, tick = heading)")


def _plane_extent(scn: Scenario, grid: Grid, pad: float = 1.5) -> tuple[float, float, float, float]:
    """x0, x1, y0, y1 covering all paths (reference and actual), goals and static obstacles;
    moving obstacles are clipped (they may travel far beyond the robots)."""
    xs = [grid["x"], grid["x_ref"]]
    ys = [grid["y"], grid["y_ref"]]
    ext_x = [np.nanmin(a) for a in xs] + [np.nanmax(a) for a in xs]
    ext_y = [np.nanmin(a) for a in ys] + [np.nanmax(a) for a in ys]
    for r in scn.leaders:
        ext_x.append(r.goal[0])
        ext_y.append(r.goal[1])
    for o in scn.obstacles:
        if not o.moving:
            ext_x += [o.center[0] - o.radius, o.center[0] + o.radius]
            ext_y += [o.center[1] - o.radius, o.center[1] + o.radius]
    return min(ext_x) - pad, max(ext_x) + pad, min(ext_y) - pad, max(ext_y) + pad


def _new_plane(scn: Scenario, grid: Grid, legend_entries: int):
    """A figure sized to the data aspect ratio (equal axes) with room for a legend below."""
    x0, x1, y0, y1 = _plane_extent(scn, grid)
    below = legend_entries > 7
    legend_h = 0.25 * math.ceil(legend_entries / 2) + 0.7 if below else 0.0
    h = 7.0 * (y1 - y0) / max(x1 - x0, 1e-9)
    fig, (ax,) = _new(size=(8.0, float(np.clip(h + 1.2 + legend_h, 4.5, 11.0))))
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    return fig, ax


def _plane_legend(ax: Any, style: "_Style") -> None:
    n = len(ax.get_legend_handles_labels()[0])
    if n > 7:
        style.legend(ax, loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=2)
    else:
        style.legend(ax, loc="upper left")


def _draw_goals(ax: Any, scn: Scenario) -> None:
    tol = float(scn.planner["goal_tolerance"])
    for n, r in enumerate(scn.leaders):
        ax.plot(*r.goal, marker="*", ms=16, color="gold", mec="k", zorder=6,
                label="goal" if n == 0 else None, ls="none")
        ax.add_patch(Circle(r.goal, tol, fill=False, ls="--", ec="k", lw=0.8, zorder=5))
