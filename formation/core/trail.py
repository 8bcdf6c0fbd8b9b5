"""A robot's trail: where it has been, for its followers' places in a column
(formation.core.slot, contraction)."""
from __future__ import annotations

import math
from collections import deque

TRAIL_STEP = 0.05       # m between stored trail points
TRAIL_POINTS = 800      # 40 m of trail


class Trail:
    """Where a robot has been (newest last, TRAIL_STEP apart, TRAIL_POINTS kept)."""

    def __init__(self):
        self.pts: deque = deque(maxlen=TRAIL_POINTS)

    def add(self, x: float, y: float) -> None:
        pts = self.pts
        if not pts or math.hypot(x - pts[-1][0], y - pts[-1][1]) >= TRAIL_STEP:
            pts.append((x, y))

    def distance_to(self, x: float, y: float, theta: float, d0: float, d1: float,
                    px: float, py: float) -> float:
        """Distance from (px, py) to the trail behind (x, y) between ``d0`` and ``d1``
        metres back along it (straight back along ``theta`` beyond the stored trail)."""
        ax, ay, _ = self.point(x, y, theta, d0)
        best = math.hypot(px - ax, py - ay)
        done = d0
        step = 0.25
        while done < d1:                       # a polyline through points step apart
            done = min(d1, done + step)
            bx, by, _ = self.point(x, y, theta, done)
            best = min(best, segment_gap(ax, ay, bx, by, px, py))
            ax, ay = bx, by
        return best

    def point(self, x: float, y: float, theta: float, dist: float) -> tuple[float, float, float]:
        """The point ``dist`` behind (x, y) along the trail, and the trail's heading there
        (straight back along ``theta`` beyond the stored trail)."""
        px, py = x, y
        left = dist
        hx = hy = None                         # the last segment walked (its heading: once)
        for qx, qy in reversed(self.pts):
            dx, dy = px - qx, py - qy
            seg = math.hypot(dx, dy)
            if seg < 1e-9:
                continue
            if seg >= left:
                f = left / seg
                return px + f * (qx - px), py + f * (qy - py), math.atan2(dy, dx)
            hx, hy = dx, dy
            left -= seg
            px, py = qx, qy
        heading = theta if hx is None else math.atan2(hy, hx)
        return px - left * math.cos(heading), py - left * math.sin(heading), heading


def segment_gap(ax, ay, bx, by, cx, cy) -> float:
    """Distance from the segment a-b to the point c."""
    dx, dy = bx - ax, by - ay
    L2 = dx * dx + dy * dy
    u = 0.0 if L2 < 1e-12 else min(1.0, max(0.0, ((cx - ax) * dx + (cy - ay) * dy) / L2))
    return math.hypot(ax + u * dx - cx, ay + u * dy - cy)
