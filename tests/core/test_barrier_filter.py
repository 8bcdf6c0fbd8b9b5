"""The safety filter's u meets every barrier condition it was given, not only the last one
applied (formation.core.slot.barrier_filter).

team-92 (benchmarks.worlds, seeds 0-99: the only team world that failed): follower 3 stood
on the margin of a disc (h = 0) with another robot ahead of it.  The in-order filter
pushed u off the disc, then the robot's condition pushed it back into the disc; the
speed bound along the robot's heading (which followed u) was then 0, so it stood for the
rest of the run, and its leader, waiting for it, stood too."""
from __future__ import annotations

import math

from hypothesis import given, settings
from hypothesis import strategies as st

from formation.core.slot import MEET_TOLERANCE, SENSE_RANGE, barrier_filter, conditions


def worst(ux, uy, near) -> float:
    """The largest shortfall of u against a condition in reach (0 when it meets all)."""
    return max([0.0] + [need - (nx * (ux - ovx) + ny * (uy - ovy))
                        for nx, ny, need, ovx, ovy in conditions(near)])


# follower 3 of team-92 at t = 125 s: on the margin of the disc at (-11.87, 12.82), robot 5
# behind it, robot 6 ahead to its right; u toward its slot (-11.74, 16.26)
TEAM_92 = ((-10.48 + 11.87, 13.08 - 12.82, math.hypot(-10.48 + 11.87, 13.08 - 12.82), 0.0, 0.0, 0.0),
           (-10.48 + 9.93, 13.08 - 11.95, 0.7, 0.0, 0.0, 1.0),
           (-10.48 + 9.02, 13.08 - 14.71, 0.7, 0.0, 0.0, 1.0))


def test_the_team_92_conditions_all_hold_and_u_still_moves():
    ux, uy, filtered = barrier_filter(-1.261, 3.175, TEAM_92)
    assert filtered
    assert worst(ux, uy, TEAM_92) < 1e-9
    assert math.hypot(ux, uy) > 0.5          # it can still go round the disc


unit = st.floats(-math.pi, math.pi)


@st.composite
def scenes(draw):
    """Up to six discs and robots around the reference at distances from inside the
    margin to beyond the sensing range, some moving; a desired u up to twice top speed."""
    near = []
    for _ in range(draw(st.integers(1, 6))):
        a = draw(unit)
        reach = draw(st.floats(0.5, 2.0))
        dc = reach + draw(st.floats(-0.2, SENSE_RANGE + 0.5))
        brake = draw(st.sampled_from([0.0, 1.0]))
        ov = draw(st.floats(0.0, 0.4)) if brake == 0.0 else 0.0
        b = draw(unit)
        near.append((dc * math.cos(a), dc * math.sin(a), reach,
                     ov * math.cos(b), ov * math.sin(b), brake))
    s, a = draw(st.floats(0.0, 2.0)), draw(unit)
    return near, s * math.cos(a), s * math.sin(a)


def _feasible(near) -> bool:
    """Some u (on a fine polar grid up to 4 m/s) meets every condition with room."""
    cs = [(nx, ny, need + nx * ovx + ny * ovy) for nx, ny, need, ovx, ovy in conditions(near)]
    for i in range(1, 41):
        r = 0.1 * i
        for j in range(72):
            a = j * math.pi / 36
            ux, uy = r * math.cos(a), r * math.sin(a)
            if all(nx * ux + ny * uy >= c + 1e-6 for nx, ny, c in cs):
                return True
    return all(c <= 0.0 for _, _, c in cs)


def in_order(ux, uy, near):
    """The filter as it was: each condition applied to the u the previous one left."""
    filtered = False
    for nx, ny, need, ovx, ovy in conditions(near):
        rate = nx * (ux - ovx) + ny * (uy - ovy)
        if rate < need:
            ux += (need - rate) * nx
            uy += (need - rate) * ny
            filtered = True
    return ux, uy, filtered


@settings(max_examples=300, deadline=None)
@given(scenes())
def test_where_the_in_order_result_meets_every_condition_it_is_kept_bit_for_bit(scene):
    near, ux0, uy0 = scene
    old = in_order(ux0, uy0, near)
    if worst(old[0], old[1], near) == 0.0:
        assert barrier_filter(ux0, uy0, near) == old


@settings(max_examples=300, deadline=None)
@given(scenes())
def test_wherever_some_u_meets_every_condition_the_filtered_u_does(scene):
    near, ux0, uy0 = scene
    ux, uy, filtered = barrier_filter(ux0, uy0, near)
    if _feasible(near):
        assert worst(ux, uy, near) < 1e-9
    if worst(ux0, uy0, near) == 0.0:
        assert (ux, uy, filtered) == (ux0, uy0, False)


@settings(max_examples=300, deadline=None)
@given(scenes())
def test_the_filtered_u_is_the_nearest_that_meets_them_all_where_in_order_fails(scene):
    """Where the in-order pass leaves a condition unmet, no u on a grid around the
    desired one that meets them all is nearer to it than the filtered u."""
    near, ux0, uy0 = scene
    old = in_order(ux0, uy0, near)
    ux, uy, _ = barrier_filter(ux0, uy0, near)
    if worst(old[0], old[1], near) <= MEET_TOLERANCE or worst(ux, uy, near) > 1e-9:
        return                    # the in-order u kept, or no u meets them all
    d = math.hypot(ux - ux0, uy - uy0)
    cs = [(nx, ny, need + nx * ovx + ny * ovy) for nx, ny, need, ovx, ovy in conditions(near)]
    for i in range(1, 31):
        r = d * i / 30
        for j in range(36):
            a = j * math.pi / 18
            px, py = ux0 + r * math.cos(a), uy0 + r * math.sin(a)
            if all(nx * px + ny * py >= c + 1e-9 for nx, ny, c in cs):
                assert r >= d * (1 - 1e-6) - 1e-9
