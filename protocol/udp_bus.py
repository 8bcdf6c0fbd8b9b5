"""Loopback-only CAN emulation over UDP multicast, for kernels without SocketCAN.

``LoopbackUdpBus`` is a python-can bus (``can.BusABC``) that carries CAN frames between the
processes of one host with CAN semantics:

* every node on a channel sees every frame of that channel; arbitration id, extended flag,
  remote/error flags and DLC are preserved;
* a node does not receive its own frames unless ``receive_own_messages=True`` (a classic
  BPF socket filter drops its own looped-back datagrams in the kernel,
  :func:`own_filter_program`; where it cannot be attached they are parsed and skipped);
* a malformed datagram is counted (``bus.stats["malformed"]``) and skipped, it never raises
  out of ``recv``; a sequence number per sender lets the receiver count lost frames
  (``bus.stats["lost"]``), so an overload is never silent.  Measured with
  ``python -m benchmarks.protocol_bench`` on the 2-core dev machine: no loss up to ~90 000
  frames/s from one sender process to one receiver process, loss starts above ~110 000 frames/s
  (the Python receive loop is the limit; 4 MiB receive buffer); one robot at 100 Hz sends 530
  frames/s.  Round trip between two processes: p50 ~40 us.

Loopback only
-------------
Each channel name maps deterministically (CRC-32 of the name) to a group in the
administratively scoped block 239.255.0.0/16 and a port in 15000..29999 (:func:`channel_address`).
The socket is pinned to the loopback interface: ``IP_ADD_MEMBERSHIP`` and ``IP_MULTICAST_IF``
name interface ``lo`` (ifindex) and address 127.0.0.1, ``IP_MULTICAST_TTL`` is 0 (Linux then
delivers the datagram to local listeners only and never transmits it on any link) and
``IP_MULTICAST_LOOP`` is 1.  Multicast works on ``lo`` in our containers even though ``lo``
has no MULTICAST flag, because the interface is named explicitly; no host interface flags are
touched.  For a run across network namespaces (e.g. over a veth pair that a test created) pass
``ifname="veth0", local_address="10.x.y.z", ttl=1``; the defaults never leave the host.

Use from the command line (the package registers the ``can.interface`` entry point
``formation_udp``; install the project with ``pip install -e .`` first)::

    python -m can.logger -i formation_udp -c robot1          # watch robot 1's bus
    python -m can.logger -i formation_udp -c formation       # the shared bus
    python -m can.player -i formation_udp -c robot1 log.asc

Peers for tests and benchmarks: ``python -m protocol.udp_bus echo|sink|selftest --channel C``
(``echo`` answers every frame with id + 1, ``sink`` counts; both print ``ready <pid>`` once
joined and a JSON report when they get the stop frame, id 0x7FF data ``STOP``).

or from Python: ``can.Bus(interface="formation_udp", channel="robot1")`` /
``protocol.bus.open_bus("formation_udp", "robot1")``.

Datagram layout (little-endian): one or more frame records back to back, each: magic
``b"FCAN"``, version u8 (1), flags u8 (bit0 extended id, bit1 remote, bit2 error frame, bit3
FD, bit4 BRS, bit5 ESI), dlc u8, data length u8, channel hash u32, sender id u64, sequence u32
(one per frame), arbitration id u32, then the data bytes.  ``send`` puts one frame in a
datagram; ``send_many`` packs a burst (a robot's two torque commands, the plant's sensor burst
of one robot) into as few datagrams as fit in ``MAX_DATAGRAM`` bytes (below the 1500-byte
MTU of a veth link), in order: every receiver still sees each frame on its own, in the order
sent, as on a CAN bus, for one system call instead of one per frame.  A datagram with any
malformed record is counted once and skipped whole.  ``recv_raw`` / ``send_raw_many``: the
loops' path without ``can.Message`` (protocol.can_codec's raw frames), the same datagrams,
checks, order and stats as ``recv(0.0)`` / ``send_many``.
"""

from __future__ import annotations

import collections
import itertools
import os
import select
import socket
import struct
import time
import zlib

import can

from protocol.can_codec import message_of, raw_of

