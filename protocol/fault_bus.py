"""A CAN bus wrapper that injects the scenario's ``[[can_faults]]`` on one robot's channel.

    bus = FaultBus(inner_bus, faults, seed, time_fn)   # faults: the scenario's entries
                                                       # for this robot (dicts)

``time_fn()`` returns the scenario time now (clock seconds since t0), or None before the
start (no fault applies then).  Each fault is a window ``[start, start + duration)`` of
scenario time with a kind:

=============  ===========================================================================
``drop``       each frame is lost with ``probability``
``delay``      each frame (with ``probability``) is held back ``delay`` s, then delivered
``duplicate``  each frame (with ``probability``) is delivered twice
``corrupt``    each of our E2E frames (Pose, Robot_Status; with ``probability``) arrives
               with a bad CRC byte; the ODrive frames pass (CANSimple has no CRC)
``silent``     nothing passes (a dead transceiver / cut cable)
=============  ===========================================================================

``direction``: ``rx`` (default) applies the fault to what the robot receives (its
feedback: heartbeats, encoder estimates, localisation fixes), ``tx`` to what it sends
(torque and axis commands, status frames), ``both`` to both.

Seeded (``random.Random(seed)``): the same seed and the same frame sequence give the same
faults.  ``counts`` holds the frames affected per ``<direction>_<kind>``.  Everything else
(``fileno``, ``shutdown``, ``state``...) is the inner bus's.  ``recv_raw`` / ``send_raw_many``
(the loops' raw frames, protocol.can_codec) pass a frame through as it is while no fault
of its direction is active, and through the same rules as a can.Message otherwise.
"""
from __future__ import annotations

import heapq
import itertools
import random
from typing import Callable, Iterable, Mapping

import can

from protocol import can_codec as cc
from protocol.bus import raw_receiver, send_burst, send_raw

KINDS = ("drop", "delay", "duplicate", "corrupt", "silent")
_E2E_NODES = (cc.POSE_NODE, cc.STATUS_NODE)


def faults_for(scn, robot_id: int) -> list[dict]:
    """The scenario's ``[[can_faults]]`` entries on robot ``robot_id``'s channel."""
    return [dict(f) for f in scn.extra.get("can_faults", ()) if f["robot"] == robot_id]


def corrupted(msg: can.Message) -> can.Message:
    """A copy of one of our E2E frames with its CRC byte inverted (always a CRC mismatch)."""
    data = bytearray(msg.data)
    if data:
        data[0] ^= 0xFF                   # byte 0 is the CRC of Pose and Robot_Status
    return can.Message(arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id,
                       dlc=msg.dlc, data=bytes(data), timestamp=msg.timestamp,
                       channel=msg.channel)


def is_e2e(msg: can.Message) -> bool:
    return not msg.is_extended_id and (msg.arbitration_id >> 5) in _E2E_NODES


