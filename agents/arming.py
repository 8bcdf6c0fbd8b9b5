"""The robot's arming phase: its axes armed, its liveliness declared, the start awaited.

A pre-start loop at the control rate: wait for both axes' heartbeats, send the arming
sequence (agents.axes), feed the watchdogs with zero torque until both heartbeats report
closed loop without error (re-sending the sequence every ARM_RETRY wall s); then declare
the liveliness token ``alive/robot/<N>``, print ``READY robot N`` and publish the pose
(so followers know their leader at t = 0) until the plant's start time t0.
"""
from __future__ import annotations

import math
import time

from agents.estimator import estimate_own
from agents.loop import FixedRateLoop
from formation import runtime
from protocol import keys
from protocol.zenoh_config import declare_alive

ARM_TIMEOUT = 10.0          # s to see heartbeats and a closed-loop confirmation (arm_limit)
ARM_RETRY = 0.5             # wall s between re-sent arming requests


class ArmError(RuntimeError):
    pass


def arm_limit(clock) -> float:
    """Wall seconds the axes have to arm in: ARM_TIMEOUT, or ARM_TIMEOUT of the clock when
    that is longer (the plant's heartbeats come on its clock: every 2 s of wall time at
    0.05x, so a wall-time limit ran out before a slow clock armed)."""
    return max(ARM_TIMEOUT, clock.to_wall(ARM_TIMEOUT))


def arm_and_wait_start(robot) -> bool:
    """The phase for agents.robot.Robot ``robot``; False if stopped."""
    clock, axes = robot.clock, robot.axes
    t_begin = time.monotonic()
    limit = arm_limit(clock)
    phase = {"state": "wait_hb", "sent": -math.inf, "sent_wall": 0.0}

    def tick(k, deadline):
        now = clock.now()
        robot.feedback.drain(now)
        st = phase["state"]
        if st == "wait_hb":
            if axes.heard_all():
                axes.arm()
                phase.update(state="arming", sent=now, sent_wall=time.monotonic())
        elif st == "arming":
            robot.output.torque(0.0, 0.0)
            if axes.armed(phase["sent"]):
                phase["state"] = "armed"
                robot.token = declare_alive(robot.session, keys.alive_robot_key(robot.team, robot.rid))
                runtime.ready_line(f"robot {robot.rid}")
            elif time.monotonic() - phase["sent_wall"] > ARM_RETRY:
                axes.arm()
                phase.update(sent=now, sent_wall=time.monotonic())
        else:
            robot.output.torque(0.0, 0.0)
            own = estimate_own(robot.own, robot.feedback.take(), deadline)
            if robot.filter.initialised:
                robot.publish_pose(now, own)
        if phase["state"] != "armed" and time.monotonic() - t_begin > limit:
            missing = axes.missing()
            raise ArmError(f"axes not armed within {limit:.0f} s "
                           f"(no heartbeat from nodes {missing})" if missing else
                           f"axes not armed within {limit:.0f} s "
                           f"(heartbeats: {robot.feedback.hb})")

    def done() -> bool:
        if robot.stop():
            return True
        return (phase["state"] == "armed" and robot.t0 is not None
                and robot.filter.initialised          # a restart mid-run knows where it is
                and clock.now() >= robot.t0 + robot.phase - robot.T)

    FixedRateLoop(clock, robot.T, t0=clock.now()).run(tick, done)
    return not robot.stop()
