"""The plant's CAN side: the axis nodes' commands in, the sensor bursts and heartbeats out.

A mixin of :class:`plant.process.PlantProcess` (its buses, axes, counters and rejects):
what arrives on a robot's channel is decoded and handed to that robot's two axes; a frame
for another robot's node is counted as foreign, a bad one rejected by kind.
"""
from __future__ import annotations

from protocol import can_codec as cc
from protocol.bus import raw_receiver, send_burst, send_raw
from protocol.e2e import counter_at
from protocol.errors import ProtocolError


class CanIO:
    def send(self, bus, msg) -> None:
        self.send_many(bus, (msg,))

    def send_many(self, bus, msgs) -> None:
        try:
            send_burst(bus, msgs)
            self.counters["can_tx"] += len(msgs)
        except Exception:
            self.counters["can_errors"] += 1

    def send_raw(self, bus, frames) -> None:
        try:
            send_raw(bus, frames)
            self.counters["can_tx"] += len(frames)
        except Exception:
            self.counters["can_errors"] += 1

    def handle(self, rid: int, msg, now: float) -> None:
        """One can.Message from robot ``rid``'s channel (:meth:`handle_raw`)."""
        self.handle_raw(rid, cc.raw_of(msg), now)

    def handle_raw(self, rid: int, frame, now: float) -> None:
        """One raw frame (can_id, dlc, data) from robot ``rid``'s channel."""
        self.counters["can_rx"] += 1
        try:
            name, node, sig = cc.decode_raw(*frame)
        except ProtocolError as e:
            self.counters["decode_errors"] += 1
            self.rejects.reject(f"can{rid}", e.kind, str(e))
            return
        if name in (cc.NAME_ROBOT_STATUS, cc.NAME_POSE):
            self.counters["robot_status_rx"] += 1          # the robot's own status frames
            return
        axis = self.axes.get(node)
        if axis is None or node not in cc.axis_nodes(rid):
            self.counters["foreign_frames"] += 1
            return
        if name == cc.NAME_SET_INPUT_TORQUE:
            axis.set_input_torque(sig["input_torque"], now)
        elif name == cc.NAME_SET_AXIS_STATE:
            axis.set_axis_state(int(sig["axis_requested_state"]), now)
        elif name == cc.NAME_SET_CONTROLLER_MODE:
            axis.set_controller_mode(int(sig["control_mode"]), int(sig["input_mode"]))
        elif name == cc.NAME_CLEAR_ERRORS:
            axis.clear_errors()
        elif name == cc.NAME_ESTOP:
            axis.estop()
            self.counters["estops"] += 1

    def drain(self, fds, now: float) -> None:
        for fd in fds:
            rid, bus = self.fd_bus[fd]
            recv = raw_receiver(bus)         # raw frames: no can.Message per frame
            while True:
                frame = recv()
                if frame is None:
                    break
                self.handle_raw(rid, frame, now)

    def send_sensors(self, tick: int) -> None:
        """Encoder estimates and localisation fixes of the clock-grid tick ``tick``.

        The fix's E2E alive counter is protocol.e2e.counter_at(tick) (+1 per frame, so a
        robot can tell a burst of an earlier or later tick from the current one)."""
        pose = self.loc.measure(self.plant.state).tolist()
        c = counter_at(tick)
        for i, rid in enumerate(self.ids):
            # one burst per robot (one datagram on the fallback bus), the fix last: it
            # ends the burst for the robot (agents.feedback.Feedback.drain)
            sf = self.sensor_frames[i]
            burst = sf.encoders([(ax.node_id, ax.pos, ax.vel) for ax in self.robot_axes[i]])
            try:
                burst.append(sf.fix(*pose[i], c))
            except ProtocolError:
                self.counters["can_errors"] += 1
            self.send_raw(self.buses[rid], burst)

    def send_heartbeats(self) -> None:
        for i, rid in enumerate(self.ids):
            bus = self.buses[rid]
            for ax in self.robot_axes[i]:
                self.send(bus, cc.heartbeat(ax.node_id, ax.error, ax.state))
