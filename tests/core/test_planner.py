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



# clutter-39 of formation.worlds (seed 39): the field stops at (3.0, 21.7) where the
# straight way to the goal is open to the whole formation but within the field's
# influence of three discs round it
CLUTTER_39 = [(-3.46495, 6.206512, 0.516254), (2.436578, 10.62844, 1.153949),
              (4.995743, 24.754321, 0.875694), (-4.460532, 18.912484, 0.891883),
              (0.456707, 17.627081, 1.024821), (-4.11658, 12.802661, 1.264151),
              (-0.603617, 22.795647, 0.605262)]


def _guided(start, goal, discs, lateral, body=0.2, margin=0.3):
    from formation.core.guide import NavigationField
    p = LeaderPlanner(start, goal, CFG, clearance=body + lateral,
                      reach=math.hypot(lateral, lateral))
    p.set_guide(NavigationField(start[:2], goal, discs, narrow=body + margin + 0.1,
                                wide=body + lateral + margin))
    return p


def test_guide_does_not_hand_back_to_a_field_that_stalls_on_an_open_way():
    """A local minimum of the field can lie where the straight way to the goal is open to
    the formation (discs beside it, within the field's influence): handing back there puts
    the leader straight back into the minimum, and it loops between field and guide."""
    p = _guided((0.0, 0.0, 1.569339), (0.039653, 27.210827), CLUTTER_39, math.sqrt(2))
    obs = obstacles(*CLUTTER_39)
    modes = []
    for _ in range(int(183.3 / 0.01)):
        p.step(obs, 0.01)
        if not modes or modes[-1][0] != p.mode:
            modes.append((p.mode, p.guide.value(p.x, p.y)))
        if p.arrived:
            break
    assert p.arrived and p.escapes == 1, modes
    # every hand-back to the field lies past where the field stalled
    backs = [c for (m, c), (m0, _) in zip(modes[1:], modes) if m == "field" and m0 == "guide"]
    assert all(c < modes[1][1] for c in backs), modes


def test_open_to_goal_with_the_field_influence():
    from formation.core.guide import NavigationField
    nav = NavigationField((0.0, 0.0), (0.0, 20.0), [(-3.2, 10.0, 1.0), (3.2, 10.0, 1.0)],
                          narrow=0.6, wide=1.9)
    assert nav.open_to_goal(0.0, 0.0)                       # 2.2 m from both surfaces
    assert not nav.open_to_goal(0.0, 0.0, keep=1.6 + 2.5)   # within the field's reach
    assert nav.open_to_goal(0.0, 12.0 + 4.2, keep=4.1)      # past the pair
