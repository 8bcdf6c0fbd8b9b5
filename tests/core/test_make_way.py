"""Making way (formation.core.make_way): a robot standing still that a mover will hit
gets out of its way -- the leader at its goal, a follower in its slot -- and the run is
not over while a mover would still hit a robot at rest."""
import math

import numpy as np
from hypothesis import given, settings, strategies as st

from benchmarks.standing_still import first_arrival
from formation import sim, worlds
from formation.core.make_way import HORIZON, MakeWay
from formation.core.planner import WAIT_FROM, WAIT_SPAN, LeaderPlanner
from formation.metrics import compute_metrics
from formation.scenario import SECTIONS, parse

BODY, MARGIN = 0.2, 0.3


def _mover_at(x, y, heading, speed, radius, off, t_hit):
    """A mover row (cx, cy, r, vx, vy) whose centre passes ``off`` to the left of (x, y)
    at t_hit."""
    vx, vy = speed * math.cos(heading), speed * math.sin(heading)
    hx, hy = x - off * math.sin(heading), y + off * math.cos(heading)
    return (hx - vx * t_hit, hy - vy * t_hit, radius, vx, vy)


def test_a_mover_aimed_at_a_standing_robot_is_made_way_for_across_its_way():
    mw = MakeWay(BODY + MARGIN, 0.5, 2 * BODY + MARGIN)
    row = _mover_at(0.0, 0.0, 0.3, 0.3, 0.5, 0.1, 5.0)
    ux, uy = mw.step(0.0, 0.0, 0.0, [row])
    assert math.hypot(ux, uy) > 0.3 and mw.active
    assert abs(ux * row[3] + uy * row[4]) < 1e-9         # across the mover's way


def test_a_mover_that_passes_wide_or_late_or_stands_is_not_made_way_for():
    mw = MakeWay(BODY + MARGIN, 0.5, 2 * BODY + MARGIN)
    wide = _mover_at(0.0, 0.0, 1.0, 0.3, 0.5, 3.0, 5.0)
    late = _mover_at(0.0, 0.0, 1.0, 0.3, 0.5, 0.0, HORIZON + 6.0)   # within reach only after
    standing = (1.5, 0.0, 0.5, 0.0, 0.0)
    assert mw.step(0.0, 0.0, 0.0, [wide, late, standing]) is None and not mw.active


def test_the_way_out_does_not_lead_into_another_movers_way_or_through_a_robot():
    """The quicker side (the one the robot faces) leads into a second mover's way, or a
    robot stands on it: the robot takes the other."""
    row = _mover_at(0.0, 0.0, 0.0, 0.3, 0.5, 0.0, 5.0)           # along +x: sides are +-y
    other = _mover_at(0.0, 1.6, math.pi, 0.3, 0.5, 0.0, 5.0)      # along -x, 1.6 m to the left
    for rows, neighbours in (([row, other], ()), ([row], [(0.0, 0.8)])):
        mw = MakeWay(BODY + MARGIN, 0.5, 2 * BODY + MARGIN)
        ux, uy = mw.step(0.0, 0.0, math.pi / 2, rows, neighbours)   # facing +y
        assert uy < 0.0


def test_it_does_not_cross_in_front_of_a_mover_whose_body_comes_before_it_is_across():
    """Facing across the mover's way, crossing is the shorter turn, and it would be over
    before the closest approach (3.6 s < 5 s), but not before the mover's body + margin
    reaches the line it crosses on (crossing-34 and -96: the barrier filter stopped the
    robot in the mover's way, and it was hit): it stays on its own side."""
    for speed in (0.2, 0.3, 0.35):
        for miss in (0.1, 0.3, 0.5):
            mw = MakeWay(BODY + MARGIN, 0.5, 2 * BODY + MARGIN)
            row = _mover_at(0.0, 0.0, 0.0, speed, 0.5, -miss, 5.0)     # passes below
            ux, uy = mw.step(0.0, 0.0, -math.pi / 2, [row])              # facing down
            assert uy > 0.0, (speed, miss)


