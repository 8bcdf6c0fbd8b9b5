"""Leader planner (section 2): attraction, Khatib repulsion, vortex sense, GNRON."""
import math

import numpy as np

from formation.core.planner import LeaderPlanner
from formation.scenario import SECTIONS

CFG = {k: d for k, (_, d) in SECTIONS["planner"].items()}


def obstacles(*discs):
    c = np.array([[x, y] for x, y, _ in discs], dtype=float).reshape(-1, 2)
    r = np.array([r for *_, r in discs], dtype=float)
    return c, r, np.zeros_like(c)


def test_free_space_points_at_goal_at_max_speed():
    p = LeaderPlanner((0, 0, 0), (10, 5), CFG, clearance=0.2)
    ux, uy = p.field(obstacles())
    assert math.hypot(ux, uy) == CFG["max_speed"]
    assert math.atan2(uy, ux) == math.atan2(5, 10)


def test_attraction_is_parabolic_near_goal():
    p = LeaderPlanner((9.5, 0, 0), (10, 0), CFG, clearance=0.2)
    ux, uy = p.field(obstacles())
    assert ux == CFG["max_speed"] * 0.5 and uy == 0.0


def test_repulsion_pushes_away_and_vortex_turns_one_way():
    cfg = dict(CFG, vortex=False)
    # obstacle straight ahead, slightly left of the goal line
    p = LeaderPlanner((0, 0, 0), (10, 0), cfg, clearance=0.2)
    plain = p.field(obstacles((1.2, 0.1, 0.5)))
    assert plain[0] < 0                       # repulsion beats attraction this close
    p = LeaderPlanner((0, 0, 0), (10, 0), dict(CFG), clearance=0.2)
    ux, uy = p.field(obstacles((1.2, 0.1, 0.5)))
    assert p.sense == 1                        # obstacle on the left -> pass on the right
    assert uy < plain[1] and uy < 0
    # the sense is held while the obstacle stays in range, even if it moves to the right
    p.field(obstacles((1.2, -0.1, 0.5)))
    assert p.sense == 1
    p.field(obstacles((50.0, 50.0, 0.5)))      # out of range: free again
    assert p.sense == 0


def _run(planner, obs, seconds, dt=0.01):
    for _ in range(int(seconds / dt)):
        planner.step(obs, dt)
    return planner


def test_wall_stalls_without_vortex_and_not_with_it():
    wall = obstacles(*[(5.0, y, 0.6) for y in np.arange(-2.0, 2.01, 0.8)])
    plain = _run(LeaderPlanner((0, 0, 0), (10, 0), dict(CFG, vortex=False), 0.2), wall, 60)
    assert not plain.arrived and plain.x < 5.0 and plain.stalled_time > 10.0
    vortex = _run(LeaderPlanner((0, 0, 0), (10, 0), dict(CFG), 0.2), wall, 60)
    assert vortex.arrived


def test_goal_next_to_obstacle_is_reachable_gnron():
    # goal 0.4 m from an obstacle surface: without GNRON repulsion would hold it off
    obs = obstacles((10.0, 1.2, 0.6))
    p = _run(LeaderPlanner((0, 0, 0), (10, 0), dict(CFG), 0.2), obs, 60)
    assert p.arrived and math.hypot(p.x - 10, p.y) < CFG["goal_tolerance"]


def test_moving_obstacle_repels_from_closest_approach():
    # an obstacle coming from the side, not yet in range now, but on a collision course
    c = np.array([[3.0, -3.0]]); r = np.array([0.5]); v = np.array([[0.0, 1.0]])
    p = LeaderPlanner((0, 0, 0), (10, 0), dict(CFG, vortex=False), 0.2)
    p.v = 0.5
    ux_moving, _ = p.field((c, r, v))
    ux_static, _ = p.field((c, r, np.zeros_like(v)))
    assert ux_moving < ux_static


def test_formation_offsets_follow_chains():
    from pathlib import Path
    from formation.core.agent import formation_offsets
    from formation.scenario import load
    scn = load(Path(__file__).resolve().parents[2] / "scenarios" / "chain-5.toml")
    offsets = sorted(formation_offsets(scn, 1))
    s = math.sqrt(2.0)
    expected = sorted([(-s, -s), (-s, s), (-s - 1.5, -s), (-s - 1.5, s)])
    assert np.allclose(offsets, expected, atol=1e-6)
    assert np.allclose(formation_offsets(scn, 2), [(-1.5, 0.0)], atol=1e-9)
    assert formation_offsets(scn, 4) == []


def test_leader_of_a_wide_formation_curves_onto_its_goal_without_a_loop():
    """A formation's reach limits the leader's turn rate; a goal off its heading is
    reached on one arc (a turn of twice the bearing), not by overshooting and curling back,
    which swings every slot round the goal at the end."""
    free = obstacles()
    for goal in ((6.0, 3.0), (4.0, -2.5), (8.0, 3.0)):
        p = LeaderPlanner((0, 0, 0), goal, CFG, clearance=0.2, reach=4.5)
        turned, prev = 0.0, p.theta
        for _ in range(12000):
            p.step(free, 0.01)
            turned += abs(p.theta - prev)
            prev = p.theta
            if p.arrived:
                break
        assert p.arrived, goal
        assert turned < 2 * abs(math.atan2(goal[1], goal[0])) + 0.15, (goal, turned)

