"""Follower reference: the separation-bearing (l-psi) slot (paper eq. 22) made unicycle-feasible.

The slot point follows from the leader's pose (eq. 22)::

    x_s = x_i - d cos(theta_i) + l cos(psi + theta_i)
    y_s = y_i - d sin(theta_i) + l sin(psi + theta_i)

and its velocity from the leader's (v_i, w_i) (time derivative of eq. 22).  Instead of
copying theta_j = theta_i, the follower advances its own reference unicycle toward the
slot: desired velocity u = slot velocity + k_slot (slot - reference), passed through a
safety filter (Assumption 2: keep clear of obstacles, moving ones too, and of the other
robots), then steered like eq. (11).  The reference never reverses: if the slot lies
behind, it waits for the slot to come.  Heading and (v, w) are therefore those of a
unicycle, and when an obstacle is no longer near the k_slot term brings it back.

Safety filter (a first-order control-barrier condition per obstacle/robot): with h the
surface distance minus the safety margin and n the unit normal pointing away,
require n . (u - v_obstacle) >= -gamma h; a violated condition is fixed by the smallest
push along n.
"""
from __future__ import annotations

import math

import numpy as np

from .kanayama import wrap

GAMMA = 1.5             # 1/s, barrier rate
ANGULAR_ACCEL = 8.0     # rad/s^2
K_THETA = 4.0           # heading gain of the follower's steering (eq. 11)
SENSE_RANGE = 1.5       # m beyond the margin where the filter starts to look


def slot_point(xl, yl, thl, separation, bearing, d=0.0):
    """Eq. (22): the follower's desired position from its leader's pose."""
    return (xl - d * math.cos(thl) + separation * math.cos(bearing + thl),
            yl - d * math.sin(thl) + separation * math.sin(bearing + thl))


def slot_velocity(thl, vl, wl, separation, bearing, d=0.0):
    """Time derivative of eq. (22) along the leader's unicycle motion."""
    a = bearing + thl
    return (vl * math.cos(thl) + wl * (d * math.sin(thl) - separation * math.sin(a)),
            vl * math.sin(thl) + wl * (-d * math.cos(thl) + separation * math.cos(a)))


class FollowerPlanner:
    def __init__(self, start, separation: float, bearing: float, cfg: dict,
                 body_radius: float, castor_offset: float = 0.0):
        self.x, self.y, self.theta = (float(v) for v in start)
        self.v = self.w = 0.0
        self.l, self.psi, self.d = separation, bearing, castor_offset
        self.cfg = cfg
        self.body = body_radius
        self.prev_heading: float | None = None
        self.w_ff = 0.0
        self.filtered = False        # the safety filter changed u on the last tick

    def slot(self, leader) -> tuple[float, float]:
        return slot_point(leader.x, leader.y, leader.theta, self.l, self.psi, self.d)

    def _barrier(self, ux, uy, cx, cy, reach, ovx, ovy):
        """Apply one barrier condition; reach = obstacle radius + own body + margin."""
        dx, dy = self.x - cx, self.y - cy
        dc = math.hypot(dx, dy)
        h = dc - reach
        if h > SENSE_RANGE or dc < 1e-9:
            return ux, uy
        nx, ny = dx / dc, dy / dc
        rate = nx * (ux - ovx) + ny * (uy - ovy)
        need = -GAMMA * h
        if rate < need:
            ux += (need - rate) * nx
            uy += (need - rate) * ny
            self.filtered = True
        return ux, uy

    def desired_velocity(self, leader, obstacles, neighbours) -> tuple[float, float]:
        c = self.cfg
        sx, sy = self.slot(leader)
        fvx, fvy = slot_velocity(leader.theta, leader.v, leader.w, self.l, self.psi, self.d)
        ux = fvx + c["k_slot"] * (sx - self.x)
        uy = fvy + c["k_slot"] * (sy - self.y)
        self.filtered = False
        margin = c["safety_margin"]
        centers, radii, vels = obstacles
        if len(radii):
            near = np.hypot(centers[:, 0] - self.x, centers[:, 1] - self.y) - radii
            for i in np.flatnonzero(near < self.body + margin + SENSE_RANGE).tolist():
                ux, uy = self._barrier(ux, uy, centers[i, 0], centers[i, 1],
                                       radii[i] + self.body + margin, vels[i, 0], vels[i, 1])
        if neighbours is not None and len(neighbours):
            nb = np.asarray(neighbours, dtype=float).reshape(-1, 2)
            near = np.hypot(nb[:, 0] - self.x, nb[:, 1] - self.y)
            for i in np.flatnonzero(near < 2 * self.body + margin + SENSE_RANGE).tolist():
                ux, uy = self._barrier(ux, uy, nb[i, 0], nb[i, 1],
                                       2 * self.body + margin, 0.0, 0.0)
        return ux, uy

    def step(self, leader, obstacles, neighbours, dt: float):
        """Advance the follower's reference by dt; returns (x, y, theta, v, w)."""
        c = self.cfg
        ux, uy = self.desired_velocity(leader, obstacles, neighbours)
        speed = math.hypot(ux, uy)
        ct, st = math.cos(self.theta), math.sin(self.theta)
        if speed > 1e-3:
            heading = math.atan2(uy, ux)
            if self.prev_heading is not None and dt > 0:
                rate = wrap(heading - self.prev_heading) / dt
                self.w_ff += 0.3 * (max(-3.0, min(3.0, rate)) - self.w_ff)
            self.prev_heading = heading
            err = wrap(heading - self.theta)
            if math.cos(err) > 0.0:
                v_des = ux * ct + uy * st                    # eq. (11), k_p = 1
                w_des = self.w_ff + K_THETA * err
            else:                                            # slot behind: wait for it
                v_des = w_des = 0.0
        else:
            self.prev_heading = None
            self.w_ff = 0.0
            v_des = w_des = 0.0
        v_des = min(c["max_speed"], max(0.0, v_des))
        w_des = min(c["max_turn_rate"], max(-c["max_turn_rate"], w_des))
        dv = c["max_accel"] * dt
        dw = ANGULAR_ACCEL * dt
        self.v += min(dv, max(-dv, v_des - self.v))
        self.w += min(dw, max(-dw, w_des - self.w))
        th_mid = self.theta + 0.5 * self.w * dt
        self.x += self.v * math.cos(th_mid) * dt
        self.y += self.v * math.sin(th_mid) * dt
        self.theta = wrap(self.theta + self.w * dt)
        return self.x, self.y, self.theta, self.v, self.w