def test_it_goes_home_only_once_the_way_there_is_out_of_every_movers_way():
    """Made way, standing clear: home lies across the mover's way.  It waits (stands and
    watches) and goes home once the mover is past (crossing-96: it went home into the
    mover's way, and was hit there)."""
    mw = MakeWay(BODY + MARGIN, 0.5, 2 * BODY + MARGIN)
    home = (0.0, -3.6)
    coming = _mover_at(0.0, -1.8, 0.0, 0.3, 0.5, 0.0, 3.0)     # along y = -1.8, at x=0 in 3 s
    assert mw.step(0.0, 0.0, 0.0, [coming]) is None              # where it stands: clear
    assert mw.step(0.0, 0.0, 0.0, [coming], home=home) == (0.0, 0.0) and mw.active
    gone = _mover_at(0.0, -1.8, 0.0, 0.3, 0.5, 0.0, -7.0)      # 2.1 m past, going away
    assert mw.step(0.0, 0.0, 0.0, [gone], home=home) is None and not mw.active


def _follow(mw, rows0, theta=0.0, until=40.0, dt=0.05):
    """A point at the origin that moves as make way tells it (no turning); its least
    clearance to any mover's body (minus BODY)."""
    x = y = 0.0
    closest = math.inf
    for k in range(int(until / dt)):
        t = k * dt
        rows = [(cx + vx * t, cy + vy * t, r, vx, vy) for cx, cy, r, vx, vy in rows0]
        closest = min([closest] + [math.hypot(x - c[0], y - c[1]) - c[2] - BODY for c in rows])
        u = mw.step(x, y, theta, rows)
        if u is not None:
            x, y = x + u[0] * dt, y + u[1] * dt
    return closest


def test_two_movers_on_one_line_from_either_end_are_made_way_for_to_one_side():
    """Two movers head for the robot from opposite ends of nearly one line, a few seconds
    apart (crossing-191: the robot took the left of each, which are opposite ways, and
    went back and forth between them until one hit it)."""
    for skew in (-0.3, -0.1, 0.1, 0.3):
        for first, second in ((5.0, 8.0), (6.0, 6.5), (8.0, 5.0)):
            for theta in (0.0, 1.0, 2.5):
                a = _mover_at(0.0, 0.0, skew, 0.25, 0.6, 0.2, first)
                b = _mover_at(0.0, 0.0, math.pi, 0.2, 0.5, -0.2, second)
                mw = MakeWay(BODY + MARGIN, 0.5, 2 * BODY + MARGIN)
                closest = _follow(mw, [a, b], theta)
                assert closest >= MARGIN - 0.05, (skew, first, second, theta, closest)


def test_a_leader_held_at_rest_on_its_way_makes_way_too():
    """The leader mid-way to its goal, held at rest waiting for a follower (movers-20:
    the follower waited for a mover to pass before it went back to its slot, the leader
    waited for the follower, and the mover hit the leader): its reference gets out of the
    mover's way, from any of eight headings."""
    cfg = {k: d for k, (_, d) in SECTIONS["planner"].items()}
    lag = WAIT_FROM + WAIT_SPAN + 0.5                 # the wait holds it at rest
    for k in range(8):
        heading = -math.pi + k * math.pi / 4 + 0.2
        p = LeaderPlanner((0.0, 0.0, 0.0), (20.0, 0.0), cfg, clearance=0.5)
        cx, cy, r, vx, vy = _mover_at(0.0, 0.0, heading, 0.3, 0.6, 0.1, 15.0)
        closest, dt = math.inf, 0.02
        for i in range(int(25.0 / dt)):
            t = i * dt
            world = (np.array([[cx + vx * t, cy + vy * t]]), np.array([r]),
                     np.array([[vx, vy]]))
            p.step(world, dt, lag=lag)
            closest = min(closest, math.hypot(p.x - world[0][0, 0], p.y - world[0][0, 1]) - r - BODY)
        assert closest >= MARGIN - 0.05, (round(heading, 2), closest)


@settings(max_examples=200, deadline=None)
@given(heading=st.floats(-math.pi, math.pi), speed=st.floats(0.1, 0.35),
       radius=st.floats(0.3, 0.8), off=st.floats(-1.0, 1.0), start=st.floats(3.0, 10.0),
       theta=st.floats(-math.pi, math.pi))