MAGIC = b"FCAN"
VERSION = 1
_HEADER = struct.Struct("<4sBBBBIQII")
HEADER_SIZE = _HEADER.size
_SENDER_AT = 12                  # the sender's offset in a record's header (<4sBBBBI, then Q)
_F_EXT, _F_RTR, _F_ERR, _F_FD, _F_BRS, _F_ESI = 1, 2, 4, 8, 16, 32
_FD_LENGTHS = {0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64}
_instance = itertools.count(1)
DEFAULT_RCVBUF = 4 << 20
SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)
MAX_DATAGRAM = 1400          # bytes of one send_many datagram (no IP fragmentation on veth)


def channel_address(channel: str) -> tuple[str, int]:
    """Deterministic (multicast group, UDP port) of a channel name."""
    h = zlib.crc32(channel.encode("utf-8"))
    group = f"239.255.{(h >> 8) & 0xFF}.{h & 0xFF}"
    port = 15000 + (h >> 16) % 15000
    return group, port


SO_ATTACH_FILTER = 26           # <asm-generic/socket.h>


def own_filter_program(sender: bytes) -> list[tuple[int, int, int, int]]:
    """A classic BPF socket filter that drops a datagram whose first record's sender is
    ``sender`` (8 bytes as on the wire) and passes everything else, a datagram too short
    to hold a header included (it stays ours to count as malformed).  A UDP socket's
    filter sees the packet from its UDP header: the payload starts at offset 8."""
    at = 8 + _SENDER_AT
    w1, w2 = int.from_bytes(sender[:4], "big"), int.from_bytes(sender[4:8], "big")
    ld_len, ld_abs, jge, jeq, ret = 0x80, 0x20, 0x35, 0x15, 0x06
    return [(ld_len, 0, 0, 0), (jge, 0, 5, 8 + HEADER_SIZE), (ld_abs, 0, 0, at),
            (jeq, 0, 3, w1), (ld_abs, 0, 0, at + 4), (jeq, 0, 1, w2), (ret, 0, 0, 0),
            (ret, 0, 0, 0xFFFFFFFF)]


def _drop_own_in_kernel(sock: socket.socket, sender: bytes) -> bool:
    """Attach :func:`own_filter_program` (Linux): our own looped-back datagrams (every
    robot tick's torque burst) are dropped in the kernel, not queued, read and skipped;
    False where the kernel refuses it (``_accept`` still skips them)."""
    import ctypes
    prog = own_filter_program(sender)
    code = ctypes.create_string_buffer(b"".join(struct.pack("HBBI", *i) for i in prog))
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_ATTACH_FILTER,
                        struct.pack("HP", len(prog), ctypes.addressof(code)))
    except OSError:
        return False
    return True


def channel_hash(channel: str) -> int:
    return zlib.crc32(channel.encode("utf-8"))


def pack_datagram(msg: can.Message, chan_hash: int, sender: int, seq: int) -> bytes:
    flags = ((_F_EXT if msg.is_extended_id else 0) | (_F_RTR if msg.is_remote_frame else 0)
             | (_F_ERR if msg.is_error_frame else 0) | (_F_FD if msg.is_fd else 0)
             | (_F_BRS if msg.bitrate_switch else 0) | (_F_ESI if msg.error_state_indicator else 0))
    data = b"" if msg.is_remote_frame else bytes(msg.data)
    return _HEADER.pack(MAGIC, VERSION, flags, msg.dlc, len(data), chan_hash & 0xFFFFFFFF,
                        sender, seq & 0xFFFFFFFF, msg.arbitration_id) + data


def _records(buf: bytes):
    """Split a datagram into records -> [(flags, dlc, chan_hash, sender, seq, arb, data), ...];
    raises ValueError if any record is malformed."""
    out = []
    off, end = 0, len(buf)
    if end < HEADER_SIZE:
        raise ValueError("short datagram")
    while off < end:
        if end - off < HEADER_SIZE:
            raise ValueError("short record")
        magic, ver, flags, dlc, n, chan, sender, seq, arb = _HEADER.unpack_from(buf, off)
        if magic != MAGIC or ver != VERSION:
            raise ValueError("bad magic/version")
        off += HEADER_SIZE
        if end - off < n:
            raise ValueError("length mismatch")
        if flags & ~0x3F:
            raise ValueError("unknown flags")
        ext, rtr, fd = flags & _F_EXT, flags & _F_RTR, flags & _F_FD
        if arb > (0x1FFFFFFF if ext else 0x7FF):
            raise ValueError("arbitration id out of range")
        if fd:
            if rtr or n not in _FD_LENGTHS or dlc != n:
                raise ValueError("bad FD frame")
        elif rtr:
            if n != 0 or dlc > 8:
                raise ValueError("bad remote frame")
        elif n > 8 or dlc != n:
            raise ValueError("bad DLC")
        out.append((flags, dlc, chan, sender, seq, arb, buf[off:off + n]))
        off += n
    return out


