"""World: the obstacles, discs moving at constant velocity (static ones have velocity 0).
(protocol.messages.Obstacles is their wire message.)"""
from __future__ import annotations

import numpy as np


class World:
    """The scenario's obstacles over time."""

    def __init__(self, centers, radii, velocities):
        self.centers = np.asarray(centers, dtype=float).reshape(-1, 2)
        self.radii = np.asarray(radii, dtype=float).reshape(-1)
        self.velocities = np.asarray(velocities, dtype=float).reshape(-1, 2)

    @classmethod
    def from_scenario(cls, scn) -> "World":
        return cls([o.center for o in scn.obstacles], [o.radius for o in scn.obstacles],
                   [o.velocity for o in scn.obstacles])

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(centres (M, 2), radii (M,), velocities (M, 2)) at time t."""
        return self.centers + self.velocities * t, self.radii, self.velocities


def obstacle_rows(obstacles) -> list[tuple[float, float, float, float, float]]:
    """``(cx, cy, radius, vx, vy)`` per obstacle, plain floats, from a ``World.at(t)``
    tuple of arrays.  A list is taken to be such rows already and returned as it is, so a
    caller that steps many agents on the same obstacles converts them once per tick."""
    if isinstance(obstacles, list):
        return obstacles
    centers, radii, vels = obstacles
    return [(cx, cy, ro, ovx, ovy) for (cx, cy), ro, (ovx, ovy)
            in zip(centers.tolist(), radii.tolist(), vels.tolist())]
