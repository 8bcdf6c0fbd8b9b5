"""Opening a CAN bus: ``open_bus(interface="auto", channel=..., **kw) -> can.BusABC``.

* ``interface="socketcan"``: python-can's SocketCAN bus on e.g. ``vcan1`` / ``can0``
  (Linux kernels with SocketCAN; create a virtual one with
  ``ip link add dev vcan1 type vcan && ip link set up vcan1``).
* ``interface="formation_udp"``: the loopback-only UDP fallback (:mod:`protocol.udp_bus`),
  for kernels without SocketCAN (our containers and CI).
* ``interface="auto"``: SocketCAN if the SocketCAN channel exists as a network interface
  (``/sys/class/net/<channel>``), the fallback otherwise; one INFO line on logger
  ``protocol.bus`` says which one was chosen.
* any other python-can interface name is passed through to ``can.Bus``.

Channel naming (:func:`channel_name`): by default each robot has its own bus, as a real
robot does - ``"robot<id>"`` on the fallback, ``"vcan<id>"`` on SocketCAN (prefix
configurable).  With ``shared=True`` all robots use one channel (``"formation"`` /
``"vcan0"``); node ids stay unique because they derive from the robot id
(:func:`protocol.can_codec.axis_nodes`).

``open_bus(channel=None, robot_id=r, shared=...)`` derives the channel from the robot id:
with ``auto`` the SocketCAN name is tried first, then the fallback name.

SocketCAN specifics (exercised for real in a VM: tests/vm/):

* a channel that cannot be opened (no such interface, no CAN in the kernel) is one line,
  :class:`protocol.errors.UsageError` (exit 2), naming the channel and ``docker/vcan-setup.sh``;
* a link that goes down while open (``ip link set vcan2 down``) is no exception: the kernel
  reports ENETDOWN once on the socket, :class:`LinkSocketcanBus` turns that into "no frame",
  says so in one line on logger ``protocol.bus`` (and again when frames are back) and counts
  it in ``link_down``; sends on the down link fail as sends on a full bus do (the robot and
  plant loops ride over those), so the robot on it sees its feedback go silent and holds.
"""

from __future__ import annotations

import errno
import logging
import os
import select
import socket
import struct
import time

import can

from protocol.can_codec import CAN_RTR_FLAG, message_of, raw_of

try:                                   # python-can's SocketCAN module is Linux-only in places
    from can.interfaces.socketcan import SocketcanBus
except Exception:                      # pragma: no cover - not Linux
    SocketcanBus = can.BusABC

log = logging.getLogger("protocol.bus")

FALLBACK_INTERFACE = "formation_udp"
SHARED_FALLBACK_CHANNEL = "formation"
SHARED_SOCKETCAN_CHANNEL = "vcan0"


def channel_name(robot_id: int | None = None, *, kind: str = "formation_udp", shared: bool = False,
                 prefix: str | None = None, shared_name: str | None = None) -> str:
    """Channel of robot ``robot_id`` (or of the shared bus) for ``kind`` = "formation_udp" |
    "socketcan": "robot3" / "vcan3", shared: "formation" / "vcan0"."""
    sock = kind == "socketcan"
    if shared:
        return shared_name or (SHARED_SOCKETCAN_CHANNEL if sock else SHARED_FALLBACK_CHANNEL)
    if robot_id is None:
        raise ValueError("channel_name needs robot_id unless shared=True")
    return f"{prefix or ('vcan' if sock else 'robot')}{int(robot_id)}"


def socketcan_available(channel: str) -> bool:
    """True if ``channel`` is an existing network interface of a SocketCAN-capable kernel."""
    return (bool(channel) and "/" not in channel and hasattr(socket, "AF_CAN")
            and os.path.exists(f"/sys/class/net/{channel}"))


def open_bus(interface: str = "auto", channel: str | None = None, *, robot_id: int | None = None,
             shared: bool = False, **kw) -> can.BusABC:
    """Open a python-can bus (see module doc).  Extra keywords go to the bus class
    (``receive_own_messages``, ``can_filters``, ``ttl``/``local_address`` for the fallback...)."""
    if interface == "auto":
        if channel is not None:
            sc_channel = fb_channel = channel
        else:
            sc_channel = channel_name(robot_id, kind="socketcan", shared=shared)
            fb_channel = channel_name(robot_id, kind=FALLBACK_INTERFACE, shared=shared)
        if socketcan_available(sc_channel):
            log.info("CAN bus: socketcan on %s", sc_channel)
            return open_socketcan(sc_channel, **kw)
        log.info("CAN bus: %s loopback fallback on channel %r (no SocketCAN interface %r)",
                 FALLBACK_INTERFACE, fb_channel, sc_channel)
        return _fallback(fb_channel, **kw)
    if channel is None:
        channel = channel_name(robot_id, kind=interface, shared=shared)
    if interface == FALLBACK_INTERFACE:
        log.info("CAN bus: %s loopback fallback on channel %r", FALLBACK_INTERFACE, channel)
        return _fallback(channel, **kw)
    log.info("CAN bus: %s on %s", interface, channel)
    if interface == "socketcan":
        return open_socketcan(channel, **kw)
    return can.Bus(interface=interface, channel=channel, **kw)


