"""Making way: a robot standing still that a mover will hit gets out of its way.

A robot whose reference stands (the leader at its goal or stopped, a follower whose
leader stands) asks of every moving disc: standing here, does it pass within ``keep``
(its radius + our body + margin + SPARE) of us within HORIZON s?  That is the closest
approach of a straight line to a point, so it is exact for the world's movers (constant
velocity).  If one does, the robot crosses the mover's line to one side, at its cruise
speed, until the mover would pass ``keep`` + HYSTERESIS wide; it then stands, and goes
home (its goal or slot) only once no mover would pass within ``keep`` + HYSTERESIS of
where it stands, of its straight way home, or of home.  So it never walks back into a
mover's way and stops there again.

The sides are chosen together, one per mover it makes way for, and kept while the
movers are a threat: the way is the sum of the sides' normals (two crossing ways are left
on the diagonal between them), and its cost the turn to face it (the robot never
reverses) plus the time to clear the slowest.  A way across a mover's line is taken only
if the robot is across before the mover's keep reaches the line it crosses on (nearer the
mover the barrier filter slows it, and it stops in the way); one that ends in another
mover's way, or with a robot or another mover's body on it, is a last resort.  The barrier
filter (formation.core.slot) keeps the escape off discs and other robots.  Without the
rule a robot at rest waits for the barrier condition, which with a standing robot and a
mover at 0.3 m/s acts 0.2 m before contact: too late for a robot that first has to turn.
"""
from __future__ import annotations

import itertools
import math

from .angles import wrap
from .trail import segment_gap

HORIZON = 8.0       # s a mover is looked ahead: a quarter turn plus 1.5 m at 0.5 m/s
SPARE = 0.2         # m beyond body + margin the mover is to pass
HYSTERESIS = 0.3    # m more before the robot stands, and before it goes home
TURN_RATE = 1.0     # rad/s used to weigh a side's turn against its distance


def _passes(x: float, y: float, row, horizon: float, ux: float = 0.0, uy: float = 0.0):
    """(signed miss across the mover's way, miss within ``horizon``, time of closest
    approach (not bounded by ``horizon``), the way's unit normal) of a moving disc ``row``
    to a point at (x, y) that goes on at (ux, uy); None for a disc that stands."""
    cx, cy, ro, ovx, ovy = row
    if not (ovx or ovy):
        return None
    vx, vy = ovx - ux, ovy - uy                  # the mover seen from us
    v2 = vx * vx + vy * vy
    px, py = x - cx, y - cy
    tca = max(0.0, (px * vx + py * vy) / v2) if v2 > 1e-12 else 0.0
    tc = min(horizon, tca)
    sp = math.hypot(ovx, ovy)
    nx, ny = -ovy / sp, ovx / sp                 # left of the mover's way
    qx, qy = px - vx * tc, py - vy * tc          # us from where it is at tc
    return qx * nx + qy * ny, math.hypot(qx, qy), tca, nx, ny


