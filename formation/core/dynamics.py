"""Wheel-torque dynamics of the differential-drive robot (paper eq. 30, 35-37, 45-47).

State per robot: ``[x, y, theta, v, w]``; input ``tau = [tau_right, tau_left]`` (N m).
With the centre of mass on the axle (d = 0) the reduced dynamics are
``v' = E tau + delta`` (eq. 47) with ``E = Mbar^-1 Bbar`` (eq. 37).
"""
from __future__ import annotations

import math

import numpy as np

from .angles import wrap
from .params import RobotParams


def input_matrix(p: RobotParams) -> np.ndarray:
    """E of eq. (37): maps [tau_r, tau_l] to [v', w']."""
    m, inertia, big_r, r = p.mass, p.inertia, p.half_wheelbase, p.wheel_radius
    return np.array([[1.0 / (m * r), 1.0 / (m * r)],
                     [big_r / (inertia * r), -big_r / (inertia * r)]])


def input_matrix_inverse(p: RobotParams) -> np.ndarray:
    """E^-1 as written under eq. (43): (r / 2R) [[R m, I], [R m, -I]]."""
    m, inertia, big_r, r = p.mass, p.inertia, p.half_wheelbase, p.wheel_radius
    return (r / (2.0 * big_r)) * np.array([[big_r * m, inertia], [big_r * m, -inertia]])


def wheel_speeds(v, w, p: RobotParams):
    """Body (v, w) -> wheel angular speeds (right, left) in rad/s."""
    r, big_r = p.wheel_radius, p.half_wheelbase
    return (v + big_r * w) / r, (v - big_r * w) / r


def body_velocity(omega_right, omega_left, p: RobotParams):
    """Wheel angular speeds (rad/s) -> body (v, w): v = r(w_r + w_l)/2, w = r(w_r - w_l)/2R."""
    r, big_r = p.wheel_radius, p.half_wheelbase
    return r * (omega_right + omega_left) / 2.0, r * (omega_right - omega_left) / (2.0 * big_r)


BRAKE_FULL_SPEED = 5.0   # rad/s of wheel speed from which the watchdog brake is at full torque


def watchdog_brake(omega: float, brake_torque: float) -> float:
    """Forward-positive wheel torque of an axis whose watchdog expired (no torque command
    for its timeout): it brakes its own wheel, at most ``brake_torque``, proportionally
    below BRAKE_FULL_SPEED so it never reverses (a VESC-style timeout brake; 0 = idle,
    the wheel coasts as with ODrive's plain IDLE)."""
    return -brake_torque * max(-1.0, min(1.0, omega / BRAKE_FULL_SPEED))


SCALAR_MAX_ROBOTS = 8   # up to this many robots the plant integrates in plain Python


class Disturbance:
    """Bounded additive disturbance delta(t) on (v', w') (eq. 46): |delta_i| <= amplitude.

    Two sinusoids per channel with seeded random phases and periods near ``period``.
    """

    def __init__(self, n: int, amplitude: float, period: float, seed: int):
        rng = np.random.default_rng(seed)
        self.amplitude = amplitude
        self.phase = rng.uniform(0, 2 * math.pi, size=(n, 2, 2))
        self.omega = 2 * math.pi / (period * rng.uniform(0.7, 1.3, size=(n, 2, 1))
                                    * np.array([1.0, 0.37]))

    def __call__(self, t: float) -> np.ndarray | float:
        if self.amplitude == 0.0:
            return 0.0
        s = np.sin(self.omega * t + self.phase)          # (n, 2 channels, 2 sinusoids)
        return self.amplitude * (0.6 * s[..., 0] + 0.4 * s[..., 1])


