"""No runaway, ever: a robot that gets no ticks for a while (a frozen process, a host
stall), a loop that cannot hold its rate, a controller outside its envelope.

Modelled in the lock-step simulator (formation.sim.run's skip: no ticks, no pose, the
axes' watchdog brakes once it expires) and checked on the true state.  Before the
resume rule a 2 s freeze of follower 2 at t = 15 s drove it to 7.3 m/s here (and to
26 m/s in the processes)."""
import math
from pathlib import Path

import numpy as np
import pytest

from formation import sim
from formation.core.agent import Agent, State
from formation.core.envelope import MARGIN, role_limits
from formation.metrics import compute_metrics, formation_errors
from formation.report import grid_from_rows
from formation.scenario import load

ROOT = Path(__file__).resolve().parents[2]
PAPER = load(ROOT / "scenarios" / "paper-static.toml")


def _frozen(rid, t0, dur, rate=100):
    k0, k1 = int(round(t0 * rate)), int(round((t0 + dur) * rate))
    return lambda k, r: r == rid and k0 <= k < k1


def _check_limits(scn, grid):
    for r in scn.robots:
        v_lim, w_lim = role_limits(scn, r.role)
        i = grid.col(r.id)
        assert np.abs(grid["v"][:, i]).max() <= v_lim * (1 + MARGIN), r.id
        assert np.abs(grid["w"][:, i]).max() <= w_lim * (1 + MARGIN), r.id


@pytest.mark.parametrize("rid", [1, 2, 3])
@pytest.mark.parametrize("dur", [0.5, 1.0, 2.0, 3.0, 5.0, 10.0])
def test_a_frozen_robot_resumes_inside_its_limits_and_back_in_slot(rid, dur):
    t0 = 15.0
    r = sim.run(PAPER, skip=_frozen(rid, t0, dur))
    m = compute_metrics(PAPER, r.cols, r.wall_time)
    g = grid_from_rows(r.cols, [1, 2, 3])
    assert m["collisions"] == 0 and m["envelope_violations"] == 0, m
    _check_limits(PAPER, g)
    assert not r.halted
    end = t0 + dur
    for f, e in formation_errors(PAPER, g).items():
        back = np.nonzero((g.t >= end) & (e < 0.1))[0]
        assert len(back) and g.t[back[0]] - end <= 10.0, (f, dur)
    assert m["robots"]["1"]["reached_goal"]


def test_after_a_gap_the_reference_and_the_surface_restart_from_the_robot():
    ag = Agent.from_scenario(PAPER, 1)
    obstacles = (np.zeros((0, 2)), np.zeros(0), np.zeros((0, 2)))
    own = State(5.0, 5.0, math.pi / 4, 0.0, 0.0)
    for k in range(100):                                     # 1 s of normal ticks
        ag.step(k * 0.01, own, None, obstacles, np.zeros((0, 2)))
    ag.smc.int_v = ag.smc.int_w = 3.0                        # wound up across the gap
    moved = State(6.0, 5.5, 0.3, 0.2, 0.0)                   # where the robot coasted to
    cmd = ag.step(3.0, moved, None, obstacles, np.zeros((0, 2)))     # 2 s late
    assert ag.resumes == 1
    assert math.hypot(cmd.ref.x - 6.0, cmd.ref.y - 5.5) < 0.01    # one period of travel
    assert abs(ag.smc.int_v) < 0.01 and abs(ag.smc.int_w) < 0.01
    assert max(abs(cmd.tau_right), abs(cmd.tau_left)) < 0.5
    # a late tick below the resume limit is no restart
    ag.step(3.03, moved, None, obstacles, np.zeros((0, 2)))
    assert ag.resumes == 1


