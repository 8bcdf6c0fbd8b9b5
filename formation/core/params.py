"""Robot parameters (paper Table 1) as the controller knows them and as the plant is."""
from __future__ import annotations

from dataclasses import dataclass, replace


@dataclass(frozen=True)
class RobotParams:
    mass: float = 4.0               # m, kg
    inertia: float = 2.5            # I, kg m^2
    half_wheelbase: float = 0.15    # R, m (wheel base 2R = 0.30 m)
    wheel_radius: float = 0.03      # r, m
    max_wheel_torque: float = 1.0   # N m per wheel
    body_radius: float = 0.2        # m, for clearance and collisions
    castor_offset: float = 0.0      # d of eq. (14), (22), m

    @classmethod
    def nominal(cls, scn) -> "RobotParams":
        """What the controller knows: the [robot] section."""
        return cls(**scn.robot)

    @classmethod
    def true(cls, scn) -> "RobotParams":
        """The plant's robot: [robot] with [plant] mass and inertia where they differ."""
        return replace(cls.nominal(scn), mass=scn.plant["mass"], inertia=scn.plant["inertia"])