class FaultBus:
    def __init__(self, bus, faults: Iterable[Mapping], seed: int = 0,
                 time_fn: Callable[[], float | None] | None = None):
        self.bus = bus
        self.faults = [dict(f) for f in faults]
        for f in self.faults:
            if f["kind"] not in KINDS:
                raise ValueError(f"unknown CAN fault kind {f['kind']!r}")
        self.rng = random.Random(seed)
        self.time_fn = time_fn or (lambda: None)
        self.counts: dict[str, int] = {}
        self._held: list[tuple[float, int, str, can.Message]] = []   # (release t, n, dir, msg)
        self._ready: list[can.Message] = []                          # rx frames due now
        self._n = itertools.count()
        self._recv_raw = None

    # --- fault selection ------------------------------------------------------------------
    def _active(self, t: float | None, direction: str) -> list[dict]:
        if t is None or not self.faults:
            return []
        return [f for f in self.faults if f["direction"] in (direction, "both")
                and f["start"] <= t < f["start"] + f["duration"]]

    def _count(self, direction: str, kind: str) -> None:
        key = f"{direction}_{kind}"
        self.counts[key] = self.counts.get(key, 0) + 1

    def _apply(self, msg: can.Message, direction: str, t: float | None) -> list[tuple[float, can.Message]]:
        """What becomes of one frame: [(release time, frame), ...] (empty = lost)."""
        active = self._active(t, direction)
        if not active:
            return [(-1.0, msg)]
        out = [msg]
        release = t
        for f in active:
            kind, p = f["kind"], f["probability"]
            if kind == "silent":
                self._count(direction, kind)
                return []
            hit = p >= 1.0 or self.rng.random() < p
            if not hit:
                continue
            if kind == "drop":
                self._count(direction, kind)
                return []
            if kind == "corrupt":
                if is_e2e(msg):
                    self._count(direction, kind)
                    out = [corrupted(m) for m in out]
            elif kind == "duplicate":
                self._count(direction, kind)
                out = out + [out[-1]]
            elif kind == "delay":
                self._count(direction, kind)
                release = max(release, t + f["delay"])
        return [(release if release > t else -1.0, m) for m in out]

    def _release_due(self, t: float | None) -> None:
        while self._held and (t is None or self._held[0][0] <= t):
            _, _, direction, msg = heapq.heappop(self._held)
            if direction == "tx":
                self.bus.send(msg)
            else:
                self._ready.append(msg)

    # --- python-can surface ---------------------------------------------------------------
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        t = self.time_fn()
        self._release_due(t)
        for release, m in self._apply(msg, "tx", t):
            if release < 0:
                self.bus.send(m) if timeout is None else self.bus.send(m, timeout)
            else:
                heapq.heappush(self._held, (release, next(self._n), "tx", m))

    def send_many(self, msgs, timeout: float | None = None) -> None:
        """A burst: each frame's faults as in :meth:`send`, the frames that pass now in one
        burst of the inner bus (never the inner bus's send_many around the faults)."""
        self._send_many(msgs, timeout, self.time_fn())

    def _send_many(self, msgs, timeout, t) -> None:
        self._release_due(t)
        now = []
        for msg in msgs:
            for release, m in self._apply(msg, "tx", t):
                if release < 0:
                    now.append(m)
                else:
                    heapq.heappush(self._held, (release, next(self._n), "tx", m))
        if now:
            send_burst(self.bus, now, timeout)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        t = self.time_fn()
        self._release_due(t)
        while not self._ready:
            msg = self.bus.recv(timeout)
            if msg is None:
                return None
            for release, m in self._apply(msg, "rx", t):
                if release < 0:
                    self._ready.append(m)
                else:
                    heapq.heappush(self._held, (release, next(self._n), "rx", m))
            timeout = 0.0 if timeout is not None else timeout
        return self._ready.pop(0)

    def recv_raw(self):
        """:meth:`recv` (0.0) as a raw frame (can_id, dlc, data), or None."""
        t = self.time_fn()
        self._release_due(t)
        if self._recv_raw is None:
            self._recv_raw = raw_receiver(self.bus)
        while not self._ready:
            raw = self._recv_raw()
            if raw is None:
                return None
            if not self._active(t, "rx"):
                return raw
            for release, m in self._apply(cc.message_of(*raw), "rx", t):
                if release < 0:
                    self._ready.append(m)
                else:
                    heapq.heappush(self._held, (release, next(self._n), "rx", m))
        return cc.raw_of(self._ready.pop(0))

    def send_raw_many(self, frames, timeout: float | None = None) -> None:
        """:meth:`send_many` of raw frames (can_id, dlc, data)."""
        t = self.time_fn()
        if self._active(t, "tx"):
            self._send_many([cc.message_of(*f) for f in frames], timeout, t)
            return
        self._release_due(t)
        send_raw(self.bus, frames, timeout)

    def shutdown(self) -> None:
        self.bus.shutdown()

    def __getattr__(self, name):            # fileno, state, channel_info, ...
        return getattr(self.bus, name)