@pytest.mark.parametrize("every", [2, 4, 8])
def test_a_loop_that_cannot_hold_its_rate_stops_and_says_overload(every):
    r = sim.run(PAPER, skip=lambda k, rid: k >= 1000 and bool(k % every), max_time=30.0)
    m = compute_metrics(PAPER, r.cols, r.wall_time)
    assert set(r.halted) == {1, 2, 3}
    assert all(why.startswith("overload") for why in r.halted.values())
    assert m["collisions"] == 0 and m["envelope_violations"] == 0
    g = grid_from_rows(r.cols, [1, 2, 3])
    late = g.t > 15.0                                        # 5 s after the overload began
    assert np.abs(g["v"][late]).max() < 0.02 and np.abs(g["w"][late]).max() < 0.02


def test_random_overruns_of_a_busy_machine_do_not_stop_the_team():
    rng = np.random.default_rng(3)
    r = sim.run(PAPER, skip=lambda k, rid: rng.random() < 0.05, max_time=40.0)
    assert not r.halted


def test_outside_its_envelope_a_robot_halts_and_brakes_to_rest():
    ag = Agent.from_scenario(PAPER, 2)
    obstacles = (np.zeros((0, 2)), np.zeros(0), np.zeros((0, 2)))
    leader = State(5.0, 5.0, math.pi / 4)
    fast = State(5.0, 3.0, math.pi / 4, 1.3, 0.0)             # 1.3 m/s > 1.1 x 1.0
    cmd = ag.step(0.0, fast, leader, obstacles, np.zeros((0, 2)))
    assert ag.halted and ag.halted.startswith("envelope: speed")
    assert cmd.tau_right < 0 and cmd.tau_left < 0              # braking
    ag.step(0.01, fast._replace(v=0.0), leader, obstacles, np.zeros((0, 2)))
    assert ag.halted.startswith("envelope: speed")             # latched
    far = Agent.from_scenario(PAPER, 2)
    far.step(0.0, State(5.0, 3.0, math.pi / 4), leader, obstacles, np.zeros((0, 2)))
    far.step(0.01, State(7.0, 3.0, math.pi / 4), leader, obstacles, np.zeros((0, 2)))
    assert far.halted and "from its reference" in far.halted


def test_a_leader_waits_for_a_follower_that_fell_behind():
    """A 9.5 s leader-pose outage of follower 2 (campaign seed 0, run 152): it stops, the
    leader drives on 4.7 m; without waiting the follower needed 10.7 s to be back in its
    slot (it closes at 1.0 - 0.5 m/s).  The leader now slows once a follower is 1 m from
    its slot and stops at 2 m."""
    import dataclasses
    scn = dataclasses.replace(PAPER, extra={**PAPER.extra, "outages": (
        {"robot": 2, "start": 43.41, "duration": 9.49},)})
    r = sim.run(scn)
    m = compute_metrics(scn, r.cols, r.wall_time)
    g = grid_from_rows(r.cols, [1, 2, 3])
    e = formation_errors(scn, g)[2]
    end = 43.41 + 9.49
    back = np.nonzero((g.t >= end) & (e < 0.1))[0]
    assert m["collisions"] == 0 and m["envelope_violations"] == 0
    assert e[(g.t > 43.0) & (g.t < end)].max() <= 2.2          # the leader waited
    assert len(back) and g.t[back[0]] - end <= 7.0
    assert m["robots"]["1"]["reached_goal"]


def test_a_leader_does_not_wait_for_a_follower_it_does_not_hear():
    ag = Agent.from_scenario(PAPER, 1)
    obstacles = (np.zeros((0, 2)), np.zeros(0), np.zeros((0, 2)))
    own = State(5.0, 5.0, math.pi / 4, 0.0, 0.0)
    far = State(0.0, 0.0, 0.0)                                   # 5 m from its slot
    waiting, free = Agent.from_scenario(PAPER, 1), Agent.from_scenario(PAPER, 1)
    for k in range(100):                                         # 1 s (own stays put)
        a = waiting.step(k * 0.01, own, None, obstacles, np.zeros((0, 2)), {2: far})
        b = free.step(k * 0.01, own, None, obstacles, np.zeros((0, 2)), {})
    assert a.ref.v == 0.0 and b.ref.v > 0.3 and not (waiting.halted or free.halted)
    assert ag.follower_lag(own, {2: far}) > 4.0 and ag.follower_lag(own, {}) == 0.0
