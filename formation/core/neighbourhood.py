"""Which other robots a robot must hear, and how often (issue 14): the neighbourhood rule.

The safety filter (formation.core.slot.robots_near, the leader planner's speed cap) uses
another robot only while it is within ``box = 2 body + margin + SENSE_RANGE`` of the
robot's *reference* per axis (a Chebyshev box); the reference stays within
``TRACK_LIMIT`` (0.5 m, formation.core.envelope) of the robot or the robot halts.  So a
robot needs robot j's pose whenever |p_i - p_j|_inf <= box + TRACK_LIMIT, and it needs
it *already there* when j gets that close: the rule covers the square of half-width

    radius = box + TRACK_LIMIT + closing_speed * LAG

around the robot's own estimate, where closing_speed is twice the fastest role's limit
+ 10 % (the envelope halts anything faster) and LAG the time from "j could matter" to
"j's pose is in the table": a (re-)declared subscription in force (a tick plus routing)
and the next decimated sample (NEAR_EVERY ticks).

Zenoh means: every robot also puts its pose every NEAR_EVERY-th tick on
``robot/<id>/near/<cx>/<cy>`` (protocol.keys.near_key), (cx, cy) = the cell of side
``cell`` it is in; a robot subscribes to ``robot/*/near/<cx>/<cy>`` for every cell that
meets its square (``Neighbourhood.update``: cells meeting the square of ``radius`` are
added at once, cells that no longer meet the square of ``radius + hysteresis`` are
dropped).  What a robot receives is then bounded by the robots in a few cells, at the
decimated rate, whatever the team's size.  The leader's pose (and a leader's direct
followers', which it waits for) stay on the full-rate key ``robot/<id>/pose``.

Pure: numbers in, numbers out (tests/core/test_neighbourhood.py).
"""
from __future__ import annotations

import math

from .envelope import MARGIN as ENVELOPE_MARGIN
from .envelope import TRACK_LIMIT
from .slot import SENSE_RANGE

NEAR_EVERY = 20          # ticks between two puts on the near key (5 Hz at 100 Hz)
ROUTE_TIME = 0.05        # s: a new subscription in force at the publisher (a tick + routing, generous)
CELLS_PER_RADIUS = 1.0   # cell side = radius / this
_EMPTY: frozenset = frozenset()


def filter_box(scn) -> float:
    """Half-width of the per-axis box in which the safety filter (followers) or the
    leader planner's speed cap looks at another robot."""
    # both use [follower] safety_margin (formation.core.agent: the planner's robot_margin)
    return 2.0 * float(scn.robot["body_radius"]) + float(scn.follower["safety_margin"]) + SENSE_RANGE


def top_speed(scn) -> float:
    """The fastest any robot of the team can go before its envelope halts it."""
    from .envelope import role_limits
    return max(role_limits(scn, "leader")[0], role_limits(scn, "follower")[0]) * (1.0 + ENVELOPE_MARGIN)


def lag(rate_hz: float, near_every: int = NEAR_EVERY, route_time: float = ROUTE_TIME) -> float:
    """Worst time from "robot j is within the radius" to "its pose is in the table": the
    tick that notices the cell (1/rate), the subscription's routing, the next decimated put."""
    return 1.0 / rate_hz + route_time + near_every / rate_hz


def need_radius(box: float, speed: float, lag_s: float) -> float:
    return box + TRACK_LIMIT + 2.0 * speed * lag_s


class Neighbourhood:
    """The cells a robot subscribes to, re-computed from its position every tick."""

    def __init__(self, radius: float, cell: float | None = None, hysteresis: float | None = None):
        if not radius > 0:
            raise ValueError("radius must be > 0")
        self.radius = float(radius)
        self.cell = float(cell) if cell else self.radius / CELLS_PER_RADIUS
        self.hysteresis = 0.25 * self.cell if hysteresis is None else float(hysteresis)
        self.cells: frozenset[tuple[int, int]] = frozenset()
        self._bounds: tuple[int, int, int, int] | None = None     # of the last update

    @classmethod
    def for_scenario(cls, scn, near_every: int = NEAR_EVERY) -> "Neighbourhood":
        rate = float(scn.control["rate_hz"])
        return cls(need_radius(filter_box(scn), top_speed(scn), lag(rate, near_every)))

    def cell_of(self, x: float, y: float) -> tuple[int, int]:
        c = self.cell
        return (math.floor(x / c), math.floor(y / c))

    def square(self, x: float, y: float, half: float) -> frozenset[tuple[int, int]]:
        """The cells that meet the square [x - half, x + half] x [y - half, y + half]."""
        c = self.cell
        x0, x1 = math.floor((x - half) / c), math.floor((x + half) / c)
        y0, y1 = math.floor((y - half) / c), math.floor((y + half) / c)
        return frozenset((i, j) for i in range(x0, x1 + 1) for j in range(y0, y1 + 1))

    def update(self, x: float, y: float):
        """(added, removed) cells after the robot moved to (x, y); (empty, empty) when the
        subscription stays (the common tick: four floors and a tuple compare)."""
        c, r = self.cell, self.radius
        bounds = (math.floor((x - r) / c), math.floor((x + r) / c),
                  math.floor((y - r) / c), math.floor((y + r) / c))
        if bounds == self._bounds:
            return _EMPTY, _EMPTY
        self._bounds = bounds
        need = self.square(x, y, r)
        if need <= self.cells:
            keep = self.square(x, y, self.radius + self.hysteresis)
            if self.cells <= keep:
                return _EMPTY, _EMPTY
            removed = self.cells - keep
            self.cells = self.cells - removed
            return frozenset(), removed
        keep = self.square(x, y, self.radius + self.hysteresis)
        added = need - self.cells
        removed = self.cells - keep
        self.cells = (self.cells | added) - removed
        return added, removed

    def retry(self, cell: tuple[int, int]) -> None:
        """``cell`` could not be subscribed: not held, and the next update adds it again."""
        self.cells = self.cells - {cell}
        self._bounds = None

    def covers(self, x: float, y: float) -> bool:
        """A robot at (x, y) publishes on a cell this robot subscribes to."""
        return self.cell_of(x, y) in self.cells
