"""Obstacles: discs moving at constant velocity (static ones have velocity 0)."""
from __future__ import annotations

import numpy as np


class Obstacles:
    def __init__(self, centers, radii, velocities):
        self.centers = np.asarray(centers, dtype=float).reshape(-1, 2)
        self.radii = np.asarray(radii, dtype=float).reshape(-1)
        self.velocities = np.asarray(velocities, dtype=float).reshape(-1, 2)

    @classmethod
    def from_scenario(cls, scn) -> "Obstacles":
        return cls([o.center for o in scn.obstacles], [o.radius for o in scn.obstacles],
                   [o.velocity for o in scn.obstacles])

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(centres (M, 2), radii (M,), velocities (M, 2)) at time t."""
        return self.centers + self.velocities * t, self.radii, self.velocities
