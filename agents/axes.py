"""The axis supervisor: the robot's two ODrive axes armed, watched and re-armed.

Arming (and re-arming a tripped axis) is one sequence per axis: Clear_Errors,
Set_Controller_Mode(TORQUE, PASSTHROUGH), Set_Axis_State(CLOSED_LOOP).  An axis whose
heartbeat reports the watchdog tripped or any state but closed loop is re-armed once per
heartbeat; an estop request is fatal.  While an axis does not report closed loop without
error the robot holds: the axes do not apply its torques, and stepping the controller on
would wind up its sliding surface against a robot that brakes.
"""
from __future__ import annotations

from protocol import can_codec as cc

FATAL_AXIS_ERRORS = cc.AXIS_ERROR_ESTOP_REQUESTED


def arm_frames(node: int) -> tuple:
    return (cc.clear_errors(node),
            cc.set_controller_mode(node, cc.CONTROL_MODE_TORQUE_CONTROL, cc.INPUT_MODE_PASSTHROUGH),
            cc.set_axis_state(node, cc.AXIS_STATE_CLOSED_LOOP_CONTROL))


class AxisSupervisor:
    """Over the heartbeat table of agents.feedback.Feedback, sending through
    agents.command.CommandOutput."""

    def __init__(self, feedback, output, counters: dict):
        self.feedback = feedback
        self.output = output
        self.nodes = feedback.nodes
        self.counters = counters
        counters.setdefault("watchdog_rearms", 0)

    def arm(self, nodes=None) -> None:
        for node in self.nodes if nodes is None else nodes:
            for msg in arm_frames(node):
                self.output.send(msg)

    def heard_all(self) -> bool:
        return all(n in self.feedback.hb for n in self.nodes)

    def armed(self, since: float) -> bool:
        """Both axes reported closed loop without error in a heartbeat after ``since``."""
        hb = self.feedback.hb
        return all(n in hb and hb[n][2] > since and hb[n][0] == 0
                   and hb[n][1] == cc.AXIS_STATE_CLOSED_LOOP_CONTROL for n in self.nodes)

    def supervise(self, now: float) -> str | None:
        """The tick's check of the newest heartbeats: re-arm a tripped axis; the reason of
        a fatal error (the robot must stop), else None."""
        hb = self.feedback.hb
        for node in self.nodes:
            h = hb.get(node)
            if h is None:
                continue
            err, state, _ = h
            if err & FATAL_AXIS_ERRORS:
                return f"axis {node} error 0x{err:08X}"
            if err & cc.AXIS_ERROR_WATCHDOG_TIMER_EXPIRED or state != cc.AXIS_STATE_CLOSED_LOOP_CONTROL:
                self.counters["watchdog_rearms"] += 1
                self.arm((node,))
                # once per heartbeat: the next one tells whether the re-arm took
                hb[node] = (0, cc.AXIS_STATE_CLOSED_LOOP_CONTROL, now)
        return None

    def hold_reason(self) -> str | None:
        if not all(self.feedback.axis_ok.get(n, False) for n in self.nodes):
            return "axes not armed"
        return None

    def missing(self) -> list[int]:
        return [n for n in self.nodes if n not in self.feedback.hb]
