"""Kanayama kinematic tracking controller (paper eq. 17-20)."""
from __future__ import annotations

import math

from .angles import wrap


def tracking_error(x_r, y_r, th_r, x, y, th):
    """Eq. (17): reference-minus-actual pose error in the robot frame (e1, e2, e3)."""
    dx, dy = x_r - x, y_r - y
    c, s = math.cos(th), math.sin(th)
    return c * dx + s * dy, -s * dx + c * dy, wrap(th_r - th)


def kanayama(e1, e2, e3, v_r, w_r, k1, k2, k3):
    """Eq. (20): velocity command v_c = [v_r cos e3 + k1 e1, w_r + k2 v_r e2 + k3 v_r sin e3]."""
    return (v_r * math.cos(e3) + k1 * e1,
            w_r + k2 * v_r * e2 + k3 * v_r * math.sin(e3))