def test_a_point_that_follows_the_way_out_is_never_hit(heading, speed, radius, off, start,
                                                       theta):
    """The rule itself, for a point that moves as told (no turning, 0.5 m/s): warned
    HORIZON s ahead (the mover starts 3-10 m away), it is always out of reach
    of the mover's body + margin, whatever the mover's heading, speed, size and aim (the
    robot's turn is what the scenes add)."""
    mw = MakeWay(BODY + MARGIN, 0.5, 2 * BODY + MARGIN)
    t_hit = start / speed
    cx, cy, r, vx, vy = _mover_at(0.0, 0.0, heading, speed, radius, off * (radius + 0.2), t_hit)
    x = y = 0.0
    dt = 0.05
    closest = math.inf
    for k in range(int((t_hit + 10.0) / dt)):
        t = k * dt
        row = (cx + vx * t, cy + vy * t, r, vx, vy)
        closest = min(closest, math.hypot(x - row[0], y - row[1]) - r - BODY)
        u = mw.step(x, y, theta, [row])
        if u is not None:
            x, y = x + u[0] * dt, y + u[1] * dt
    assert closest >= MARGIN - 0.05


# (heading, offset of the late mover's way, of the early one's, the late one's time, the
# early one's, their speeds, the robot's heading): drawn at random, parallel ways
# 1.2-2.2 m apart with the robot between
BETWEEN = [(0.11, -0.26, 1.84, 14.31, 4.39, 0.23, 0.31, 1.38),
           (-2.71, -0.32, 1.23, 13.48, 4.24, 0.3, 0.34, 0.46),
           (3.01, -0.56, 1.59, 9.05, 4.25, 0.25, 0.27, -3.02),
           (-0.15, -0.46, 1.45, 11.37, 3.74, 0.25, 0.33, 2.49),
           (-2.01, 0.42, -1.16, 10.26, 4.52, 0.22, 0.26, 2.19),
           (-0.4, 0.51, -0.84, 10.05, 5.67, 0.25, 0.21, -0.84)]


def test_between_two_movers_it_crosses_the_way_of_the_one_that_comes_later():
    """Two movers on parallel ways too close for room between, the robot between them:
    it crosses the way of the one that comes later, though that one comes after the
    look-ahead (crossing-281: its time was taken as the look-ahead's 8 s, too short to
    cross in, and the robot crossed in front of the near one)."""
    for h, off_late, off_early, t_late, t_early, s_late, s_early, theta in BETWEEN:
        late = _mover_at(0.0, 0.0, h, s_late, 0.5, off_late, t_late)
        early = _mover_at(0.0, 0.0, h, s_early, 0.5, off_early, t_early)
        mw = MakeWay(BODY + MARGIN, 1.0, 2 * BODY + MARGIN)
        closest = _follow(mw, [late, early], theta, until=25.0)
        assert closest >= MARGIN - 0.05, (h, closest)


@settings(max_examples=100, deadline=None)
@given(h1=st.floats(-math.pi, math.pi), apart=st.floats(math.pi / 2, 3 * math.pi / 2),
       s1=st.floats(0.1, 0.35), s2=st.floats(0.1, 0.35), r1=st.floats(0.3, 0.8),
       r2=st.floats(0.3, 0.8), d1=st.floats(3.0, 10.0), d2=st.floats(3.0, 10.0),
       o1=st.floats(-0.5, 0.5), o2=st.floats(-0.5, 0.5), theta=st.floats(-math.pi, math.pi))
def test_a_point_that_follows_the_way_out_of_two_movers_is_never_hit(h1, apart, s1, s2, r1,
                                                                     r2, d1, d2, o1, o2, theta):
    """Widened to two movers aimed at the point from headings 90-270 degrees apart, each
    starting 3-10 m away: the sides chosen together clear both."""
    a = _mover_at(0.0, 0.0, h1, s1, r1, o1, d1 / s1)
    b = _mover_at(0.0, 0.0, h1 + apart, s2, r2, o2, d2 / s2)
    mw = MakeWay(BODY + MARGIN, 0.5, 2 * BODY + MARGIN)
    assert _follow(mw, [a, b], theta, until=max(d1 / s1, d2 / s2) + 10.0) >= MARGIN - 0.05