def _message(flags: int, dlc: int, arb: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=arb, is_extended_id=bool(flags & _F_EXT),
                       is_remote_frame=bool(flags & _F_RTR), is_error_frame=bool(flags & _F_ERR),
                       is_fd=bool(flags & _F_FD), bitrate_switch=bool(flags & _F_BRS),
                       error_state_indicator=bool(flags & _F_ESI), dlc=dlc, data=data, check=False)


def unpack_datagram(buf: bytes):
    """A one-frame datagram -> (chan_hash, sender, seq, can.Message); raises ValueError on a
    malformed datagram or one with more than one record (see :func:`unpack_records`)."""
    recs = _records(buf)
    if len(recs) != 1:
        raise ValueError("length mismatch")
    flags, dlc, chan, sender, seq, arb, data = recs[0]
    return chan, sender, seq, _message(flags, dlc, arb, data)


def unpack_records(buf: bytes):
    """Every frame of a datagram -> [(chan_hash, sender, seq, can.Message), ...]; ValueError."""
    return [(chan, sender, seq, _message(flags, dlc, arb, data))
            for flags, dlc, chan, sender, seq, arb, data in _records(buf)]


class LoopbackUdpBus(can.BusABC):
    """CAN bus emulated by UDP multicast pinned to the loopback interface (see module doc)."""

    def __init__(self, channel: str = "formation", can_filters=None, *,
                 receive_own_messages: bool = False, ifname: str = "lo",
                 local_address: str = "127.0.0.1", ttl: int = 0,
                 rcvbuf: int = DEFAULT_RCVBUF, **kwargs):
        if not isinstance(channel, str) or not channel:
            raise ValueError("LoopbackUdpBus needs a channel name")
        if not 0 <= int(ttl) <= 255:
            raise ValueError("ttl must be 0..255")
        self.channel = channel
        self.channel_info = f"formation_udp loopback channel {channel!r}"
        self.group, self.port = channel_address(channel)
        self.ifname, self.local_address, self.ttl = ifname, local_address, int(ttl)
        self.receive_own_messages = bool(receive_own_messages)
        self._chan = channel_hash(channel)
        self._sender = (os.getpid() << 24 | next(_instance)) & 0xFFFFFFFFFFFFFFFF
        self._sender_bytes = struct.pack("<Q", self._sender)
        self._seq = 0
        self._peers: dict[int, int] = {}
        self._rxq: collections.deque = collections.deque()   # frames of a multi-frame datagram
        self._rawq, self._buf = collections.deque(), bytearray(65535)   # recv_raw's
        self._view = memoryview(self._buf)
        self.stats = {"sent": 0, "received": 0, "malformed": 0, "foreign": 0, "lost": 0, "own": 0}

        ifindex = socket.if_nametoindex(ifname)
        addr = socket.inet_aton(local_address)
        mreqn = socket.inet_aton(self.group) + addr + struct.pack("@i", ifindex)
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
        try:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, rcvbuf)
            except OSError:
                s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
            s.bind((self.group, self.port))           # only this group's datagrams
            s.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreqn)
            # struct ip_mreqn {multiaddr (ignored), address, ifindex}: pins outgoing multicast
            s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF,
                         bytes(4) + addr + struct.pack("@i", ifindex))
            s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, self.ttl)
            s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
            s.setblocking(False)
            self.kernel_own_filter = (not self.receive_own_messages
                                      and _drop_own_in_kernel(s, self._sender_bytes))
        except BaseException:
            s.close()
            raise
        self._sock = s
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)

    # python-can -------------------------------------------------------------------------------
    def fileno(self) -> int:
        return self._sock.fileno()

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._seq = (self._seq + 1) & 0xFFFFFFFF
        self._sendto(pack_datagram(msg, self._chan, self._sender, self._seq), timeout)
        self.stats["sent"] += 1

    def send_many(self, msgs, timeout: float | None = None) -> None:
        """Send a burst of frames in order, packed into as few datagrams as fit (module doc)."""
        parts: list[bytes] = []
        size = 0
        for msg in msgs:
            self._seq = (self._seq + 1) & 0xFFFFFFFF
            rec = pack_datagram(msg, self._chan, self._sender, self._seq)
            if parts and size + len(rec) > MAX_DATAGRAM:
                self._sendto(b"".join(parts), timeout)
                parts, size = [], 0
            parts.append(rec)
            size += len(rec)
            self.stats["sent"] += 1
        if parts:
            self._sendto(b"".join(parts), timeout)

    def _sendto(self, dgram: bytes, timeout: float | None) -> None:
        try:
            self._sock.sendto(dgram, (self.group, self.port))
        except BlockingIOError:
            # kernel send buffer full: wait for room like a CAN controller with a full mailbox
            if not select.select([], [self._sock], [], timeout)[1]:
                raise can.CanOperationError("formation_udp: send timed out") from None
            self._sock.sendto(dgram, (self.group, self.port))

    def send_raw_many(self, frames, timeout: float | None = None) -> None:
        """:meth:`send_many` of raw data frames (can_id, dlc, data): the same datagrams."""
        # send_many's batching, inlined rather than shared through a generator: this is
        # the robots' and the plant's hot path, where the generator made every burst slower
        parts: list[bytes] = []
        size = 0
        pack, chan, sender = _HEADER.pack, self._chan & 0xFFFFFFFF, self._sender
        for can_id, dlc, data in frames:
            self._seq = seq = (self._seq + 1) & 0xFFFFFFFF
            flags = (can_id >> 31) | (can_id >> 29 & _F_RTR) | (can_id >> 27 & _F_ERR)
            if flags & _F_RTR:
                data = b""
            rec = pack(MAGIC, VERSION, flags, dlc, len(data), chan, sender, seq,
                       can_id & (0x1FFFFFFF if flags & _F_EXT else 0x7FF)) + data
            if parts and size + len(rec) > MAX_DATAGRAM:
                self._sendto(b"".join(parts), timeout)
                parts, size = [], 0
            parts.append(rec)
            size += len(rec)
            self.stats["sent"] += 1
        if parts:
            self._sendto(b"".join(parts), timeout)

    def recv_raw(self):
        """The next frame as (can_id, dlc, data), None if none waits (never blocks)."""
        if self._rawq:
            return self._rawq.popleft()
        if self._rxq or self._filters:          # recv's queue / python-can's own filtering
            msg = self.recv(0.0)
            return None if msg is None else raw_of(msg)
        while True:
            try:
                n = self._sock.recv_into(self._buf)
            except BlockingIOError:
                return None
            if self._accept(bytes(self._view[:n]), None):
                return self._rawq.popleft()

    def _accept(self, buf: bytes, now: float | None) -> bool:
        """A datagram's frames for us onto the raw queue (``now`` None) or recv's; stats."""
        try:
            recs = _records(buf)
        except (ValueError, struct.error):
            self.stats["malformed"] += 1
            return False
        q = self._rawq if now is None else self._rxq
        for flags, dlc, chan, sender, seq, arb, data in recs:
            if chan != self._chan:
                self.stats["foreign"] += 1
                continue
            own = sender == self._sender
            if own and not self.receive_own_messages:
                continue                 # (no frame built for our own frames)
            if own:
                self.stats["own"] += 1
            else:
                last = self._peers.get(sender)
                if last is not None:
                    gap = (seq - last - 1) & 0xFFFFFFFF
                    if gap < 0x80000000:
                        self.stats["lost"] += gap
                self._peers[sender] = seq
                self.stats["received"] += 1
            if now is None:           # the flags' bits 0..2 are can_id's EFF, RTR, ERR (31..29)
                q.append((arb | (flags & 1) << 31 | (flags & 2) << 29 | (flags & 4) << 27, dlc, data))
                continue
            msg = _message(flags, dlc, arb, data)
            if own:
                msg.is_rx = False
            msg.timestamp = now
            msg.channel = self.channel
            q.append(msg)
        return bool(q)

    def _recv_internal(self, timeout: float | None):
        if self._rxq:
            return self._rxq.popleft(), False
        if self._rawq:                   # left by recv_raw
            msg = message_of(*self._rawq.popleft())
            msg.timestamp, msg.channel = time.time(), self.channel
            return msg, False
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            try:
                buf = self._sock.recv(65535)
            except BlockingIOError:
                wait = None
                if deadline is not None:
                    wait = deadline - time.monotonic()
                    if wait <= 0:
                        return None, False
                if not select.select([self._sock], [], [], wait)[0]:
                    return None, False
                continue
            if self._accept(buf, time.time()):
                return self._rxq.popleft(), False

    def shutdown(self) -> None:
        if not self._is_shutdown:
            try:
                self._sock.close()
            finally:
                super().shutdown()

    @staticmethod
    def _detect_available_configs():
        return [{"interface": "formation_udp", "channel": "formation"}]