# --- SocketCAN ---------------------------------------------------------------------------
LINK_ERRNOS = (errno.ENETDOWN, errno.ENXIO, errno.ENODEV)


class LinkSocketcanBus(SocketcanBus):
    """python-can's SocketCAN bus, except that the link going down is not an exception on
    receive (python-can raises CanOperationError from ``recv``, which ended a Notifier's
    thread, or the plant's loop): one log line, ``None`` (no frame), ``link_down`` += 1."""

    link_down = 0
    _down_at: float | None = None      # time.time() of the report (frames are stamped so)
    _frame = None                      # recv_raw's buffer: one struct canfd_frame

    def _link_down(self, code: int) -> None:
        self.link_down += 1
        if self._down_at is None:
            log.warning("CAN bus %s: link down (%s): no frames until it is back up",
                        self.channel, os.strerror(code))
        self._down_at = time.time()

    def recv_raw(self):
        """The next frame as (can_id, dlc, data), None if none waits (never blocks): one
        ``recv_into`` of the raw socket, no can.Message.  While the link is reported down,
        or with filters python-can applies itself, it is ``recv(0.0)``'s frame."""
        if self._down_at is not None or (self._filters and not self._is_filtered):
            msg = self.recv(0.0)
            return None if msg is None else raw_of(msg)
        if self._frame is None:
            self._frame = bytearray(CANFD_MTU)
        try:
            n = self.socket.recv_into(self._frame, CANFD_MTU, socket.MSG_DONTWAIT)
        except BlockingIOError:
            return None
        except OSError as e:
            if e.errno not in LINK_ERRNOS:
                raise can.CanOperationError(f"Error receiving: {e.strerror}", e.errno) from e
            self._link_down(e.errno)
            return None
        return parse_can_frame(bytes(self._frame[:n]))

    def send_raw_many(self, frames, timeout: float | None = None) -> None:
        """Raw frames (can_id, dlc, data), in order, as python-can's ``send`` writes each
        (the same struct can_frame bytes, the same wait for the socket, the same
        CanOperationError), without a can.Message per frame.  A remote frame, a payload
        over 8 bytes or a bus bound to every interface goes python-can's own way."""
        wait = 0.0 if timeout is None else timeout
        for can_id, dlc, data in frames:
            if can_id & CAN_RTR_FLAG or len(data) > 8 or self.channel == "":
                self.send(message_of(can_id, dlc, data), timeout)
            else:
                self._send_frame(_TX_FRAME.pack(can_id, len(data), 0, dlc, data), wait)

    def _send_frame(self, frame: bytes, wait: float) -> None:
        """python-can's ``SocketcanBus.send`` loop on a built frame."""
        started, left = time.time(), wait
        while left >= 0:
            if not select.select((), (self.socket,), (), left)[1]:
                break
            try:
                sent = self.socket.send(frame)
            except OSError as e:
                raise can.CanOperationError(f"Failed to transmit: {e.strerror}", e.errno) from e
            if sent == len(frame):
                return
            frame = frame[sent:]
            left = wait - (time.time() - started)
        raise can.CanOperationError("Transmit buffer full")

    def _recv_internal(self, timeout):
        try:
            msg, filtered = super()._recv_internal(timeout)
        except can.CanOperationError as e:
            if e.error_code not in LINK_ERRNOS:
                raise
            self._link_down(e.error_code)
            return None, self._is_filtered
        # frames queued before the link went down may still be read after the report
        if msg is not None and self._down_at is not None and msg.timestamp > self._down_at:
            self._down_at = None
            log.warning("CAN bus %s: frames again", self.channel)
        return msg, filtered


CANFD_MTU = 72
_CAN_FRAME = struct.Struct("=IBB1xB")          # can_id, len, flags, len8_dlc (linux/can.h)
_TX_FRAME = struct.Struct("=IBB1xB8s")         # ... and the payload, zero-padded to 8
_FD_DLC = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


