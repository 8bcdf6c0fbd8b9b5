"""Follower reference: the separation-bearing (l-psi) slot (paper eq. 22) made unicycle-feasible.

The slot point follows from the leader's pose (eq. 22)::

    x_s = x_i - d cos(theta_i) + l cos(psi + theta_i)
    y_s = y_i - d sin(theta_i) + l sin(psi + theta_i)

and its velocity from the leader's (v_i, w_i) (time derivative of eq. 22).  Instead of
copying theta_j = theta_i, the follower advances its own reference unicycle toward the
slot: desired velocity u = slot velocity + k_slot (slot - reference), passed through a
safety filter (Assumption 2: keep clear of obstacles, moving ones too, and of the other
robots), then steered like eq. (11).  The reference never reverses: if the slot lies
just behind, it waits for the slot to come; farther behind, it turns toward it.  Heading and (v, w) are therefore those of a
unicycle, and when an obstacle is no longer near the k_slot term brings it back.

Safety filter (a first-order control-barrier condition per obstacle/robot): with h the
surface distance minus the safety margin and n the unit normal pointing away,
require n . (u - v_obstacle) >= -gamma h; a violated condition is fixed by the smallest
push along n.
"""
from __future__ import annotations

import math

from .kanayama import wrap

GAMMA = 1.5             # 1/s, barrier rate
ANGULAR_ACCEL = 2.0     # rad/s^2 (the robot itself manages ~4 at full torque)
K_THETA = 4.0           # heading gain of the follower's steering (eq. 11)
SENSE_RANGE = 1.5       # m beyond the margin where the filter starts to look
WAIT_RADIUS = 0.3       # m: a slot this close behind is waited for, not turned to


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
        self.filtered = False        # the safety filter changed u on the last tick

    def slot_turn_rate(self, leader) -> float:
        """Rotation rate of the slot's velocity vector (feed-forward for the heading).

        From eq. (22) differentiated twice along the leader's motion, leader
        accelerations neglected: p'' = v w h_perp - w^2 r_slot.
        """
        vx, vy = slot_velocity(leader.theta, leader.v, leader.w, self.l, self.psi, self.d)
        sp2 = vx * vx + vy * vy
        if sp2 < 0.0025:
            return 0.0
        th, v, w = leader.theta, leader.v, leader.w
        a = self.psi + th
        rx = -self.d * math.cos(th) + self.l * math.cos(a)
        ry = -self.d * math.sin(th) + self.l * math.sin(a)
        ax = -v * w * math.sin(th) - w * w * rx
        ay = v * w * math.cos(th) - w * w * ry
        return (vx * ay - vy * ax) / sp2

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
        reach_far = self.body + margin + SENSE_RANGE
        centers, radii, vels = obstacles
        for (cx, cy), ro, (ovx, ovy) in zip(centers.tolist(), radii.tolist(), vels.tolist()):
            if abs(cx - self.x) < ro + reach_far and abs(cy - self.y) < ro + reach_far:
                ux, uy = self._barrier(ux, uy, cx, cy, ro + self.body + margin, ovx, ovy)
        if neighbours is not None:
            pairs = neighbours.tolist() if hasattr(neighbours, "tolist") else neighbours
            reach = 2 * self.body + margin
            for nx, ny in pairs:
                if abs(nx - self.x) < reach + SENSE_RANGE and abs(ny - self.y) < reach + SENSE_RANGE:
                    ux, uy = self._barrier(ux, uy, nx, ny, reach, 0.0, 0.0)
        return ux, uy

    def hold(self, dt: float):
        """No usable leader pose: decelerate the reference to a controlled stop."""
        return self._advance(0.0, 0.0, dt)

    def step(self, leader, obstacles, neighbours, dt: float):
        """Advance the follower's reference by dt; returns (x, y, theta, v, w)."""
        c = self.cfg
        ux, uy = self.desired_velocity(leader, obstacles, neighbours)
        speed = math.hypot(ux, uy)
        ct, st = math.cos(self.theta), math.sin(self.theta)
        if speed > 1e-3:
            heading = math.atan2(uy, ux)
            err = wrap(heading - self.theta)
            # turn toward u no faster than the angular-acceleration limit can brake
            turn = math.copysign(min(K_THETA * abs(err), math.sqrt(1.6 * ANGULAR_ACCEL * abs(err))),
                                 err)
            sx, sy = self.slot(leader)
            if math.cos(err) > 0.0:
                v_des = ux * ct + uy * st                    # eq. (11), k_p = 1
                w_des = self.slot_turn_rate(leader) + turn
            elif math.hypot(sx - self.x, sy - self.y) < WAIT_RADIUS and not self.filtered:
                v_des = w_des = 0.0                          # slot just behind: let it come
            else:                                            # turn toward u, then drive
                v_des = 0.0
                w_des = turn
        else:
            v_des = w_des = 0.0
        return self._advance(v_des, w_des, dt)

    def _advance(self, v_des: float, w_des: float, dt: float):
        c = self.cfg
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
