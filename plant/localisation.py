"""Each robot's localisation source (e.g. a motion-capture or UWB fix) as the plant emulates it.

``Localisation(scn).measure(state (N, 5)) -> (N, 3)`` gives x, y, theta per robot with
optional Gaussian noise ([plant] pose_noise: std on x and y in m, theta gets std/5),
from a generator seeded by the scenario seed (reproducible runs).
"""
from __future__ import annotations

import numpy as np

from formation.core.angles import wrap


class Localisation:
    def __init__(self, n: int, noise: float, seed: int):
        self.n = n
        self.noise = float(noise)
        self.rng = np.random.default_rng([int(seed), 0x10CA1])
        self.scale = np.array([1.0, 1.0, 0.2]) * self.noise

    @classmethod
    def from_scenario(cls, scn) -> "Localisation":
        return cls(len(scn.robots), scn.plant["pose_noise"], scn.seed)

    def measure(self, state: np.ndarray) -> np.ndarray:
        pose = np.array(state[:, :3], dtype=float)
        if self.noise > 0.0:
            pose += self.rng.normal(size=(self.n, 3)) * self.scale
            pose[:, 2] = wrap(pose[:, 2])
        return pose
