"""metrics.json from trajectory arrays (vectorised numpy; no I/O).

The structure of :func:`compute_metrics` is fixed (other tools read it)::

    {"scenario", "sim_time", "wall_time", "collisions", "min_obstacle_clearance",
     "min_robot_distance", "robots": {"<id>": {...}}}

plus extra keys documented at :func:`compute_metrics`.  Values are plain Python
numbers / bools / ``None`` (never NaN or inf), so ``json.dumps(..., allow_nan=False)``
works directly.
"""
from __future__ import annotations

import math
import warnings
from typing import Any, Mapping

import numpy as np

from formation.core.angles import wrap
from formation.report import Grid, grid_from_rows
from formation.scenario import Scenario


def wrap_angle(a: Any) -> np.ndarray:
    """Wrap angles to (-pi, pi] (an error of exactly pi counts as +pi)."""
    w = wrap(np.asarray(a, dtype=float))                # [-pi, pi)
    return np.where(w == -math.pi, math.pi, w)


def tracking_errors(x_ref: Any, y_ref: Any, theta_ref: Any, x: Any, y: Any, theta: Any
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Robot-frame tracking errors (e1, e2, e3) of eq. (17); e3 wrapped to (-pi, pi]."""
    ex = np.asarray(x_ref, float) - np.asarray(x, float)
    ey = np.asarray(y_ref, float) - np.asarray(y, float)
    th = np.asarray(theta, float)
    c, s = np.cos(th), np.sin(th)
    return c * ex + s * ey, -s * ex + c * ey, wrap_angle(np.asarray(theta_ref, float) - th)


def slot_positions(x: Any, y: Any, theta: Any, separation: float, bearing: float,
                   castor_offset: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """The follower's slot (eq. 22) from its leader's pose (x, y, theta); separation and
    bearing may be arrays broadcasting against the pose arrays."""
    x, y, th = (np.asarray(a, float) for a in (x, y, theta))
    d = castor_offset
    l, psi = np.asarray(separation, float), np.asarray(bearing, float)
    return (x - d * np.cos(th) + l * np.cos(psi + th),
            y - d * np.sin(th) + l * np.sin(psi + th))


def formation_errors(scn: Scenario, grid: Grid) -> dict[int, np.ndarray]:
    """Follower id -> (T,) distance to its slot as the team's slots turn: in the chain frame
    (``frame_errors``; [follower] chain_frame, the default) or link by link (``link_errors``).
    The two are the same for a follower of the root leader."""
    if scn.follower.get("chain_frame", True):
        return frame_errors(scn, grid)
    return link_errors(scn, grid)


def link_errors(scn: Scenario, grid: Grid) -> dict[int, np.ndarray]:
    """Follower id -> (T,) distance from the follower to its eq.-(22) slot, computed from its
    leader's TRUE pose at the same tick (chains: the leader is ``spec.leader``)."""
    followers = [s for s in scn.robots if s.role == "follower"]
    if not followers:
        return {}
    d = float(scn.robot.get("castor_offset", 0.0))
    j = np.array([grid.col(s.id) for s in followers])
    i = np.array([grid.col(s.leader) for s in followers])
    sep = np.array([s.separation for s in followers], dtype=float)
    psi = np.array([s.bearing for s in followers], dtype=float)
    sx, sy = slot_positions(grid["x"][:, i], grid["y"][:, i], grid["theta"][:, i], sep, psi, d)
    err = np.hypot(grid["x"][:, j] - sx, grid["y"][:, j] - sy)          # (T, F)
    return {s.id: err[:, k] for k, s in enumerate(followers)}


def chain_roots(scn: Scenario) -> dict[int, int]:
    """Follower id -> the leader at the root of its chain."""
    by_id = {r.id: r for r in scn.robots}
    out = {}
    for s in scn.robots:
        rid = s.id
        while by_id[rid].role == "follower" and by_id[rid].leader in by_id:
            rid = by_id[rid].leader
        out[s.id] = rid
    return out


def frame_errors(scn: Scenario, grid: Grid) -> dict[int, np.ndarray]:
    """Follower id -> (T,) distance to its slot in the chain frame (Agent.use_chain_frame):
    eq. (22) from its leader's TRUE position, the l-psi offset turned by the chain's root
    leader's TRUE heading.  A follower of the root leader: ``link_errors``."""
    followers = [s for s in scn.robots if s.role == "follower"]
    if not followers:
        return {}
    roots = chain_roots(scn)
    d = float(scn.robot.get("castor_offset", 0.0))
    out = {}
    for s in followers:
        i, j, r = grid.col(s.leader), grid.col(s.id), grid.col(roots[s.id])
        th = grid["theta"][:, r]
        sx = grid["x"][:, i] - d * np.cos(th) + s.separation * np.cos(s.bearing + th)
        sy = grid["y"][:, i] - d * np.sin(th) + s.separation * np.sin(s.bearing + th)
        out[s.id] = np.hypot(grid["x"][:, j] - sx, grid["y"][:, j] - sy)
    return out


def commanded_errors(scn: Scenario, grid: Grid, slots) -> dict[int, np.ndarray]:
    """Follower id -> (T,) distance to the slot it was commanded (``slots`` (T, N, 2), the
    simulator's record: the contracted slot where the formation narrows,
    formation.core.slot); {} without such a record."""
    if slots is None:
        return {}
    slots = np.asarray(slots, dtype=float)
    T = len(grid.t)
    out = {}
    for s in scn.robots:
        if s.role == "follower":
            c = grid.col(s.id)
            out[s.id] = np.hypot(grid["x"][:, c] - slots[:T, c, 0], grid["y"][:, c] - slots[:T, c, 1])
    return out


def chain_depths(scn: Scenario) -> dict[int, int]:
    """Robot id -> depth in its chain (a leader 0, its followers 1, theirs 2, ...)."""
    by_id = {r.id: r for r in scn.robots}
    out: dict[int, int] = {}

    def depth(rid: int) -> int:
        if rid not in out:
            r = by_id[rid]
            out[rid] = 0 if r.role == "leader" or r.leader not in by_id else 1 + depth(r.leader)
        return out[rid]

    for r in scn.robots:
        depth(r.id)
    return out


OUTCOME_SLOT = 0.3      # m: a follower ending this close to its slot reached it
OUTCOME_REST = 5.0      # s at rest away from the goal at the end: no progress


def _outcome(spec, r: dict, grid: Grid, k: int, tol: float, ferr, collisions: int) -> str:
    """``reached`` | ``no_progress`` (at rest for the last OUTCOME_REST s, not there) |
    ``timeout`` (still moving at the end, not there) | ``collision``."""
    if collisions:
        return "collision"
    if spec.role == "leader":
        there = r["final_distance_to_goal"] is not None and r["final_distance_to_goal"] <= tol
    else:
        fin = ferr[np.isfinite(ferr)] if ferr is not None else []
        there = len(fin) > 0 and fin[-1] <= OUTCOME_SLOT
    if there:
        return "reached"
    t = grid.t
    if len(t) and t[-1] - t[0] >= OUTCOME_REST:
        late = t >= t[-1] - OUTCOME_REST
        x, y = grid["x"][late, k], grid["y"][late, k]
        if np.nanmax(np.hypot(x - x[-1], y - y[-1])) < 0.05:
            return "no_progress"
    return "timeout"


def obstacle_positions(scn: Scenario, t: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Obstacle centres at times t: cx, cy of shape (T, M) and radii (M,); centre = c0 + v t."""
    t = np.asarray(t, dtype=float).reshape(-1, 1)
    if not scn.obstacles:
        return np.zeros((len(t), 0)), np.zeros((len(t), 0)), np.zeros(0)
    c0 = np.array([o.center for o in scn.obstacles], dtype=float)
    vel = np.array([o.velocity for o in scn.obstacles], dtype=float)
    r = np.array([o.radius for o in scn.obstacles], dtype=float)
    return c0[:, 0] + vel[:, 0] * t, c0[:, 1] + vel[:, 1] * t, r


def _events(overlap: np.ndarray) -> np.ndarray:
    """Number of transitions into overlap along axis 0 (overlap at the first tick counts)."""
    if overlap.shape[0] == 0:
        return np.zeros(overlap.shape[1:], dtype=np.int64)
    ev = overlap[0].astype(np.int64)
    ev += np.count_nonzero(overlap[1:] & ~overlap[:-1], axis=0)
    return ev


def chattering_index(tau: Any, t: Any) -> float:
    """Torque sign changes per second.  Samples with ``|tau| < 1e-6`` are ignored (a sign
    change across a run of zeros counts once); the duration is ``t[-1] - t[0]``."""
    tau = np.asarray(tau, dtype=float).reshape(-1)
    t = np.asarray(t, dtype=float).reshape(-1)
    if len(t) < 2 or not t[-1] > t[0]:
        return 0.0
    sig = np.sign(tau[np.abs(tau) >= 1e-6])
    changes = int(np.count_nonzero(sig[1:] != sig[:-1]))
    return changes / float(t[-1] - t[0])


def _num(v: Any) -> float | None:
    """numpy scalar -> float, NaN/inf -> None (JSON null)."""
    v = float(v)
    return v if math.isfinite(v) else None


def _rms(a: np.ndarray) -> np.ndarray:
    """RMS along axis 0 ignoring NaN (missing samples); all-NaN / empty -> NaN."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        sq = np.square(a)
        out = np.sqrt(np.mean(sq, axis=0))
        if np.isnan(out).any():             # only irregular logs pay for nanmean
            out = np.sqrt(np.nanmean(sq, axis=0))
        return out


def compute_metrics(scn: Scenario, cols: Mapping[str, Any], wall_time: float,
                    slots: Any = None) -> dict[str, Any]:
    """Metrics of one run.

    Fixed keys: ``scenario``, ``sim_time`` (last t), ``wall_time``, ``collisions`` (contact
    EVENTS = transitions into overlap, robot-obstacle plus robot-robot pairs),
    ``min_obstacle_clearance`` (body circle to obstacle circle, negative = overlap; null
    without obstacles), ``min_robot_distance`` (body surface to body surface, i.e. centre
    distance - 2 body_radius; null with one robot), ``robots``: per id (string) ``role``,
    ``rmse_x``, ``rmse_y``, ``rmse_theta`` (eq. 56, reference - actual, all ticks, theta
    error wrapped), ``min_obstacle_clearance``, ``torque_rms`` (RMS over both wheels and
    all ticks); leaders: ``reached_goal``, ``time_to_goal`` (first t within
    goal_tolerance, else null); followers: ``formation_error_rms``/``_max`` (distance to
    the eq.-22 slot from the leader's true pose).

    Extra keys: ``real_time_factor``, ``ticks``, ``collisions_obstacle``,
    ``collisions_robot``, ``min_robot_center_distance``; per robot ``min_robot_distance``
    (to any other robot, body surfaces), ``chattering_index`` (mean over the two wheels,
    sign changes per second), ``final_distance_to_goal`` (leaders).

    Safety: per robot ``max_speed`` and ``max_turn_rate`` (|v|, |w| of the true state) and
    ``envelope_violations`` (transitions into |v| or |w| above its role's limit + 10 %,
    formation.core.envelope); the run-level ``envelope_violations`` sums them.  A run
    with collisions or envelope violations fails (``safety_failures``).
    """
    ids = [r.id for r in scn.robots]
    grid = grid_from_rows(cols, ids)
    t = grid.t
    T, N = len(t), len(ids)
    body = float(scn.robot["body_radius"])
    min_clear, coll_obs, coll_by_robot = _obstacle_contacts(scn, t, grid["x"], grid["y"], body, N)
    min_center, coll_rob = _robot_contacts(grid["x"], grid["y"], body, T, coll_by_robot)
    # --- physical envelope (true state) ---
    V, W = np.abs(grid["v"]), np.abs(grid["w"])
    env_events = _envelope_events(scn, V, W, T, N)
    robots = _robots(scn, grid, slots, V, W, body, min_clear, min_center, coll_by_robot,
                     env_events)
    sim_time = _num(t[-1]) if T else 0.0
    wall = float(wall_time)
    overall_center = np.min(min_center) if N else np.inf
    return {
        "scenario": scn.name,
        "sim_time": sim_time,
        "wall_time": wall,
        "collisions": coll_obs + coll_rob,
        "min_obstacle_clearance": _num(np.min(min_clear)) if N else None,
        "min_robot_distance": _num(overall_center - 2 * body),
        "robots": robots,
        # extra keys
        "real_time_factor": _num(sim_time / wall) if wall > 0 and sim_time is not None else None,
        "ticks": T,
        "collisions_obstacle": coll_obs,
        "collisions_robot": coll_rob,
        "min_robot_center_distance": _num(overall_center),
        "envelope_violations": int(env_events.sum()),
        "formation_error_rms_by_depth": _worst_by_depth(scn, robots),
        "outcomes": {str(spec.id): robots[str(spec.id)]["outcome"] for spec in scn.robots},
    }


def _worst_by_depth(scn: Scenario, robots: dict[str, dict[str, Any]]) -> dict[str, float]:
    """Per chain depth (string), the largest formation_error_rms of its followers."""
    by_depth: dict[int, list[float]] = {}
    for spec in scn.robots:
        if spec.role == "follower" and robots[str(spec.id)]["formation_error_rms"] is not None:
            by_depth.setdefault(robots[str(spec.id)]["depth"], []).append(
                robots[str(spec.id)]["formation_error_rms"])
    return {str(d): max(v) for d, v in sorted(by_depth.items())}


def _obstacle_contacts(scn: Scenario, t: np.ndarray, X: np.ndarray, Y: np.ndarray,
                       body: float, N: int) -> tuple[np.ndarray, int, np.ndarray]:
    """Robot-obstacle clearance and contact events: per robot the least clearance (body
    circle to obstacle circle), the events in all, per robot the events."""
    T = len(t)
    min_clear = np.full(N, np.inf)
    coll_obs = 0
    coll_by_robot = np.zeros(N, dtype=np.int64)      # contact events of each robot
    if scn.obstacles and T:
        cx, cy, rad = obstacle_positions(scn, t)
        for k in range(len(rad)):
            dx = X - cx[:, k:k + 1]
            dy = Y - cy[:, k:k + 1]
            d2 = dx * dx
            d2 += dy * dy
            m = np.sqrt(np.fmin.reduce(d2, axis=0)) - (body + rad[k])
            min_clear = np.fmin(min_clear, m)
            if (m < 0).any():
                ev = _events(d2 < (body + rad[k]) ** 2)
                coll_obs += int(ev.sum())
                coll_by_robot += ev
    return min_clear, coll_obs, coll_by_robot


def _robot_contacts(X: np.ndarray, Y: np.ndarray, body: float, T: int,
                    coll_by_robot: np.ndarray) -> tuple[np.ndarray, int]:
    """Robot-robot distance and contact events: per robot the least centre distance to any
    other, the events in all (each robot's added to ``coll_by_robot``)."""
    N = len(coll_by_robot)
    # (N, T) contiguous copies: row slices are contiguous, reductions along axis 1
    Xr, Yr = np.ascontiguousarray(X.T), np.ascontiguousarray(Y.T)
    min_pair_d2 = np.full(N, np.inf)      # per robot, squared centre distance to any other
    coll_rob = 0
    lim2 = (2 * body) ** 2
    if T:
        for i in range(N - 1):
            dx = Xr[i + 1:] - Xr[i]
            dy = Yr[i + 1:] - Yr[i]
            d2 = dx * dx
            d2 += dy * dy
            m = np.fmin.reduce(d2, axis=1)                  # (N-i-1,)
            min_pair_d2[i] = np.fmin(min_pair_d2[i], np.fmin.reduce(m))
            min_pair_d2[i + 1:] = np.fmin(min_pair_d2[i + 1:], m)
            touching = np.nonzero(m < lim2)[0]              # events only where contact occurs
            if len(touching):
                ev = _events((d2[touching] < lim2).T)
                coll_rob += int(ev.sum())
                coll_by_robot[i] += int(ev.sum())
                coll_by_robot[i + 1 + touching] += ev
    return np.sqrt(min_pair_d2), coll_rob


def _envelope_events(scn: Scenario, V: np.ndarray, W: np.ndarray, T: int, N: int) -> np.ndarray:
    """Per robot the transitions into |v| or |w| above its role's limit + 10 %."""
    from formation.core.envelope import MARGIN, role_limits
    env_events = np.zeros(N, dtype=np.int64)
    if T:
        lim = np.array([role_limits(scn, r.role) for r in scn.robots]) * (1.0 + MARGIN)
        env_events = _events((V > lim[:, 0]) | (W > lim[:, 1]))
    return env_events


def _robots(scn: Scenario, grid: Grid, slots, V, W, body: float, min_clear, min_center,
            coll_by_robot, env_events) -> dict[str, dict[str, Any]]:
    """The per-robot entries of metrics.json (keys in their order), by id (string)."""
    t = grid.t
    T = len(t)
    X, Y = grid["x"], grid["y"]
    # --- tracking (eq. 56) ---
    ex = grid["x_ref"] - X
    ey = grid["y_ref"] - Y
    eth = wrap_angle(grid["theta_ref"] - grid["theta"])
    rmse_x, rmse_y, rmse_th = _rms(ex), _rms(ey), _rms(eth)
    tau_rms = np.sqrt((_rms(grid["tau_right"]) ** 2 + _rms(grid["tau_left"]) ** 2) / 2)
    # --- formation ---
    ferr = formation_errors(scn, grid)
    cmd_err = commanded_errors(scn, grid, slots)
    depth = chain_depths(scn)
    # --- goals ---
    tol = float(scn.planner["goal_tolerance"])
    robots: dict[str, dict[str, Any]] = {}
    for k, spec in enumerate(scn.robots):
        r: dict[str, Any] = {
            "role": spec.role,
            "rmse_x": _num(rmse_x[k]),
            "rmse_y": _num(rmse_y[k]),
            "rmse_theta": _num(rmse_th[k]),
        }
        if spec.role == "leader":
            r.update(_goal(spec, X[:, k], Y[:, k], t, tol))
        else:
            r.update(_follower(ferr[spec.id], cmd_err.get(spec.id), T))
            r["depth"] = depth[spec.id]
        r["min_obstacle_clearance"] = _num(min_clear[k])
        r["max_speed"] = _num(np.fmax.reduce(V[:, k])) if T else None
        r["max_turn_rate"] = _num(np.fmax.reduce(W[:, k])) if T else None
        r["envelope_violations"] = int(env_events[k])
        r["torque_rms"] = _num(tau_rms[k])
        r["min_robot_distance"] = _num(min_center[k] - 2 * body)
        r["chattering_index"] = _num(0.5 * (chattering_index(grid["tau_right"][:, k], t)
                                             + chattering_index(grid["tau_left"][:, k], t)))
        r["outcome"] = _outcome(spec, r, grid, k, tol, ferr.get(spec.id),
                                coll_by_robot[k])
        robots[str(spec.id)] = r
    return robots


def _goal(spec, x: np.ndarray, y: np.ndarray, t: np.ndarray, tol: float) -> dict[str, Any]:
    """A leader's goal keys: reached, the first time within goal_tolerance, final distance."""
    r: dict[str, Any] = {}
    dist = np.hypot(x - spec.goal[0], y - spec.goal[1])
    hit = np.nonzero(dist <= tol)[0]
    r["reached_goal"] = bool(len(hit))
    r["time_to_goal"] = _num(t[hit[0]]) if len(hit) else None
    finite = dist[np.isfinite(dist)]
    r["final_distance_to_goal"] = _num(finite[-1]) if len(finite) else None
    return r


def _follower(e: np.ndarray, c: np.ndarray | None, T: int) -> dict[str, Any]:
    """A follower's formation error (true slot) and slot error (commanded slot) keys."""
    r: dict[str, Any] = {}
    r["formation_error_rms"] = _num(_rms(e))
    r["formation_error_max"] = _num(np.fmax.reduce(e)) if T else None
    r["formation_error_median"] = _num(np.nanmedian(e)) if T else None
    if c is not None:
        r["slot_error_rms"] = _num(_rms(c))
        r["slot_error_median"] = _num(np.nanmedian(c)) if T else None
        r["slot_error_max"] = _num(np.fmax.reduce(c)) if T else None
    return r


def safety_failures(metrics: Mapping[str, Any]) -> list[str]:
    """Why a run failed its safety invariants (empty: it did not): collisions and
    robots beyond their physical envelope.  Such a run must not exit 0."""
    out = []
    if metrics.get("collisions"):
        out.append(f"{metrics['collisions']} collision(s)")
    for rid, r in sorted(metrics.get("robots", {}).items()):
        if r.get("envelope_violations"):
            out.append(f"robot {rid} beyond its envelope (max speed {r.get('max_speed') or 0:.2f} m/s, "
                       f"turn rate {r.get('max_turn_rate') or 0:.2f} rad/s)")
    return out
