"""A reference that the wheels can follow without banging between their torque limits.

The sliding-mode controller differentiates its reference (eq. 42), so a reference whose
acceleration swings between +a_max and -a_max on alternate ticks turns into torques that
swing between the wheel limits at half the control rate.  Three things made such swings
(each found by counting torque sign changes in scenes the tests did not pick):

* the leader's one-arc speed cap evaluated the followers' turn-rate limit at the speed it
  was capping, a period-2 iteration wherever the arc's radius exceeds the reach;
* the leader's repulsion from a mover's closest approach was computed at the speed of
  the tick, which the repulsion then changed (the same iteration, beside movers);
* a follower's reference takes its slot velocity from its leader's measured motion, whose
  ripple its acceleration bound alone passed on as +-a_max.

So the leader's cap is solved at its fixed point, a mover's closest approach is the one
at the leader's cruise speed, and both references ramp their speed and turn rate with
bounded jerk (formation.core.ramp).  What is left are the single sign
changes of a step in the reference's acceleration and the ring after one, not a cycle.
"""
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from benchmarks.swings import RUN, measure, swing_run
from formation import worlds
from formation.core.planner import LeaderPlanner
from formation.core.ramp import ramp
from formation.scenario import SECTIONS

CFG = {k: d for k, (_, d) in SECTIONS["planner"].items()}
FREE = (np.zeros((0, 2)), np.zeros(0), np.zeros((0, 2)))


@settings(max_examples=300, deadline=None)
@given(targets=st.lists(st.floats(-1.0, 1.0), min_size=5, max_size=60),
       a_max=st.floats(0.1, 3.0), jerk=st.floats(1.0, 100.0),
       dt=st.sampled_from([0.005, 0.01, 0.02]), brake_now=st.booleans())
def test_ramp_bounds_acceleration_and_jerk(targets, a_max, jerk, dt, brake_now):
    """Whatever the targets do: |a| <= a_max, x never passes its target, and the
    acceleration moves away from zero by at most jerk dt a tick (toward zero, or with
    ``brake_now`` down, at once), except on the tick x stops on its target."""
    x = a = 0.0
    for target in targets:
        for _ in range(3):
            x0, a0 = x, a
            x, a = ramp(x, a, target, a_max, jerk, dt, brake_now)
            assert abs(a) <= a_max + 1e-12
            assert math.isclose(x, x0 + a * dt, abs_tol=1e-12)
            assert (target - x) * (target - x0) >= 0.0      # never crosses the target
            if x == target:
                continue
            step = jerk * dt + 1e-12
            if brake_now:
                assert a <= a0 + step
            else:
                assert min(a0, 0.0) - step <= a <= max(a0, 0.0) + step


@settings(max_examples=300, deadline=None)
@given(x0=st.floats(0.0, 1.0), target=st.floats(0.0, 1.0), a_max=st.floats(0.1, 3.0),
       jerk=st.floats(1.0, 100.0), dt=st.sampled_from([0.005, 0.01, 0.02]),
       brake_now=st.booleans())
def test_ramp_arrives(x0, target, a_max, jerk, dt, brake_now):
    """From rest, x reaches its target in about the time-optimal time and stays on it."""
    x, a = x0, 0.0
    ticks = (abs(target - x0) / a_max + 2.0 * a_max / jerk) / dt + 3
    for _ in range(int(1.5 * ticks) + 5):
        x, a = ramp(x, a, target, a_max, jerk, dt, brake_now)
    assert abs(x - target) <= 1e-12 and abs(a) <= 1e-9


@settings(max_examples=100, deadline=None)
@given(a_max=st.floats(0.1, 3.0), jerk=st.floats(1.0, 100.0), level=st.floats(0.1, 0.9),
       swing=st.floats(0.001, 0.1), dt=st.sampled_from([0.005, 0.01, 0.02]))
def test_a_target_swinging_every_tick_moves_the_acceleration_little(a_max, jerk, level, swing,
                                                                    dt):
    """A target that jumps up and down on alternate ticks (the period-2 swing of a cap
    that depends on the speed it caps): the acceleration swings by at most 2 jerk dt
    (before: +-a_max whenever the swing exceeded a_max dt)."""
    x, a = level, 0.0
    seen = []
    for k in range(200):
        x, a = ramp(x, a, x + (swing if k % 2 else -swing), a_max, jerk, dt)
        seen.append(a)
    assert max(seen[50:]) - min(seen[50:]) <= 2 * jerk * dt + 1e-9


def test_brake_now_brakes_on_the_tick_it_is_asked():
    x, a = 0.5, 0.5                      # accelerating at full rate, then asked to stop
    x, a = ramp(x, a, 0.0, 0.5, 10.0, 0.01, brake_now=True)
    assert a == -0.5


def test_a_movers_repulsion_does_not_depend_on_the_speed_it_sets():
    """The field at one pose is the same whatever the reference's speed on this tick: the
    closest approach is taken at the cruise speed (it was at the tick's speed, which the
    repulsion sets: a period-2 swing beside movers, movers-2 and -3 of formation.worlds)."""
    mover = (np.array([[2.0, 1.0]]), np.array([0.5]), np.array([[0.0, -0.5]]))
    p = LeaderPlanner((0, 0, 0), (10, 0), CFG, clearance=0.5)
    seen = set()
    for v in (0.0, 0.1, 0.3, 0.5):
        p.v = v
        seen.add(p.field(mover))
    assert len(seen) == 1


@pytest.mark.parametrize("goal", [(6.0, 1.0), (8.0, 3.0), (4.0, -2.5), (12.0, -1.0)])
@pytest.mark.parametrize("reach", [0.5, 1.06, 1.5, 3.0])
def test_leader_arc_cap_does_not_swing(goal, reach):
    """A leader of a formation with a reach, curving onto a goal off its heading in free
    space: its reference speed does not swing tick to tick (it did from 0.9 s on, at +-0.5
    m/s^2 a tick, wherever the arc's radius exceeded the reach)."""
    p = LeaderPlanner((0, 0, 0), goal, CFG, clearance=0.2, reach=reach)
    vs = []
    for _ in range(3000):
        vs.append(p.step(FREE, 0.01)[3])
        if p.arrived:
            break
    assert swing_run(vs, 0.01) < 4


SCENES = ["tests/vm/vm-short.toml", "scenarios/paper-dynamic-fast.toml", "movers-2",
          "movers-3", "clutter-3", "team-4", "passage-3"]
RATE = 3.0               # big torque sign changes per second (before the fix: up to 19)


@pytest.mark.parametrize("name", SCENES)
def test_wheels_do_not_bang_between_their_limits(name):
    """Before: the leader's wheel torques changed sign on 93 consecutive ticks of vm-short's
    5 s; in these scenes runs of 41 to 1168 ticks, 52 to 1581 changes per wheel."""
    got = measure(name, ramped=True)
    assert got["swing"] < RUN, got
    assert got["run"] < RUN, got
    assert got["per_s"] < RATE, got


@pytest.mark.parametrize("family", worlds.FAMILIES)
def test_random_worlds_do_not_bang(family):
    """A draw the list above did not pick, per family (seeded: repeatable)."""
    seed = int(np.random.default_rng(20261222).integers(100, 10_000))
    got = measure(f"{family}-{seed}", ramped=True)
    assert got["swing"] < RUN, got
    assert got["run"] < RUN, got
    assert got["per_s"] < RATE, got
