"""The robot's status: ``/status`` on Zenoh (and its records) and RobotStatus on CAN.

The Zenoh status goes out about once a wall second and whenever the mode or its reason
changes; the CAN status at 10 Hz.  Each robot publishes on its own tick of the second
(and of the CAN status period): the status publications of all processes must not land
on one tick of two CPUs.
"""
from __future__ import annotations

from protocol import can_codec as cc
from protocol.e2e import next_counter
from protocol.errors import ProtocolError
from protocol.messages import LoopStats, Status

CAN_MODE = {"arming": cc.MODE_WAITING, "run": cc.MODE_RUNNING, "hold": cc.MODE_WAITING,
            "done": cc.MODE_DONE, "fault": cc.MODE_FAULT, "stopping": cc.MODE_WAITING,
            "overload": cc.MODE_FAULT, "halted": cc.MODE_FAULT}


def loop_stats_message(loop, rate_hz: float) -> LoopStats:
    """The last two seconds of the loop's timing (agents.loop.FixedRateLoop ``loop``)."""
    if loop is None or not loop.stats.n:
        return LoopStats()
    s = loop.stats.summary(last=int(rate_hz * 2))
    return LoopStats(ticks=s["ticks"], overruns=s["overruns"],
                     jitter_p50=s["jitter_ms"]["p50"] / 1e3,
                     jitter_p99=s["jitter_ms"]["p99"] / 1e3,
                     jitter_max=s["jitter_ms"]["max"] / 1e3,
                     exec_p50=s["exec_ms"]["p50"] / 1e3, exec_p99=s["exec_ms"]["p99"] / 1e3,
                     exec_max=s["exec_ms"]["max"] / 1e3)


class StatusSchedule:
    """Which ticks publish: ``zenoh(k, mode, reason)`` and ``can(k)``."""

    def __init__(self, robot_id: int, rate_hz: float, speed: float):
        self.every = max(1, int(round(rate_hz * speed)))      # ~1 wall second
        self.can_every = max(1, int(round(rate_hz / 10)))
        self.slot = (robot_id * 37) % self.every
        self.can_slot = robot_id % self.can_every
        self.last = None                                      # (mode, reason) last published

    def zenoh(self, k: int, mode: str, reason: str) -> bool:
        if k % self.every == self.slot or k == 0 or (mode, reason) != self.last:
            self.last = (mode, reason)
            return True
        return False

    def can(self, k: int) -> bool:
        return k % self.can_every == self.can_slot


class StatusReporter:
    def __init__(self, robot_id: int, rate_hz: float, clock, publisher, output, counters: dict):
        self.rid = robot_id
        self.rate = rate_hz
        self.clock = clock
        self.publisher = publisher        # Zenoh publisher of protocol.keys.status_key
        self.output = output              # agents.command.CommandOutput
        self.counters = counters
        self.seq = 0
        self.can_counter = 0

    def publish(self, now: float, mode: str, reason: str, loop, counters: dict) -> None:
        """One Status on Zenoh; ``counters`` the robot's (Robot.all_counters)."""
        self.seq += 1
        st = loop_stats_message(loop, self.rate)
        try:
            self.publisher.put(Status(self.rid, self.seq, max(now, 0.0), mode, reason[:200],
                                      st, counters).encode())
        except Exception:
            self.counters["zenoh_errors"] += 1

    def send_can(self, mode: str, reason: str, loop) -> None:
        """One RobotStatus frame (its flags from the mode and the hold's reason)."""
        self.can_counter = next_counter(self.can_counter)
        stats = loop.stats if loop is not None else None
        exec_s = 0.0
        if stats is not None and stats.n:
            exec_s = min(0.65535, self.clock.to_wall(float(stats._exec[stats.n - 1])))
        hold = mode == "hold"
        try:
            self.output.send(cc.robot_status(
                self.rid, CAN_MODE.get(mode, cc.MODE_WAITING), self.can_counter,
                done=mode == "done", leader_timeout=hold and reason.startswith("leader"),
                pose_timeout=hold and reason.startswith(("pose", "feedback")),
                axis_fault=mode == "fault", loop_time=exec_s,
                overruns=min(65535, stats.overruns if stats else 0)))
        except ProtocolError:
            self.counters["can_errors"] += 1