class Plant:
    """The true robots, all of them, vectorised: the only holder of ground truth.

    ``step(tau, dt, t)`` holds the wheel torques (clipped to the true torque limit) and
    the disturbance over ``dt`` and integrates v, w exactly and the pose with the midpoint
    rule on ``substeps`` sub-intervals (eq. 30 with d = 0, eq. 47).
    """

    def __init__(self, params: RobotParams, starts, disturbance: float = 0.0,
                 disturbance_period: float = 7.0, seed: int = 0, substeps_per_s: float = 1000.0):
        starts = np.asarray(starts, dtype=float).reshape(-1, 3)
        self.n = len(starts)
        self.params = params
        self.E = input_matrix(params)
        self.state = np.zeros((self.n, 5))
        self.state[:, :3] = starts
        self.disturbance = Disturbance(self.n, disturbance, disturbance_period, seed)
        self.substeps_per_s = substeps_per_s
        self.applied = np.zeros((self.n, 2))
        self._grid: dict[float, tuple[int, float, np.ndarray]] = {}

    @classmethod
    def from_scenario(cls, scn) -> "Plant":
        return cls(RobotParams.true(scn), [r.start for r in scn.robots],
                   disturbance=scn.plant["disturbance"],
                   disturbance_period=scn.plant["disturbance_period"], seed=scn.seed,
                   substeps_per_s=scn.plant["physics_rate_hz"])

    def _midpoints(self, dt: float) -> tuple[int, float, np.ndarray]:
        cached = self._grid.get(dt)
        if cached is None:
            k = max(1, int(round(dt * self.substeps_per_s)))
            h = dt / k
            cached = self._grid[dt] = (k, h, (np.arange(k) + 0.5) * h)
        return cached

    def step(self, tau, dt: float, t: float = 0.0) -> np.ndarray:
        lim = self.params.max_wheel_torque
        tau = np.asarray(tau, dtype=float).reshape(self.n, 2)
        tau = np.minimum(np.maximum(tau, -lim), lim)
        self.applied = tau
        acc = tau @ self.E.T + self.disturbance(t)       # (n, 2): v', w'  (eq. 47)
        if self.n <= SCALAR_MAX_ROBOTS:
            self._integrate_scalar(acc.tolist(), dt)
        else:
            self._integrate_vector(acc, dt)
        return self.state

    def _integrate_vector(self, acc: np.ndarray, dt: float) -> None:
        """Numpy over robots: v, w linear in time over the step, theta quadratic; the
        midpoint rule on the k sub-intervals for x, y."""
        k, h, tm = self._midpoints(dt)
        s = self.state
        v_m = s[:, 3:4] + acc[:, 0:1] * tm                # (n, k)
        th_m = s[:, 2:3] + s[:, 4:5] * tm + (0.5 * acc[:, 1:2]) * (tm * tm)
        s[:, 0] += h * (v_m * np.cos(th_m)).sum(axis=1)
        s[:, 1] += h * (v_m * np.sin(th_m)).sum(axis=1)
        s[:, 2] += s[:, 4] * dt + 0.5 * acc[:, 1] * dt * dt
        s[:, 3] += acc[:, 0] * dt
        s[:, 4] += acc[:, 1] * dt
        s[:, 2] = wrap(s[:, 2])

    def _integrate_scalar(self, acc: list, dt: float) -> None:
        """The same integration as ``_integrate_vector``, robot by robot in plain
        Python: faster than numpy's per-call overhead for a handful of robots."""
        k, h, tm = self._midpoints(dt)
        tms = tm.tolist()
        rows = self.state.tolist()
        cos, sin = math.cos, math.sin
        for row, (a, al) in zip(rows, acc):
            x, y, th, v, w = row
            sx = sy = 0.0
            for t in tms:
                vm = v + a * t
                thm = th + w * t + 0.5 * al * t * t
                sx += vm * cos(thm)
                sy += vm * sin(thm)
            row[0] = x + h * sx
            row[1] = y + h * sy
            row[2] = wrap(th + w * dt + 0.5 * al * dt * dt)
            row[3] = v + a * dt
            row[4] = w + al * dt
        self.state[:] = rows