# --- command-line peers (tests, benchmark, debugging) ------------------------------------------
STOP_ID = 0x7FF
STOP_DATA = b"STOP"


def stop_frame() -> can.Message:
    """The frame that ends ``echo`` / ``sink`` peers."""
    return can.Message(arbitration_id=STOP_ID, data=STOP_DATA, is_extended_id=False)


def _is_stop(msg: can.Message) -> bool:
    return msg.arbitration_id == STOP_ID and not msg.is_extended_id and bytes(msg.data) == STOP_DATA


def _peer(mode: str, channel: str, offset: int, **kw) -> int:
    import json
    import sys
    bus = LoopbackUdpBus(channel=channel, **kw)
    try:
        print(f"ready {os.getpid()}", flush=True)
        n = 0
        while True:
            msg = bus.recv(timeout=30.0)
            if msg is None:
                print("timeout", file=sys.stderr, flush=True)
                return 2
            if _is_stop(msg):
                break
            n += 1
            if mode == "echo":
                mask = 0x1FFFFFFF if msg.is_extended_id else 0x7FF
                bus.send(can.Message(arbitration_id=(msg.arbitration_id + offset) & mask,
                                     is_extended_id=msg.is_extended_id, dlc=msg.dlc,
                                     is_remote_frame=msg.is_remote_frame, data=msg.data))
        print(json.dumps({"frames": n, **bus.stats}), flush=True)
        return 0
    finally:
        bus.shutdown()


