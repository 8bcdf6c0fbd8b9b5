"""The chain frame through the robot processes (Agent.use_chain_frame): a follower's pose
carries the frame it turned its slot with (``fth``, ``fom``), and its own follower's leader
input turns that frame on to its tick and hands it to the core's step; with the chain
frame off the core gets ``frame=None`` (eq. 22 on the leader's own heading)."""
from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from agents.control import Control
from agents.leader_input import LeaderInput
from agents.poses import PoseExchange
from agents.robot import Robot
from formation.core.agent import State
from formation.core.angles import wrap
from formation.core.obstacles import propagated
from formation.core.params import RobotParams
from formation.scenario import load
from protocol import keys
from protocol.messages import Pose
from protocol.rejects import Rejects
from test_tick_parts import FakeClock, FakeSession, Watch, counters

SCN = load(Path(__file__).resolve().parents[2] / "scenarios" / "chain-5.toml")   # 4 follows 2
RATE = SCN.control["rate_hz"]
T = 1.0 / RATE
FAR = propagated([[40.0, 40.0]], [1.0], [[0.0, 0.0]], 0.0)


def control(rid: int, chain: bool) -> Control:
    """Robot ``rid``'s Control, the chain frame as the scenario says ([follower] chain_frame,
    on by default)."""
    scn = SCN.override(follower={"chain_frame": chain})
    return Control(scn, rid, RobotParams.nominal(scn), RATE, counters())


def spy_step(ctl: Control) -> list:
    """The ``frame`` every Agent.step of ``ctl``'s core is given."""
    seen, step = [], ctl.agent.step

    def spy(*a, **kw):
        seen.append(a[6] if len(a) > 6 else kw.get("frame"))
        return step(*a, **kw)
    ctl.agent.step = spy
    return seen


def leader_pose_view(rid: int, leader_pose: Pose, now: float, t: float):
    li = LeaderInput(SCN, rid, Rejects("t"), counters(), Watch(), "k")
    li.offer(leader_pose, leader_pose.stamp + 0.001)
    return li.read(now, t, 0.0, T)


def test_a_follower_publishes_the_frame_it_turned_its_slot_with():
    ctl = control(2, chain=True)
    lead = State(*SCN.robot_by_id(1).start)._replace(v=0.3, w=0.2)
    view = SimpleNamespace(state=lead, why="", newest=None, frame=(0.4, 0.15))
    own = State(*SCN.robot_by_id(2).start)
    ctl.step(0.0, own, view, FAR, np.zeros((0, 2)), None)
    assert ctl.agent.frame_out == (0.4, 0.15)
    session = FakeSession()
    ex = PoseExchange(SCN, 2, session, "t", FakeClock(), counters(), Rejects("t"),
                      LeaderInput(SCN, 2, Rejects("t"), counters(), Watch(), "k"))
    robot = SimpleNamespace(exchange=ex, mode="run", control=ctl)
    Robot.publish_pose(robot, 1.0, own)               # the tick's pose put (agents.robot)
    p = Pose.decode(session.pubs[keys.pose_key("t", 2)].payloads[-1])
    assert p.frame == (0.4, 0.15) and p.theta == own.theta
    # without the chain frame the follower sends its own heading and turn rate
    off = control(2, chain=False)
    off.step(0.0, own, view, FAR, np.zeros((0, 2)), None)
    robot.control = off
    Robot.publish_pose(robot, 2.0, own._replace(theta=0.7, w=-0.1))
    p = Pose.decode(session.pubs[keys.pose_key("t", 2)].payloads[-1])
    assert off.agent.frame_out is None and p.frame == (0.7, -0.1)


@pytest.mark.parametrize("chain", [True, False])
def test_a_depth_2_follower_steps_with_its_leaders_frame_predicted_to_its_tick(chain):
    k_leader, k = 100, 103                            # robot 2's tick, robot 4's, 3 ticks on
    spec2 = SCN.robot_by_id(2)
    sent = Pose(2, k_leader, k_leader * T, spec2.start[0], spec2.start[1], spec2.start[2],
                0.3, -0.4, "run", frame_theta=3.13, frame_w=1.0)
    view = leader_pose_view(4, sent, k * T + 0.002, k * T)
    age = (k - k_leader) * T
    assert view.state is not None
    assert view.frame[1] == 1.0
    assert view.frame[0] == pytest.approx(wrap(3.13 + 1.0 * age), abs=1e-12)
    assert view.frame[0] < 0                          # turned through pi, wrapped as theta is
    assert view.state.theta == pytest.approx(wrap(spec2.start[2] - 0.4 * age), abs=1e-12)
    ctl = control(4, chain)
    seen = spy_step(ctl)
    ctl.step(k * T, State(*SCN.robot_by_id(4).start), view, FAR, np.zeros((0, 2)), None)
    assert seen == [view.frame if chain else None]
    assert ctl.agent.frame_out == (view.frame if chain else None)


def test_the_frame_of_a_plain_pose_is_the_leaders_estimated_heading():
    """A depth-1 follower's frame (its leader's pose frame = the leader's own theta, w) is
    the same (heading, rate) the core takes with ``frame=None``."""
    sent = Pose(1, 50, 50 * T, 1.0, 2.0, 3.0, 0.5, 0.8, "run")
    view = leader_pose_view(2, sent, 52 * T + 0.001, 52 * T)
    assert view.frame == (view.state.theta, view.state.w)


def test_no_frame_without_a_usable_leader():
    sent = Pose(2, 10, 10 * T, 0.0, 0.0, 0.0, 0.0, 0.0, "run", 1.0, 0.0)
    late = 10 * T + SCN.follower["staleness_limit"] + 0.1
    view = leader_pose_view(4, sent, late, late)
    assert view.state is None and view.frame is None and view.why == "leader stale"


def test_a_core_rebuilt_in_the_run_keeps_the_chain_frame():
    ctl = control(4, chain=True)
    ctl.join_at((1.0, 2.0, 0.3))
    assert ctl.agent.chain_frame
    ctl.use_chain_frame(False)
    ctl.join_at((1.0, 2.0, 0.3))
    assert not ctl.agent.chain_frame
    assert not control(4, chain=False).agent.chain_frame
    assert Control(SCN, 4, RobotParams.nominal(SCN), RATE, counters()).agent.chain_frame
