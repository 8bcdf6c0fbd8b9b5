"""Issue 14: the neighbourhood rule is safe.  Two robots closing at the team's top speed
(+10 %, where the envelope halts them) from every direction and offset are each in the
other's neighbour table -- a decimated near-key sample received through cells in force --
at least as early as the safety filter can use them (the other within box + TRACK_LIMIT
per axis), and the check fails for a rule that ignores the lag."""
import math
from pathlib import Path

import pytest

from formation.core.envelope import TRACK_LIMIT
from formation.core.neighbourhood import (NEAR_EVERY, ROUTE_TIME, Neighbourhood, filter_box,
                                          lag, need_radius, top_speed)
from formation.scenario import load

SCN = load(Path(__file__).resolve().parents[2] / "scenarios" / "paper-static.toml")
RATE = float(SCN.control["rate_hz"])
T = 1.0 / RATE


def close_in(hood_i: Neighbourhood, hood_j: Neighbourhood, pi, vi, pj, vj, phase_i: int,
             phase_j: int, route_ticks: int, need: float, seconds: float = 30.0):
    """Step both robots at constant velocity; each subscribes from its own position every
    tick (added cells in force route_ticks later), puts on its cell every NEAR_EVERY-th
    tick.  Returns the first tick at which one of them needs the other (per-axis distance
    <= need) without having heard it, or None."""
    heard = [False, False]
    pending = [[], []]                 # (tick in force, cells) per robot
    live = [set(), set()]              # cells in force
    hoods = (hood_i, hood_j)
    pos = [list(pi), list(pj)]
    vel = (vi, vj)
    phases = (phase_i, phase_j)
    for k in range(int(seconds * RATE)):
        for r in (0, 1):
            added, removed = hoods[r].update(*pos[r])
            live[r] -= removed
            if added:
                pending[r].append((k + route_ticks, added))
            while pending[r] and pending[r][0][0] <= k:
                live[r] |= pending[r].pop(0)[1] & hoods[r].cells
        for r in (0, 1):               # r puts, the other hears if the cell is in force there
            if (k + phases[r]) % NEAR_EVERY == 0 and hoods[r].cell_of(*pos[r]) in live[1 - r]:
                heard[1 - r] = True
        d = max(abs(pos[0][0] - pos[1][0]), abs(pos[0][1] - pos[1][1]))
        if d <= need and not all(heard):
            return k, d
        if d < 0.05:
            return None
        for r in (0, 1):
            pos[r][0] += vel[r][0] * T
            pos[r][1] += vel[r][1] * T
    return None


def encounters():
    v = top_speed(SCN)
    for ang_i in range(0, 360, 30):                      # i's heading
        for rel in (180, 135, 90, 0):                    # j heading vs i (180: head-on; 0: j stands)
            for off in (0.0, 0.7, 1.9):                  # lateral offset of the paths (m)
                a = math.radians(ang_i)
                b = a + math.radians(rel)
                # meet near (3.3, -7.1) (not on a cell corner), starting 12 s apart
                mx, my = 3.3 + off * -math.sin(a), -7.1 + off * math.cos(a)
                vi = (v * math.cos(a), v * math.sin(a))
                vj = (v * math.cos(b), v * math.sin(b)) if rel != 0 else (0.0, 0.0)
                pi = (3.3 - vi[0] * 12, -7.1 - vi[1] * 12)
                pj = (mx - vj[0] * 12, my - vj[1] * 12) if rel != 0 else (mx + 1e-3, my)
                yield (pi, vi, pj, vj)


def check(radius: float, route_ticks: int) -> list:
    need = filter_box(SCN) + TRACK_LIMIT
    bad = []
    for n, (pi, vi, pj, vj) in enumerate(encounters()):
        for ph in (0, 3, 7):
            hi, hj = Neighbourhood(radius), Neighbourhood(radius)
            r = close_in(hi, hj, pi, vi, pj, vj, n % NEAR_EVERY, ph, route_ticks, need)
            if r is not None:
                bad.append((pi, vi, pj, vj, ph, r))
    return bad


def test_the_rule_is_derived_from_the_filter_and_the_top_speed():
    box, v = filter_box(SCN), top_speed(SCN)
    assert box == pytest.approx(2 * 0.2 + 0.3 + 1.5)
    assert v == pytest.approx(1.1)                       # follower 1.0 m/s + 10 %
    hood = Neighbourhood.for_scenario(SCN)
    assert hood.radius == pytest.approx(box + TRACK_LIMIT + 2 * v * lag(RATE))
    assert lag(RATE) == pytest.approx(T + ROUTE_TIME + NEAR_EVERY * T)


def test_robots_closing_at_top_speed_are_heard_before_the_filter_needs_them():
    hood = Neighbourhood.for_scenario(SCN)
    route_ticks = math.ceil(ROUTE_TIME * RATE)
    assert check(hood.radius, route_ticks) == []


def test_the_check_fails_for_a_rule_without_the_lag():
    """The same encounters with the radius of the filter alone (no closing during the
    lag): some pair is not heard in time, so the test above can fail."""
    route_ticks = math.ceil(ROUTE_TIME * RATE)
    radius = need_radius(filter_box(SCN), top_speed(SCN), 0.0)
    assert check(radius, route_ticks) != []


def test_few_cells_and_a_quiet_tick():
    hood = Neighbourhood.for_scenario(SCN)
    added, removed = hood.update(0.3, 0.4)
    assert 4 <= len(added) <= 9 and not removed
    assert hood.update(0.31, 0.4) == (frozenset(), frozenset())
    # a robot crossing a cell border and back does not churn (hysteresis)
    x = hood.cell * 2 - 1e-3 - hood.radius
    hood.update(x, 0.4)
    n = len(hood.cells)
    hood.update(x + 2e-3, 0.4)
    hood.update(x, 0.4)
    hood.update(x + 2e-3, 0.4)
    assert len(hood.cells) >= n
