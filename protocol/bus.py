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
"""

from __future__ import annotations

import logging
import os
import socket

import can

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
            return can.Bus(interface="socketcan", channel=sc_channel, **kw)
        log.info("CAN bus: %s loopback fallback on channel %r (no SocketCAN interface %r)",
                 FALLBACK_INTERFACE, fb_channel, sc_channel)
        return _fallback(fb_channel, **kw)
    if channel is None:
        channel = channel_name(robot_id, kind=interface, shared=shared)
    if interface == FALLBACK_INTERFACE:
        log.info("CAN bus: %s loopback fallback on channel %r", FALLBACK_INTERFACE, channel)
        return _fallback(channel, **kw)
    log.info("CAN bus: %s on %s", interface, channel)
    return can.Bus(interface=interface, channel=channel, **kw)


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
