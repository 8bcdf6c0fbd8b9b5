"""PNG figures of a run in the style of the paper's Fig. 4 (a)-(g) and Fig. 5.

``write_figures(scn, cols, outdir, metrics=None)`` writes::

    fig4a_orientation.png   leader orientation theta (actual and reference) vs t
    fig4b_paths.png         desired trajectories (references) of all robots, obstacles
                            (moving ones at several instants, with arrows and swept path),
                            robot footprints at regular intervals, start and goal
    fig4c_tracking.png      reference vs actual paths per robot
    fig4d_velocity.png      leader v and omega vs t
    fig4e_errors.png        tracking errors e1, e2, e3 of eq. (17) per robot
    fig4f_sliding.png       sliding surfaces s1, s2 per robot
    fig4g_torques.png       right and left wheel torques per robot
    formation_error.png     follower distance to its l-psi slot (eq. 22) vs t

The Agg backend is forced; figures are built with ``matplotlib.figure.Figure`` (no
pyplot global state), and every line is decimated to at most ~4000 points (min/max
envelope for time series, so chattering stays visible).
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Mapping

import matplotlib

matplotlib.use("Agg", force=True)

import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection, PatchCollection  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.patches import Circle  # noqa: E402

from formation.metrics import formation_errors, tracking_errors  # noqa: E402
from formation.report import Grid, grid_from_rows  # noqa: E402
from formation.scenario import Scenario  # noqa: E402

DPI = 110
MAX_POINTS = 4000
MAX_LEGEND = 10          # robots named in a legend; the rest are summarised
N_SNAPSHOTS = 7          # footprint / moving-obstacle instants in fig4b

FIGURE_NAMES = (
    "fig4a_orientation.png", "fig4b_paths.png", "fig4c_tracking.png", "fig4d_velocity.png",
    "fig4e_errors.png", "fig4f_sliding.png", "fig4g_torques.png", "formation_error.png",
)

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


# --- the figures -----------------------------------------------------------------------------------
def _fig_orientation(scn, grid, style, metrics, path):
    fig, (ax,) = _new()
    for r in scn.leaders:
        j = grid.col(r.id)
        c = style.colour[r.id]
        _series(ax, grid.t, np.unwrap(grid["theta"][:, j]), color=c, lw=1.5,
                label=style.lab(r.id, ": actual θ"))
        _series(ax, grid.t, np.unwrap(grid["theta_ref"][:, j]), color="k", lw=0.9, ls="--",
                label=style.lab(r.id, ": reference θ_r"))
    ax.set_ylabel("θ (rad, unwrapped)")
    _time_axis(ax)
    ax.set_title(_title(scn, "Fig. 4(a) Leader orientation"))
    style.legend(ax, loc="best")
    return _save(fig, path)


def _legend_entries(scn: Scenario, style: "_Style", fixed: int) -> int:
    return len(style.named) + fixed + (1 if any(not o.moving for o in scn.obstacles) else 0) \
        + (2 if any(o.moving for o in scn.obstacles) else 0)


def _fig_paths(scn, grid, style, metrics, path):
    fig, ax = _new_plane(scn, grid, _legend_entries(scn, style, 2))
    _draw_static_obstacles(ax, scn)
    T = len(grid.t)
    ticks = np.unique(np.linspace(0, T - 1, N_SNAPSHOTS).round().astype(int))
    _draw_moving_obstacles(ax, scn, grid.t[ticks], (grid.t[0], grid.t[-1]))
    idx = _stride(T)
    for rid in style.order:
        j = grid.col(rid)
        lead = scn.robot_by_id(rid).role == "leader"
        ax.plot(grid["x_ref"][idx, j], grid["y_ref"][idx, j], color=style.colour[rid],
                lw=1.8 if lead else 1.2, label=style.lab(rid, " desired path"), zorder=3)
        ax.plot(grid["x_ref"][0, j], grid["y_ref"][0, j], "o", color=style.colour[rid], ms=4)
    _draw_footprints(ax, scn, grid, style, ticks)
    _draw_goals(ax, scn)
    what = "Fig. 5 Desired trajectories with a moving obstacle" if any(
        o.moving for o in scn.obstacles) else "Fig. 4(b) Desired trajectories"
    ax.set_title(_title(scn, what) + f"\nfootprints every {_snap_dt(grid.t, ticks):.0f} s")
    _plane_legend(ax, style)
    return _save(fig, path)


def _snap_dt(t: np.ndarray, ticks: np.ndarray) -> float:
    return float(t[ticks[1]] - t[ticks[0]]) if len(ticks) > 1 else 0.0


def _fig_tracking(scn, grid, style, metrics, path):
    fig, ax = _new_plane(scn, grid, _legend_entries(scn, style, 2))
    _draw_static_obstacles(ax, scn, alpha=0.5)
    _draw_moving_obstacles(ax, scn, grid.t[[0, -1]], (grid.t[0], grid.t[-1]), label_times=True)
    idx = _stride(len(grid.t))
    rm = (metrics or {}).get("robots", {})
    for rid in style.order:
        j = grid.col(rid)
        c = style.colour[rid]
        m = rm.get(str(rid), {})
        extra = ""
        if m.get("rmse_x") is not None and len(style.order) <= 5:
            extra = f", RMSE x {m['rmse_x']:.3g} m, y {m['rmse_y']:.3g} m"
        ax.plot(grid["x_ref"][idx, j], grid["y_ref"][idx, j], color="k", lw=2.6, alpha=0.25,
                zorder=3, label="reference (wide grey)" if rid == style.order[0] else None)
        ax.plot(grid["x"][idx, j], grid["y"][idx, j], color=c, lw=1.0, zorder=4,
                label=style.lab(rid, " actual" + extra))
    _draw_goals(ax, scn)
    ax.set_title(_title(scn, "Fig. 4(c) Trajectory tracking: reference vs actual"))
    _plane_legend(ax, style)
    return _save(fig, path)


def _ref_velocity(grid: Grid, j: int) -> tuple[np.ndarray, np.ndarray]:
    """Reference v_r, w_r by finite differences of (x_ref, y_ref, theta_ref)."""
    t = grid.t
    if len(t) < 2:
        return np.zeros(len(t)), np.zeros(len(t))
    xr, yr, thr = grid["x_ref"][:, j], grid["y_ref"][:, j], np.unwrap(grid["theta_ref"][:, j])
    vx, vy, w = np.gradient(xr, t), np.gradient(yr, t), np.gradient(thr, t)
    return vx * np.cos(thr) + vy * np.sin(thr), w


def _fig_velocity(scn, grid, style, metrics, path):
    fig, (av, aw) = _new(2, size=(8.0, 5.5))
    for r in scn.leaders:
        j = grid.col(r.id)
        vr, wr = _ref_velocity(grid, j)
        c = style.colour[r.id]
        _series(av, grid.t, grid["v"][:, j], color=c, lw=1.4, label=style.lab(r.id, ": v"))
        _series(av, grid.t, vr, color="k", lw=0.8, ls="--",
                label=style.lab(r.id, ": reference v_r (d/dt of x_r, y_r)"))
        _series(aw, grid.t, grid["w"][:, j], color=c, lw=1.4, label=style.lab(r.id, ": ω"))
        _series(aw, grid.t, wr, color="k", lw=0.8, ls="--",
                label=style.lab(r.id, ": reference ω_r (d/dt of θ_r)"))
    vmax = scn.planner.get("max_speed")
    if vmax:
        av.axhline(vmax, color="0.5", ls=":", lw=0.8)
    av.set_ylabel("v (m/s)")
    aw.set_ylabel("ω (rad/s)")
    _time_axis(aw)
    av.set_title(_title(scn, "Fig. 4(d) Leader velocity profile"))
    style.legend(av, loc="best")
    style.legend(aw, loc="best")
    return _save(fig, path)


def _fig_errors(scn, grid, style, metrics, path):
    fig, axes = _new(3, size=(8.0, 7.0))
    e1, e2, e3 = tracking_errors(grid["x_ref"], grid["y_ref"], grid["theta_ref"],
                                 grid["x"], grid["y"], grid["theta"])
    for rid in style.order:
        j = grid.col(rid)
        for ax, e in zip(axes, (e1, e2, e3)):
            _series(ax, grid.t, e[:, j], color=style.colour[rid], lw=1.0,
                    label=style.lab(rid) if ax is axes[0] else None)
    for ax, name in zip(axes, ("e1 along-track (m)", "e2 cross-track (m)", "e3 heading (rad)")):
        ax.set_ylabel(name)
        ax.axhline(0.0, color="k", lw=0.5)
    _time_axis(axes[-1])
    axes[0].set_title(_title(scn, "Fig. 4(e) Tracking errors of eq. (17), robot frame"))
    style.legend(axes[0], loc="upper right")
    return _save(fig, path)


def _fig_sliding(scn, grid, style, metrics, path):
    fig, axes = _new(2, size=(8.0, 5.5))
    for rid in style.order:
        j = grid.col(rid)
        for ax, name in zip(axes, ("s1", "s2")):
            _series(ax, grid.t, grid[name][:, j], color=style.colour[rid], lw=1.0,
                    label=style.lab(rid) if ax is axes[0] else None)
    eps = scn.control.get("epsilon")
    for ax, name, unit in zip(axes, ("s1", "s2"), ("m/s", "rad/s")):
        ax.set_ylabel(f"{name} ({unit})")
        ax.axhline(0.0, color="k", lw=0.5)
        if eps and scn.control.get("switching") == "sat":
            for sgn in (1, -1):
                ax.axhline(sgn * eps, color="0.5", ls=":", lw=0.8,
                           label="boundary layer ±ε" if sgn == 1 and ax is axes[0] else None)
    _time_axis(axes[-1])
    axes[0].set_title(_title(scn, f"Fig. 4(f) Sliding surfaces s1, s2 "
                                  f"({scn.control.get('switching', '?')} switching)"))
    style.legend(axes[0], loc="upper right")
    return _save(fig, path)


def _fig_torques(scn, grid, style, metrics, path):
    fig, axes = _new(2, size=(8.0, 5.5))
    rm = (metrics or {}).get("robots", {})
    for rid in style.order:
        j = grid.col(rid)
        m = rm.get(str(rid), {})
        extra = f", rms {m['torque_rms']:.3g} N·m" if m.get("torque_rms") is not None else ""
        if m.get("chattering_index") is not None:
            extra += f", {m['chattering_index']:.3g} sign changes/s"
        for ax, name in zip(axes, ("tau_right", "tau_left")):
            _series(ax, grid.t, grid[name][:, j], color=style.colour[rid], lw=0.9,
                    label=style.lab(rid, extra) if ax is axes[0] else None)
    tmax = scn.robot.get("max_wheel_torque")
    for ax, name in zip(axes, ("τ right (N·m)", "τ left (N·m)")):
        ax.set_ylabel(name)
        if tmax:
            for sgn in (1, -1):
                ax.axhline(sgn * tmax, color="0.5", ls="--", lw=0.8,
                           label="torque limit" if sgn == 1 and ax is axes[0] else None)
    _time_axis(axes[-1])
    axes[0].set_title(_title(scn, "Fig. 4(g) Wheel torques, right and left"))
    style.legend(axes[0], loc="upper right")
    return _save(fig, path)


def _fig_formation(scn, grid, style, metrics, path):
    fig, (ax,) = _new()
    errs = formation_errors(scn, grid)
    rm = (metrics or {}).get("robots", {})
    for rid, e in errs.items():
        m = rm.get(str(rid), {})
        extra = ""
        if m.get("formation_error_rms") is not None:
            extra = f": rms {m['formation_error_rms']:.3g} m, max {m['formation_error_max']:.3g} m"
        _series(ax, grid.t, e, color=style.colour[rid], lw=1.1, label=style.lab(rid, extra))
    if not errs:
        _no_data(fig, ax, "no followers in this scenario")
    ax.axhline(0.0, color="k", lw=0.5)
    ax.set_ylabel("distance to slot (m)")
    _time_axis(ax)
    ax.set_title(_title(scn, "Formation error: follower to its l-ψ slot (eq. 22, leader's true pose)"))
    style.legend(ax, loc="upper right")
    return _save(fig, path)


_FIGURES = (_fig_orientation, _fig_paths, _fig_tracking, _fig_velocity, _fig_errors,
            _fig_sliding, _fig_torques, _fig_formation)


def write_figures(scn: Scenario, cols: Mapping[str, Any], outdir: str | Path,
                  metrics: Mapping[str, Any] | None = None) -> list[Path]:
    """Write the PNG figures of one run into ``outdir`` (created); returns their paths in
    the order of :data:`FIGURE_NAMES`.  ``metrics`` (from ``compute_metrics``) adds RMSE,
    torque and formation-error figures to the legends."""
    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    grid = grid_from_rows(cols, [r.id for r in scn.robots])
    if len(grid.t) == 0:
        raise ValueError("write_figures: the trajectory has no rows")
    style = _Style(scn)
    return [make(scn, grid, style, metrics, out / name)
            for make, name in zip(_FIGURES, FIGURE_NAMES)]
