"""Trajectory CSV I/O, (T, N) grid <-> row conversion, and the human-readable summary table.

A *trajectory* is ``cols: dict[str, np.ndarray]`` holding exactly the columns of
:data:`TRAJECTORY_COLUMNS`, one row per robot per control tick, rows ordered by tick
then robot (``robot`` = integer robot id).  The simulator keeps its log as (T, N)
arrays; :func:`rows_from_grid` flattens them into that row order and
:func:`grid_from_rows` (used by metrics and figures) reshapes them back.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

TRAJECTORY_COLUMNS: tuple[str, ...] = (
    "t", "robot", "x_ref", "y_ref", "theta_ref", "x", "y", "theta",
    "v", "w", "tau_right", "tau_left", "s1", "s2",
)
FLOAT_COLUMNS: tuple[str, ...] = tuple(c for c in TRAJECTORY_COLUMNS if c not in ("t", "robot"))

# t: 12 significant digits (microsecond resolution up to 1e6 s); robot: int;
# everything else: 9 significant digits (1e-7 m at 25 m, far below any error we report).
_ROW_FORMAT = ",".join(
    "%.12g" if c == "t" else "%d" if c == "robot" else "%.9g" for c in TRAJECTORY_COLUMNS
)


def _check_columns(cols: Mapping[str, Any]) -> int:
    missing = [c for c in TRAJECTORY_COLUMNS if c not in cols]
    extra = [c for c in cols if c not in TRAJECTORY_COLUMNS]
    if missing or extra:
        raise ValueError(f"trajectory columns: missing {missing}, unexpected {extra}")
    lengths = {c: len(np.asarray(cols[c]).reshape(-1)) for c in TRAJECTORY_COLUMNS}
    if len(set(lengths.values())) != 1:
        raise ValueError(f"trajectory columns differ in length: {lengths}")
    return lengths["t"]


def write_trajectory_csv(path: str | Path, cols: Mapping[str, Any]) -> Path:
    """Write a trajectory as CSV: one header line, then one line per row."""
    _check_columns(cols)
    table = np.column_stack([np.asarray(cols[c], dtype=float).reshape(-1)
                             for c in TRAJECTORY_COLUMNS])
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    body = "\n".join(map(_ROW_FORMAT.__mod__, map(tuple, table.tolist())))
    with open(p, "w", encoding="ascii", newline="\n") as f:
        f.write(",".join(TRAJECTORY_COLUMNS) + "\n")
        if body:
            f.write(body + "\n")
    return p


def read_trajectory_csv(path: str | Path) -> dict[str, np.ndarray]:
    """Read a CSV written by :func:`write_trajectory_csv`; columns are matched by header name."""
    p = Path(path)
    with open(p, encoding="ascii") as f:
        header = f.readline().strip().split(",")
        missing = [c for c in TRAJECTORY_COLUMNS if c not in header]
        if missing:
            raise ValueError(f"{p}: trajectory CSV lacks columns {missing} (header: {header})")
        rest = f.read()
    if rest.strip():
        data = np.loadtxt(rest.splitlines(), delimiter=",", dtype=float, ndmin=2)
    else:
        data = np.zeros((0, len(header)))
    if data.shape[1] != len(header):
        raise ValueError(f"{p}: {data.shape[1]} fields per row, header has {len(header)}")
    out: dict[str, np.ndarray] = {}
    for c in TRAJECTORY_COLUMNS:
        col = data[:, header.index(c)]
        out[c] = col.astype(np.int64) if c == "robot" else np.ascontiguousarray(col)
    return out


# --- grid <-> rows -------------------------------------------------------------------------
@dataclass(frozen=True)
class Grid:
    """A trajectory reshaped to one row per tick: ``fields[name]`` is (T, N), column k = ``ids[k]``.

    Missing samples (irregular logs) are NaN.
    """
    t: np.ndarray                  # (T,)
    ids: np.ndarray                # (N,) int robot ids, in order of columns
    fields: dict[str, np.ndarray]  # name -> (T, N) for every column except t and robot

    def col(self, rid: int) -> int:
        hits = np.nonzero(self.ids == rid)[0]
        if not len(hits):
            raise KeyError(f"robot {rid} has no rows in the trajectory")
        return int(hits[0])

    def __getitem__(self, name: str) -> np.ndarray:
        return self.fields[name]


def rows_from_grid(t: Any, ids: Any, fields: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """(T,) times, (N,) ids and (T, N) arrays per column -> trajectory ``cols`` (tick-major rows)."""
    t = np.asarray(t, dtype=float).reshape(-1)
    ids = np.asarray(ids, dtype=np.int64).reshape(-1)
    T, N = len(t), len(ids)
    cols: dict[str, np.ndarray] = {
        "t": np.repeat(t, N),
        "robot": np.tile(ids, T),
    }
    for c in FLOAT_COLUMNS:
        if c not in fields:
            raise ValueError(f"rows_from_grid: missing column {c!r}")
        a = np.asarray(fields[c], dtype=float)
        if a.shape != (T, N):
            raise ValueError(f"rows_from_grid: {c} has shape {a.shape}, expected {(T, N)}")
        cols[c] = a.reshape(-1).copy()
    return cols


def grid_from_rows(cols: Mapping[str, Any], ids: Any = None) -> Grid:
    """Trajectory rows -> :class:`Grid`.  Fast path for the regular layout (every tick has
    every robot, rows ordered by tick then robot); any other layout is scattered by
    (t, robot) with NaN for missing samples.  ``ids`` fixes the column order."""
    n = _check_columns(cols)
    t = np.asarray(cols["t"], dtype=float).reshape(-1)
    robot = np.asarray(cols["robot"]).reshape(-1).astype(np.int64)
    present = np.unique(robot)
    if ids is None:
        # order of first appearance
        first = np.unique(robot, return_index=True)[1]
        ids_arr = robot[np.sort(first)]
    else:
        ids_arr = np.asarray(list(ids), dtype=np.int64)
    N = len(ids_arr)
    if n == 0 or N == 0:
        return Grid(np.zeros(0), ids_arr, {c: np.zeros((0, N)) for c in FLOAT_COLUMNS})
    if N == len(present) and n % N == 0:
        T = n // N
        r2 = robot.reshape(T, N)
        t2 = t.reshape(T, N)
        if (r2 == ids_arr[None, :]).all() and (t2 == t2[:, :1]).all():
            return Grid(t2[:, 0].copy(), ids_arr,
                        {c: np.asarray(cols[c], dtype=float).reshape(T, N) for c in FLOAT_COLUMNS})
    # general layout: scatter by (tick, robot)
    tu, ti = np.unique(t, return_inverse=True)
    order = np.argsort(ids_arr)
    pos = np.searchsorted(ids_arr[order], robot)
    pos = np.clip(pos, 0, N - 1)
    ok = ids_arr[order][pos] == robot
    ri = order[pos]
    fields = {}
    for c in FLOAT_COLUMNS:
        g = np.full((len(tu), N), np.nan)
        g[ti[ok], ri[ok]] = np.asarray(cols[c], dtype=float).reshape(-1)[ok]
        fields[c] = g
    return Grid(tu, ids_arr, fields)


# --- metrics.json and the summary table -------------------------------------------------------
def write_metrics_json(path: str | Path, metrics: Mapping[str, Any]) -> Path:
    """Write metrics as indented JSON (NaN/inf never appear: metrics uses null)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(metrics, indent=2, allow_nan=False) + "\n")
    return p