class MakeWay:
    """Per robot: which side of each mover it escapes to (chosen together for all the
    movers it makes way for, kept while they are a threat)."""

    def __init__(self, keep_beyond_radius: float, speed: float, robot_gap: float):
        """``robot_gap``: the centre distance kept from another robot (2 bodies + margin)."""
        self.keep = keep_beyond_radius + SPARE      # body + margin + SPARE
        self.speed = speed
        self.robot_gap = robot_gap
        self.sides: dict[int, int] = {}
        self.active = False       # the last step had a mover to make way for, or watch

    def step(self, x: float, y: float, theta: float, rows,
             neighbours=(), home=None) -> tuple[float, float] | None:
        """The velocity (ux, uy) that makes way, (0, 0) to stand and watch, or None: no
        mover will pass near, the robot may go home.  ``neighbours``: the other robots'
        (x, y), which may block a side; ``home``: (x, y) it goes back to, which it does only
        once neither the way there nor standing there is in a mover's way."""
        threats = []              # (i, m, tca, nx, ny, keep) of every mover made way for
        watched = False
        for i, row in enumerate(rows):
            got = _passes(x, y, row, HORIZON)
            if got is None:                          # it stands
                continue
            m, miss, tca, nx, ny = got
            keep = row[2] + self.keep
            if miss >= keep + HYSTERESIS:
                self.sides.pop(i, None)
                continue
            watched = True
            if i in self.sides or miss < keep:
                threats.append((i, m, tca, nx, ny, keep))
        if threats:
            held = tuple(self.sides.get(t[0]) for t in threats)
            if None in held or self._cost(x, y, theta, rows, threats, held, neighbours)[1]:
                held = self._choose(x, y, theta, rows, threats, neighbours, held)
            for t, s in zip(threats, held):
                self.sides[t[0]] = s
            way = self._way(threats, held)
        else:
            way = None
        if way is None and not watched and home is not None and self._home_held(x, y, home, rows):
            watched = True
        self.active = watched
        if way is None:
            return (0.0, 0.0) if watched else None
        ex, ey, left = way
        speed = min(self.speed, 0.1 + left)          # slows as the way is cleared
        return ex * speed, ey * speed

    def _way(self, threats, sides):
        """(ex, ey, left): the unit direction that clears every mover still to be cleared
        on its chosen side (the sum of the sides' normals), and the most distance left;
        None if every one is cleared, or the sides cancel."""
        ex = ey = left = 0.0
        for (_, m, _, nx, ny, keep), s in zip(threats, sides):
            lft = keep + HYSTERESIS - s * m
            if lft > 0.0:
                ex, ey, left = ex + s * nx, ey + s * ny, max(left, lft)
        n = math.hypot(ex, ey)
        if left <= 0.0 or n < 1e-6:
            return None
        return ex / n, ey / n, left

    def _choose(self, x, y, theta, rows, threats, neighbours, held) -> tuple[int, ...]:
        """The sides, one per mover made way for, chosen together: the least cost
        (_cost); ``held``: the sides so far (None for a new mover), left only for a
        clearly better choice."""
        best, pick = math.inf, None
        for combo in itertools.product((1, -1), repeat=len(threats)):
            cost, _ = self._cost(x, y, theta, rows, threats, combo, neighbours)
            if all(h is None or h == c for h, c in zip(held, combo)):
                cost -= 0.5 * HORIZON                    # no flip-flop between two ways
            if cost < best:
                best, pick = cost, combo
        return pick

    def _cost(self, x, y, theta, rows, threats, sides, neighbours) -> tuple[float, bool]:
        """(the time it takes to clear every mover on these sides, weighted by what it
        risks; blocked): the turn to face the way (the robot never reverses) plus the time
        to clear the slowest; a way that leaves one mover's side too slowly, crosses a
        mover's way and is not over before its keep reaches the line the robot crosses on,
        or ends in another mover's way, is a last resort; one another robot or mover's
        body is on (the barrier filter stops the robot there, the movers come on) next."""
        way = self._way(threats, sides)
        if way is None:
            clear = all(keep + HYSTERESIS - s * m <= 0.0
                        for (_, m, _, _, _, keep), s in zip(threats, sides))
            return (0.0, False) if clear else (4.0 * HORIZON, True)
        ex, ey, _ = way
        turn = abs(wrap(math.atan2(ey, ex) - theta)) / TURN_RATE
        cost, longest = turn, 0.0
        for (i, m, tca, nx, ny, keep), s in zip(threats, sides):
            lft = keep + HYSTERESIS - s * m
            if lft <= 0.0:
                continue
            rate = ex * s * nx + ey * s * ny
            if rate < 0.3:
                cost += 4.0 * HORIZON                    # barely leaves this one's way
                rate = 0.3
            t = lft / (self.speed * rate)
            longest = max(longest, t)
            if s * m < 0.0 and turn + t >= tca - keep / math.hypot(rows[i][3], rows[i][4]):
                cost += 2.0 * HORIZON
        cost += longest
        dist = self.speed * longest
        tx, ty = x + ex * dist, y + ey * dist
        mine = {t[0] for t in threats}
        for j, row in enumerate(rows):
            if j in mine:
                continue
            got = _passes(tx, ty, row, HORIZON)
            if got is not None and got[1] < row[2] + self.keep:
                cost += 2.0 * HORIZON                    # into another's way
        blocked = self._blocked(x, y, ex, ey, dist, neighbours, rows, mine)
        if blocked:
            cost += HORIZON
        return cost, blocked

    def _home_held(self, x: float, y: float, home, rows) -> bool:
        """Going home now, straight at cruise speed, or standing there after, a mover
        would pass within keep + HYSTERESIS: the robot waits where it is."""
        hx, hy = home
        d = math.hypot(hx - x, hy - y)
        if d < 1e-6:
            return False
        arrive = d / self.speed
        ux, uy = (hx - x) / arrive, (hy - y) / arrive
        for row in rows:
            keep = row[2] + self.keep + HYSTERESIS
            on_way = _passes(x, y, row, arrive, ux, uy)
            at_home = _passes(hx, hy, row, arrive + HORIZON)
            if ((on_way is not None and on_way[1] < keep)
                    or (at_home is not None and at_home[1] < keep)):
                return True
        return False

    def ever_hit(self, x: float, y: float, rows) -> bool:
        """A mover will pass within its keep of a robot standing at (x, y), at any time from
        now: a team at rest there is not done (formation.core.end_rule)."""
        for row in rows:
            got = _passes(x, y, row, math.inf)
            if got is not None and got[1] < row[2] + self.keep:
                return True
        return False

    def threatened(self, x: float, y: float, rows, ux: float, uy: float) -> bool:
        """A mover would break the margin (no SPARE) of a point that goes on from (x, y)
        at (ux, uy), within HORIZON s."""
        for row in rows:
            got = _passes(x, y, row, HORIZON, ux, uy)
            if got is not None and got[1] < row[2] + self.keep - SPARE:
                return True
        return False

    def _blocked(self, x: float, y: float, ex: float, ey: float, left: float,
                 neighbours, rows, mine) -> bool:
        """Another robot, or the body of a mover not in ``mine`` (those made way for), is
        on the way (ex, ey) x ``left``: the barrier filter stops our escape there, and the
        movers come on."""
        if left <= 0.0:
            return False
        tx, ty = x + ex * left, y + ey * left
        for px, py in neighbours:
            if (segment_gap(x, y, tx, ty, px, py) < self.robot_gap
                    and (px - x) * ex + (py - y) * ey > 0.0):
                return True
        for j, (cx, cy, ro, ovx, ovy) in enumerate(rows):
            if (j not in mine and (ovx or ovy)
                    and segment_gap(x, y, tx, ty, cx, cy) < ro + self.keep - SPARE
                    and (cx - x) * ex + (cy - y) * ey > 0.0):
                return True
        return False
