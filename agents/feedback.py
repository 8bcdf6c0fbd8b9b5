"""The robot's read step: its CAN channel drained, the localisation fix checked end to end.

One tick's sensor burst from the plant is the two axes' encoder estimates, then the
robot's E2E-protected Pose frame (the fix), which ends the burst: the burst's encoder
estimates are committed together with it, so a sample never mixes two ticks.  Heartbeats
go to the axis supervisor's table (``hb``, ``axis_ok``).

The fix's E2E timeout counts the robot's own executed ticks too (as AUTOSAR's E2E check
counts its cycles): after a stall of this process, or of the whole machine, the first
tick must not call the feedback silent before the plant's frames had a tick to come.
"""
from __future__ import annotations

from protocol import can_codec as cc
from protocol.bus import raw_receiver
from protocol.e2e import E2EReceiver, E2EStatus
from protocol.errors import ProtocolError

POSE_TIMEOUT_TICKS = 10     # E2E timeout of the localisation fix, in control periods
# The fix's counter check tolerates as many lost frames as its timeout does (a jump of up
# to POSE_TIMEOUT_TICKS is OK; 11..14 are frames from the past, up to 4 back): loss is the
# timeout's job, the counter catches repeats and reordering.  A smaller max_delta would
# also throw away the first good fix after a short loss burst, so random loss would add
# up to the timeout's hold long before the timeout's own limit is lost.
POSE_MAX_DELTA = POSE_TIMEOUT_TICKS


class Feedback:
    """What reached the robot on CAN: the newest committed sample, heartbeats, E2E state."""

    def __init__(self, bus, robot_id: int, T: float, counters: dict, rejects):
        self.bus = bus
        self.left, self.right = cc.axis_nodes(robot_id)
        self.nodes = (self.left, self.right)
        self.pose_id = cc.POSE_BASE_ID | robot_id
        # the frames of every tick from our own axes, decoded without the id lookup
        self.decoders = cc.raw_decoders(node << 5 | cmd for node in self.nodes
                                        for cmd in (cc.CMD_GET_ENCODER_ESTIMATES, cc.CMD_HEARTBEAT))
        self.counters = counters
        self.rejects = rejects
        self.hb: dict[int, tuple[int, int, float]] = {}          # node -> (error, state, t)
        self.axis_ok: dict[int, bool] = {}      # node -> its last heartbeat: closed loop, no error
        self.pending: dict[int, tuple[float, float]] = {}        # node -> (pos, vel) this burst
        self.sample = None             # (right (pos, vel), left (pos, vel), fix, counter)
        self.sample_new = False
        self.pose_rx = E2EReceiver(timeout=POSE_TIMEOUT_TICKS * T, max_delta=POSE_MAX_DELTA)
        self.can_rx_t: float | None = None    # clock time of the newest frame of our axes/fix
        self.pose_bad: str | None = None      # last non-OK E2E status of the fix (since OK)
        self.fix_seen = False
        self.ticks_without_fix = 0

    def drain(self, now: float) -> None:
        """Every frame waiting on the bus, at clock time ``now`` (raw frames: no can.Message)."""
        recv = raw_receiver(self.bus)
        counters, pose_id, decoders = self.counters, self.pose_id, self.decoders
        while True:
            frame = recv()
            if frame is None:
                return
            counters["can_rx"] += 1
            can_id, dlc, data = frame
            fast = decoders.get(can_id)
            try:
                if fast is not None and dlc == fast[2] and len(data) == dlc:
                    name, node, _, decode = fast          # our axes' frames: no id lookup
                    sig = decode(data)
                elif cc.raw_id(can_id) == pose_id:
                    self._fix(frame, now)
                    continue
                else:
                    name, node, sig = cc.decode_raw(can_id, dlc, data)
            except ProtocolError as e:
                counters["can_errors"] += 1
                self.rejects.reject("can", e.kind, str(e))
                continue
            if node not in self.nodes:
                continue
            self.can_rx_t = now
            if name == cc.NAME_ENCODER_ESTIMATES:
                self.pending[node] = (sig["pos_estimate"], sig["vel_estimate"])
            elif name == cc.NAME_HEARTBEAT:
                err, state = int(sig["axis_error"]), int(sig["axis_state"])
                self.hb[node] = (err, state, now)
                self.axis_ok[node] = err == 0 and state == cc.AXIS_STATE_CLOSED_LOOP_CONTROL

    def _fix(self, frame, now: float) -> None:
        status, _, _, sig = cc.decode_e2e_raw(*frame, self.pose_rx, now)
        self.can_rx_t = now
        pend = self.pending
        if status is E2EStatus.OK:
            fix = (sig["x"], sig["y"], sig["theta"])
            counter = int(sig["counter"])
            self.pose_bad = None
            self.fix_seen = True
        else:
            self.counters["pose_not_ok"] += 1
            self.rejects.reject("fix", status.value, f"localisation fix {status.value}")
            self.pose_bad = status.value
            fix, counter = None, None
        if self.left in pend and self.right in pend:
            self.sample = (pend[self.right], pend[self.left], fix, counter)
            self.sample_new = True
        elif fix is not None:
            self.sample = (None, None, fix, counter)
            self.sample_new = True
        pend.clear()

    def read(self, now: float) -> None:
        """The tick's read: drain the bus and count this tick for the fix's timeout."""
        self.drain(now)
        self.ticks_without_fix = 0 if self.fix_seen else self.ticks_without_fix + 1
        self.fix_seen = False

    def take(self):
        """The sample committed since the last take, or None."""
        if not self.sample_new:
            return None
        self.sample_new = False
        return self.sample

    def hold_reason(self, now: float) -> str | None:
        """Why the robot must hold on its own feedback (None: the fix is fine): nothing at
        all from the plant, frames failing E2E, or late."""
        if self.ticks_without_fix < POSE_TIMEOUT_TICKS or \
                self.pose_rx.check(now) is not E2EStatus.TIMEOUT:
            return None
        if self.can_rx_t is None or now - self.can_rx_t > self.pose_rx.timeout:
            return "feedback silent"
        if self.pose_bad is not None:
            return f"pose e2e {self.pose_bad}"
        return "pose timeout"
