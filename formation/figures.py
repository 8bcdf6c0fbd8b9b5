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

from pathlib import Path
from typing import Any, Mapping

import matplotlib

matplotlib.use("Agg", force=True)

import numpy as np  # noqa: E402

from formation.metrics import formation_errors, tracking_errors  # noqa: E402
from formation.plotting import (  # noqa: E402,F401  (DPI, MAX_POINTS, _envelope: importable here)
    DPI, MAX_LEGEND, MAX_POINTS, _draw_footprints, _draw_goals, _draw_moving_obstacles,
    _draw_static_obstacles, _envelope, _new, _new_plane, _no_data, _plane_legend, _save,
    _series, _stride, _Style, _time_axis, _title,
)
from formation.report import Grid, grid_from_rows  # noqa: E402
from formation.scenario import Scenario  # noqa: E402

N_SNAPSHOTS = 7          # footprint / moving-obstacle instants in fig4b

FIGURE_NAMES = (
    "fig4a_orientation.png", "fig4b_paths.png", "fig4c_tracking.png", "fig4d_velocity.png",
    "fig4e_errors.png", "fig4f_sliding.png", "fig4g_torques.png", "formation_error.png",
)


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