def _interfaces() -> list[str]:
    """Network interfaces of this process's network namespace (/proc/net/dev is per netns)."""
    with open("/proc/net/dev") as f:
        return sorted(line.split(":")[0].strip() for line in f.readlines()[2:])


def _selftest(channel: str, frames: int) -> int:
    """Exchange ``frames`` frames with an echo peer process; print a JSON report (used to run
    the bus inside a private network namespace)."""
    import json
    import subprocess
    import sys
    bus = LoopbackUdpBus(channel=channel)
    child = subprocess.Popen([sys.executable, "-m", "protocol.udp_bus", "echo", "--channel", channel],
                             stdout=subprocess.PIPE, text=True)
    try:
        ready = child.stdout.readline()
        ok = ready.startswith("ready")
        echoed = 0
        for i in range(frames if ok else 0):
            bus.send(can.Message(arbitration_id=0x100 + (i % 0x100), data=i.to_bytes(4, "little"),
                                 is_extended_id=False))
            reply = bus.recv(timeout=2.0)
            if reply is not None and reply.arbitration_id == 0x101 + (i % 0x100) \
                    and bytes(reply.data) == i.to_bytes(4, "little"):
                echoed += 1
        with open("/proc/net/igmp") as f:
            igmp = f.read()
        bus.send(stop_frame())
        child.wait(timeout=10)
        print(json.dumps({"ready": ok, "echoed": echoed, "frames": frames,
                          "interfaces": _interfaces(), "igmp": igmp,
                          "group": bus.group}), flush=True)
        return 0 if echoed == frames else 1
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
        bus.shutdown()


def main(argv=None) -> int:
    import argparse
    p = argparse.ArgumentParser(prog="python -m protocol.udp_bus",
                                description="formation_udp peers: echo (id + offset), sink (count), selftest")
    p.add_argument("mode", choices=["echo", "sink", "selftest"])
    p.add_argument("--channel", default="formation")
    p.add_argument("--offset", type=int, default=1)
    p.add_argument("--frames", type=int, default=100)
    p.add_argument("--ifname", default="lo")
    p.add_argument("--local-address", default="127.0.0.1")
    p.add_argument("--ttl", type=int, default=0)
    a = p.parse_args(argv)
    if a.mode == "selftest":
        return _selftest(a.channel, a.frames)
    return _peer(a.mode, a.channel, a.offset, ifname=a.ifname, local_address=a.local_address, ttl=a.ttl)


if __name__ == "__main__":
    raise SystemExit(main())
