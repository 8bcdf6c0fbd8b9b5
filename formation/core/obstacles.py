"""Obstacles of a world sample propagated to a robot's tick.

The plant publishes the obstacle world at its own rate, stamped with its scenario time;
a robot moves each obstacle on along its velocity (the world's motion is linear,
formation.core.world) to the tick it controls at, so the safety filter sees the obstacles
where they are now, not where they were when the sample was taken.
"""
from __future__ import annotations

import numpy as np


def propagated(centers, radii, velocities, dt: float):
    """(centers (M, 2) moved on by dt, radii (M,), velocities (M, 2)): the tuple the core's
    Agent.step takes as ``obstacles``."""
    vel = np.asarray(velocities, float).reshape(-1, 2)
    return (np.asarray(centers, float).reshape(-1, 2) + vel * dt,
            np.asarray(radii, float), vel)


def propagated_rows(centers, radii, velocities, dt: float) -> list:
    """:func:`propagated` as the core's obstacle rows (formation.core.world.obstacle_rows),
    from plain sequences of floats, without the arrays: the same floats (c + v dt)."""
    return [(cx + vx * dt, cy + vy * dt, r, vx, vy)
            for (cx, cy), r, (vx, vy) in zip(centers, radii, velocities)]


def is_static(velocities) -> bool:
    """No obstacle moves: the rows are the same at every time."""
    return not any(vx or vy for vx, vy in velocities)