def _robots(leader_start, goal):
    x, y, th = leader_start
    d = 2.0 / math.sqrt(2)
    return [{"id": 1, "role": "leader", "start": [x, y, th], "goal": list(goal)},
            {"id": 2, "role": "follower", "leader": 1, "start": [x - d, y - d, th],
             "separation": 2.0, "bearing": -3 * math.pi / 4},
            {"id": 3, "role": "follower", "leader": 1, "start": [x - d, y + d, th],
             "separation": 2.0, "bearing": 3 * math.pi / 4}]


def _crossed(target, heading, off, t_hit=25.0, speed=0.35, radius=0.6):
    """The paper's triangle at rest at its goal, a mover aimed at robot ``target`` that
    starts 8.75 m from it (clear of every robot)."""
    robots = _robots((10.0, 10.0, 0.0), (10.0, 10.0))
    px, py = robots[target - 1]["start"][:2]
    cx, cy, r, vx, vy = _mover_at(px, py, heading, speed, radius, off, t_hit)
    return parse({"scenario": {"name": "crossed", "duration": t_hit + 40.0},
                  "robots": robots,
                  "obstacles": [{"center": [cx, cy], "radius": r, "velocity": [vx, vy]}]},
                 "<crossed>"), t_hit


def _run(scn):
    r = sim.run(scn)
    return r, compute_metrics(scn, r.cols, r.wall_time)


def test_the_leader_at_rest_at_its_goal_makes_way_and_the_run_waits_for_it():
    """A mover aimed at the leader at rest at its goal: the run is not over while it would
    hit a robot at rest (it used to end at 1 s, and run to the end the leader was hit);
    the leader makes way, nothing is hit, and it is back at its goal at the end."""
    scn, t_hit = _crossed(1, heading=math.pi / 2, off=0.1)
    r, m = _run(scn)
    assert r.sim_time > t_hit
    assert m["collisions"] == 0, m["min_obstacle_clearance"]
    assert m["outcomes"]["1"] == "reached"
    assert m["robots"]["1"]["final_distance_to_goal"] <= scn.planner["goal_tolerance"]


def test_every_robot_of_the_team_at_rest_makes_way_whatever_the_movers_heading():
    """Widened: a mover aimed at each robot in turn, from eight headings, a little to
    either side of it."""
    for target in (1, 2, 3):
        for k in range(8):
            heading = -math.pi + k * math.pi / 4 + 0.2
            off = 0.15 if k % 2 else -0.15
            scn, t_hit = _crossed(target, heading, off)
            r, m = _run(scn)
            case = (target, round(heading, 2), off)
            assert r.sim_time > t_hit, case
            assert m["collisions"] == 0, (case, m["min_obstacle_clearance"])


def test_crossing_worlds_a_few_draws():
    """The crossing family (formation.worlds): teams of 3 and 5 at rest crossed by 1-3
    movers; the whole suite is in benchmarks.worlds.  34 and 96: a robot crossed in front
    of a mover and stopped in its way; 191 and 58: two movers, the sides chosen one by one
    sent the robot back and forth between them; 281: it crossed in front of a near mover
    (test_between_two_movers...); movers-20: the leader held waiting for a
    follower stood in a mover's way.  A crossing run must outlast the first mover's arrival
    at the team's places (benchmarks/standing_still.py's rule): before the end rule waited
    for the movers, every crossing run ended before any mover came, and passed."""
    for family, seed in (("crossing", 0), ("crossing", 34), ("crossing", 58),
                         ("crossing", 96), ("crossing", 191), ("crossing", 281),
                         ("movers", 20)):
        scn = worlds.world(family, seed)
        r, m = _run(scn)
        assert m["collisions"] == 0, (scn.name, m["min_obstacle_clearance"])
        assert m["outcomes"]["1"] == "reached", scn.name
        if family == "crossing":        # not a pass by ending early: the movers came
            assert r.sim_time > first_arrival(scn), (scn.name, r.sim_time, first_arrival(scn))