def _fmt(value: Any, width: int, digits: int = 4) -> str:
    if value is None:
        s = "-"
    elif isinstance(value, bool):
        s = "yes" if value else "no"
    elif isinstance(value, int):
        s = str(value)
    elif isinstance(value, float):
        if not math.isfinite(value):
            s = str(value)
        elif value != 0 and (abs(value) < 10 ** -(digits - 1) or abs(value) >= 10 ** 6):
            s = f"{value:.{digits - 2}e}"
        else:
            s = f"{value:.{digits}f}"
    else:
        s = str(value)
    return s.rjust(width)


_TABLE = (  # (heading, width, getter)
    ("id", 4, lambda rid, r: rid),
    ("role", 9, lambda rid, r: r.get("role")),
    ("rmse_x", 9, lambda rid, r: r.get("rmse_x")),
    ("rmse_y", 9, lambda rid, r: r.get("rmse_y")),
    ("rmse_th", 9, lambda rid, r: r.get("rmse_theta")),
    ("form_rms", 9, lambda rid, r: r.get("formation_error_rms")),
    ("form_max", 9, lambda rid, r: r.get("formation_error_max")),
    ("min_clr", 9, lambda rid, r: r.get("min_obstacle_clearance")),
    ("tau_rms", 9, lambda rid, r: r.get("torque_rms")),
    ("v_max", 7, lambda rid, r: r.get("max_speed")),
    ("goal", 5, lambda rid, r: r.get("reached_goal")),
    ("t_goal", 8, lambda rid, r: r.get("time_to_goal")),
)


def _id_key(k: Any) -> tuple[int, Any]:
    try:
        return (0, int(k))
    except (TypeError, ValueError):
        return (1, str(k))


def summary_table(metrics: Mapping[str, Any]) -> str:
    """A fixed-width text table of a metrics dict (as made by ``metrics.compute_metrics``)."""
    sim = metrics.get("sim_time")
    wall = metrics.get("wall_time")
    rtf = metrics.get("real_time_factor")
    if rtf is None and sim is not None and wall:
        rtf = sim / wall

    def num(v: Any, spec: str) -> str:
        return "-" if v is None else format(v, spec)

    lines = [
        f"scenario {metrics.get('scenario')}: sim_time {num(sim, '.2f')} s, "
        f"wall_time {num(wall, '.3f')} s, real-time factor {num(rtf, '.1f')}x",
        f"collisions {metrics.get('collisions')} "
        f"(obstacle {metrics.get('collisions_obstacle', '-')}, "
        f"robot {metrics.get('collisions_robot', '-')}), "
        f"min obstacle clearance {num(metrics.get('min_obstacle_clearance'), '.3f')} m, "
        f"min robot distance {num(metrics.get('min_robot_distance'), '.3f')} m (body surfaces), "
        f"envelope violations {metrics.get('envelope_violations', '-')}",
    ]
    head = " ".join(h.rjust(w) for h, w, _ in _TABLE)
    lines += [head, "-" * len(head)]
    robots = metrics.get("robots", {})
    for rid in sorted(robots, key=_id_key):
        r = robots[rid]
        lines.append(" ".join(_fmt(get(rid, r), w) for _, w, get in _TABLE))
    lines.append("units: m, rad, N*m, s; form_* = distance to the l-psi slot (eq. 22); "
                 "min_clr = body-to-obstacle surface distance")
    return "\n".join(lines)