def parse_can_frame(frame: bytes) -> tuple[int, int, bytes]:
    """A ``struct can_frame`` / ``canfd_frame`` read from a raw socket -> (can_id, dlc, data),
    as python-can's capture reads it (its data length rounding, len8_dlc of a classic frame)."""
    can_id, n, _, len8_dlc = _CAN_FRAME.unpack_from(frame)
    if n not in _FD_DLC:
        n = min(i for i in _FD_DLC if i >= n)
    dlc = n
    if len(frame) != CANFD_MTU and n == 8 and 8 < len8_dlc <= 15:
        dlc = len8_dlc
    # the id bits python-can keeps (11 of a standard frame), the flags; a remote frame's
    # data is empty (can.Message drops it)
    can_id &= 0xFFFFFFFF if can_id & 0x80000000 else 0xE00007FF
    return can_id, dlc, b"" if can_id & 0x40000000 else frame[8:8 + n]


def raw_receiver(bus):
    """``recv() -> (can_id, dlc, data) | None`` (never blocks) of any bus: its ``recv_raw``,
    else its ``recv(0.0)`` as a raw frame."""
    own = getattr(bus, "recv_raw", None)
    if own is not None:
        return own

    def recv():
        msg = bus.recv(0.0)
        return None if msg is None else raw_of(msg)
    return recv


def send_raw(bus, frames, timeout: float | None = None) -> None:
    """:func:`send_burst` of raw frames: the bus's ``send_raw_many``, else as can.Messages."""
    many = getattr(bus, "send_raw_many", None)
    if many is not None:
        many(frames, timeout)
        return
    send_burst(bus, [message_of(*f) for f in frames], timeout)


class _Quiet(logging.Filter):
    def filter(self, record) -> bool:       # python-can's own "Could not access" line
        return False


def _setup_hint(channel: str) -> str:
    import re
    m = re.fullmatch(r"vcan(\d+)", channel)
    make = (f"create it with `sudo docker/vcan-setup.sh up {m.group(1)}`" if m else
            f"bring {channel} up (`ip link set {channel} up type can bitrate ...`; "
            "docker/vcan-setup.sh creates virtual vcan<N>)")
    return make + ", or use --can-interface auto / formation_udp (the loopback fallback)"


def open_socketcan(channel: str, **kw) -> LinkSocketcanBus:
    """A :class:`LinkSocketcanBus` on ``channel``; a channel that cannot be opened is one line
    (``protocol.errors.UsageError``, exit 2) instead of python-can's traceback."""
    from .errors import UsageError
    if not hasattr(socket, "AF_CAN") or SocketcanBus is can.BusABC:
        raise UsageError(f"SocketCAN channel {channel}: this Python/OS has no AF_CAN "
                         "(SocketCAN is Linux only); use --can-interface formation_udp")
    quiet = _Quiet()
    pylog = logging.getLogger("can.interfaces.socketcan.socketcan")
    pylog.addFilter(quiet)
    try:
        return LinkSocketcanBus(channel=channel, **kw)
    except OSError as e:          # python-can lets the socket's OSError through (bind, socket)
        code = e.errno
        if code in (errno.EAFNOSUPPORT, errno.EPROTONOSUPPORT):
            raise UsageError(f"SocketCAN channel {channel}: this kernel has no SocketCAN "
                             "(no CAN_RAW sockets: modules can, can-raw); on one that has, "
                             + _setup_hint(channel)) from None
        if code in (errno.ENODEV, errno.ENXIO):
            raise UsageError(f"SocketCAN channel {channel}: no such network interface; "
                             + _setup_hint(channel)) from None
        raise UsageError(f"SocketCAN channel {channel}: cannot open it "
                         f"({e.strerror or e}); " + _setup_hint(channel)) from None
    finally:
        pylog.removeFilter(quiet)


def _fallback(channel: str, **kw) -> can.BusABC:
    from protocol.udp_bus import LoopbackUdpBus   # direct import: works without the entry point
    return LoopbackUdpBus(channel=channel, **kw)


def send_burst(bus, msgs, timeout: float | None = None) -> None:
    """Send ``msgs`` in order: one ``send_many`` call where the bus has one (the fallback
    packs the burst into one datagram; :class:`protocol.fault_bus.FaultBus` applies its
    faults frame by frame), else one ``send`` per frame (SocketCAN, python-can's others)."""
    many = getattr(bus, "send_many", None)
    if many is not None:
        many(msgs, timeout)
        return
    for msg in msgs:
        bus.send(msg) if timeout is None else bus.send(msg, timeout)
