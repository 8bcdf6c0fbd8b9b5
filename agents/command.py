"""The robot's write step: frames to its axes on its CAN channel.

A full or closed bus must not kill the loop: a failed send is counted (``can_errors``)
and the next tick sends again.
"""
from __future__ import annotations

from protocol import can_codec as cc
from protocol.can_frames import TorqueFrames
from protocol.bus import send_burst, send_raw


class CommandOutput:
    def __init__(self, bus, robot_id: int, clock, counters: dict):
        self.bus = bus
        self.left, self.right = cc.axis_nodes(robot_id)
        self.nodes = (self.left, self.right)
        self.clock = clock
        self.counters = counters
        self.torque_sent = float("nan")   # clock time of the newest torque burst
        self._torque = TorqueFrames(self.right, self.left)     # the nodes checked once

    def send(self, msg) -> None:
        self.send_many((msg,))

    def send_many(self, msgs) -> None:
        try:
            send_burst(self.bus, msgs)
            self.counters["can_tx"] += len(msgs)
        except Exception:
            self.counters["can_errors"] += 1

    def torque(self, tau_right: float, tau_left: float) -> None:
        """Set_Input_Torque to both axes, as one burst (one datagram on the fallback bus),
        as raw frames (the bytes of cc.set_input_torque; a non-finite torque raises as there)."""
        frames = self._torque.frames(cc.RIGHT_SIGN * tau_right, cc.LEFT_SIGN * tau_left)
        try:
            send_raw(self.bus, frames)
            self.counters["can_tx"] += 2
        except Exception:
            self.counters["can_errors"] += 1
        self.torque_sent = self.clock.now()

    def idle(self) -> None:
        """Zero torque, then both axes IDLE (the process is ending)."""
        self.torque(0.0, 0.0)
        for node in self.nodes:
            self.send(cc.set_axis_state(node, cc.AXIS_STATE_IDLE))
