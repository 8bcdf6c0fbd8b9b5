"""The raw CAN path (issue 14, lean tick): frames as (can_id, dlc, data) without can.Message,
on the fallback bus, on SocketCAN (a fake socket carrying struct can_frame bytes: this host
has no AF_CAN) and through the FaultBus; each held equal to the python-can path it replaces,
on random frames (ids, flags, DLCs, payloads), so a misparse fails here."""
import errno
import math
import os
import random
import select
import socket
import struct
import time

import can
import pytest
from can.interfaces.socketcan import socketcan as pcsc

from protocol import can_codec as cc
from protocol.bus import LinkSocketcanBus, parse_can_frame, raw_receiver, send_raw
from protocol.can_frames import SensorFrames, TorqueFrames
from protocol.can_layout import LAYOUTS, crc8_data_id
from protocol.e2e import E2EReceiver, crc8_p01
from protocol.errors import ProtocolError
from protocol.fault_bus import FaultBus
from protocol import udp_bus
from protocol.udp_bus import LoopbackUdpBus

EFF, RTR, ERR = cc.CAN_EFF_FLAG, cc.CAN_RTR_FLAG, cc.CAN_ERR_FLAG
KNOWN = [n << 5 | c for n in (0, 4, 5, 55) for c in (1, 2, 7, 9, 11, 14, 24, 3)] + \
        [0x700 | r for r in (0, 1, 2, 27, 28, 31)] + [0x720 | r for r in (1, 3, 27, 30)]


def random_message(rng: random.Random) -> can.Message:
    """A frame as a python-can bus hands it over: mostly our ids with their DLC, some with
    another DLC, extended / remote / error flags, random and valid payloads."""
    ext = rng.random() < 0.1
    rtr = rng.random() < 0.08
    err = rng.random() < 0.08
    arb = rng.getrandbits(29) if ext else (rng.choice(KNOWN) if rng.random() < 0.85 else rng.getrandbits(11))
    lay = cc._ODRIVE_LAYOUT.get(arb & 0x1F) if arb >> 5 <= cc.MAX_AXIS_NODE else cc._OURS_LAYOUT.get(arb >> 5)
    n = lay.length if lay is not None and rng.random() < 0.85 else rng.randrange(9)
    data = bytes(rng.getrandbits(8) for _ in range(n))
    if lay is not None and lay.e2e and n == lay.length and rng.random() < 0.6:   # a good CRC
        i = lay.crc_byte
        data = data[:i] + bytes((crc8_p01(arb & 0x7FF, data[:i] + data[i + 1:]),)) + data[i + 1:]
    if rtr:
        return can.Message(arbitration_id=arb, is_extended_id=ext, is_remote_frame=True,
                           is_error_frame=err, dlc=n)
    return can.Message(arbitration_id=arb, is_extended_id=ext, is_error_frame=err, data=data, dlc=n)


def outcome(fn, *args):
    try:
        return ("ok", fn(*args))
    except ProtocolError as e:
        return ("error", e.kind, str(e))


def test_raw_of_and_message_of_round_trip_the_flags():
    rng = random.Random(1)
    for _ in range(2000):
        m = random_message(rng)
        can_id, dlc, data = cc.raw_of(m)
        assert cc.raw_id(can_id) == m.arbitration_id
        assert bool(can_id & EFF) == m.is_extended_id and bool(can_id & RTR) == m.is_remote_frame
        assert bool(can_id & ERR) == m.is_error_frame and dlc == m.dlc and data == bytes(m.data)
        back = cc.message_of(can_id, dlc, data)
        assert cc.raw_of(back) == (can_id, dlc, data)
        assert back.equals(m, timestamp_delta=None)


def test_decode_raw_equals_decode_on_random_frames():
    rng = random.Random(2)
    kinds = set()
    for _ in range(20000):
        m = random_message(rng)
        want = outcome(cc.decode, m)
        got = outcome(cc.decode_raw, *cc.raw_of(m))
        assert got == want, m
        if want[0] == "ok":
            assert [type(v) for v in got[1][2].values()] == [type(v) for v in want[1][2].values()]
        kinds.add(want[0] if want[0] == "ok" else want[1])
    assert kinds >= {"ok", "unknown_id", "remote_frame", "wrong_dlc", "wrong_crc", "out_of_range"}


def test_raw_decoders_decode_as_decode_raw_does():
    """The receivers' table (every plain frame of two axes): each entry's decode of a
    payload of its length is decode_raw's result, error kind and text included; E2E frames
    are not in it."""
    rng = random.Random(4)
    ids = [node << 5 | cmd for node in (5, 6) for cmd in range(0x20)]
    ids = [i for i in ids if outcome(cc.decode_raw, i, 0, b"")[1:2] != ("unknown_id",)]
    table = cc.raw_decoders(ids)
    assert {cc.CMD_GET_ENCODER_ESTIMATES, cc.CMD_HEARTBEAT} <= {i & 0x1F for i in table}
    assert all(not cc._ODRIVE_LAYOUT[i & 0x1F].e2e for i in table)
    kinds = set()
    for _ in range(5000):
        can_id = rng.choice(sorted(table))
        name, ident, n, decode = table[can_id]
        data = bytes(rng.getrandbits(8) for _ in range(n))
        want = outcome(cc.decode_raw, can_id, n, data)
        got = outcome(lambda: (name, ident, decode(data)))
        assert got == want, (hex(can_id), data)
        kinds.add(want[0] if want[0] == "ok" else want[1])
    assert "ok" in kinds


def test_decode_e2e_raw_equals_decode_e2e_and_moves_the_receiver_alike():
    rng = random.Random(3)
    a, b = E2EReceiver(timeout=0.1, max_delta=10), E2EReceiver(timeout=0.1, max_delta=10)
    statuses = set()
    for i in range(20000):
        m = random_message(rng)
        m.arbitration_id = 0x702 if not m.is_extended_id and rng.random() < 0.7 else m.arbitration_id
        want = outcome(cc.decode_e2e, m, a, i * 0.01)
        got = outcome(cc.decode_e2e_raw, *cc.raw_of(m), b, i * 0.01)
        assert got == want and a == b, m
        if want[0] == "ok":
            statuses.add(want[1][0])
    assert len(statuses) >= 3


def test_compiled_decoders_equal_the_layouts_and_the_range_rule():
    rng = random.Random(4)
    for name, lay in LAYOUTS.items():
        for _ in range(3000):
            data = bytes(rng.getrandbits(8) for _ in range(lay.length))
            want = outcome(lambda d: cc._check_range(lay, lay.decode(d)), data)
            got = outcome(lay.decode_checked, data)
            assert got == want, (name, data.hex())
            if want[0] == "ok":
                assert [type(v) for v in got[1].values()] == [type(v) for v in want[1].values()]
    # the reference decoder itself, for the frames a robot receives
    for name in (cc.NAME_POSE, cc.NAME_ENCODER_ESTIMATES, cc.NAME_HEARTBEAT):
        lay = LAYOUTS[name]
        for _ in range(500):
            data = bytes(rng.getrandbits(8) for _ in range(lay.length))
            ref = cc.reference_decode(name, data)
            got = outcome(lay.decode_checked, data)
            if got[0] == "ok":
                assert got[1] == {k.lower(): v for k, v in ref.items() if k != "Reserved"}


def test_table_crc_equals_crc8_p01():
    rng = random.Random(5)
    for _ in range(5000):
        arb, n = rng.randrange(0x800), rng.randrange(1, 9)
        data = bytes(rng.getrandbits(8) for _ in range(n))
        skip = rng.randrange(n)
        assert crc8_data_id(arb, data, skip) == crc8_p01(arb, data[:skip] + data[skip + 1:])


def test_torque_frames_are_set_input_torque_byte_for_byte():
    rng = random.Random(6)
    tf = TorqueFrames(5, 4)
    values = [0.0, -0.0, 1.5, -3.25, 3.4028234663852886e38, -3.4028234663852886e38, 1e-45, 5e-324,
              float("nan"), float("inf"), -float("inf"), 3.5e38, 1, True]
    values += [rng.uniform(-10, 10) for _ in range(500)] + [rng.uniform(-1, 1) * 10 ** rng.randrange(-40, 40) for _ in range(500)]
    for v in values:
        want = outcome(lambda: [cc.raw_of(cc.set_input_torque(n, v)) for n in (5, 4)])
        got = outcome(lambda: tf.frames(v, v))
        assert got == want, v
    with pytest.raises(ProtocolError):
        TorqueFrames(56, 4)


def test_sensor_frames_are_encoder_estimates_and_pose_byte_for_byte():
    """The plant's raw sensor burst against can_codec's encoders, on edge and random values
    (non-finite, float32 overflow, positions at and beyond the Pose frame's range, every
    counter, angles round +-pi): the same bytes, or the same ProtocolError kind."""
    rng = random.Random(7)
    sf = SensorFrames(3, (6, 7))
    edge = [0.0, -0.0, 1.5, 3.4028234663852886e38, 3.5e38, float("nan"), float("inf"), 1e-45,
            262.143, 262.1435, -262.144, -262.1445, 300.0, math.pi, -math.pi, 3.1416, 1]
    for _ in range(3000):
        a, b, c, d = (rng.choice(edge) if rng.random() < 0.2 else rng.uniform(-400, 400)
                      for _ in range(4))
        x, y, th = (rng.choice(edge) if rng.random() < 0.2 else rng.uniform(-300, 300)
                    for _ in range(3))
        k = rng.randrange(15)
        want = outcome(lambda: [cc.raw_of(cc.encoder_estimates(6, a, b)),
                                cc.raw_of(cc.encoder_estimates(7, c, d))])
        assert outcome(lambda: sf.encoders(((6, a, b), (7, c, d)))) == want, (a, b, c, d)
        want = outcome(lambda: cc.raw_of(cc.pose(3, x, y, th, k)))
        assert outcome(lambda: sf.fix(x, y, th, k)) == want, (x, y, th, k)
    for bad in ((0, (6, 7)), (3, (6, 56))):
        with pytest.raises(ProtocolError):
            SensorFrames(*bad)


# --- the fallback bus --------------------------------------------------------------------
@pytest.fixture
def udp(request):
    opened = []
    ch = f"t{os.getpid()}-raw-{request.node.name[-30:]}"

    def make(**kw):
        b = LoopbackUdpBus(channel=ch, **kw)
        opened.append(b)
        return b
    yield make
    for b in opened:
        b.shutdown()


def _wire_frames(rng, n):
    out = []
    for _ in range(n):
        m = random_message(rng)
        if rng.random() < 0.05:                        # CAN FD: the flags ride along, not in raw
            m = can.Message(arbitration_id=m.arbitration_id & 0x7FF, is_extended_id=False, is_fd=True,
                            bitrate_switch=True, data=bytes(rng.choice((12, 16, 64))))
        out.append(m)
    return out


def _drain_raw(bus, want, timeout=2.0):
    got, end = [], time.monotonic() + timeout
    while len(got) < want and time.monotonic() < end:
        f = bus.recv_raw()
        if f is None:
            time.sleep(0.001)
        else:
            got.append(f)
    return got


def test_udp_recv_raw_equals_recv_with_the_same_stats(udp):
    rng = random.Random(7)
    a, b, tx = udp(), udp(), udp()
    frames = _wire_frames(rng, 300)
    for i in range(0, 300, 5):
        tx.send(frames[i])
        tx.send_many(frames[i + 1:i + 5])
    junk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    junk.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
    junk.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
    try:
        junk.sendto(b"FCAN\x01garbage", (a.group, a.port))
    finally:
        junk.close()
    tx.send(frames[0])
    got = _drain_raw(a, 301)
    want = [cc.raw_of(b.recv(2.0)) for _ in range(301)]
    assert got == want == [cc.raw_of(m) for m in frames + frames[:1]]
    assert a.recv_raw() is None and a.stats == b.stats and a.stats["malformed"] == 1


def test_udp_recv_raw_and_recv_interleaved_keep_the_order(udp):
    rx, tx = udp(), udp()
    frames = [cc.encoder_estimates(4, float(i), 0.0) for i in range(12)]
    tx.send_many(frames[:6])
    tx.send_many(frames[6:])
    time.sleep(0.05)
    got = [rx.recv_raw(), cc.raw_of(rx.recv(1.0)), rx.recv_raw()]
    got += [cc.raw_of(rx.recv(1.0)) if i % 2 else rx.recv_raw() for i in range(9)]
    assert got == [cc.raw_of(m) for m in frames]


def test_udp_send_raw_many_sends_send_many_s_datagrams(udp, monkeypatch):
    rng = random.Random(8)
    a, b = udp(), udp()
    b._sender = a._sender
    sent = {id(a): [], id(b): []}
    for bus in (a, b):
        monkeypatch.setattr(bus, "_sendto", lambda d, t, k=id(bus): sent[k].append(d))
    for _ in range(50):
        burst = [m for m in _wire_frames(rng, rng.randrange(1, 60)) if not m.is_fd]
        a.send_many(burst)
        b.send_raw_many([cc.raw_of(m) for m in burst])
    assert sent[id(a)] == sent[id(b)] and len(sent[id(a)]) > 50 and a.stats == b.stats


# --- SocketCAN, over a fake socket ----------------------------------------------------------
def can_frame(rng) -> bytes:
    """A struct can_frame (16 bytes) as the kernel fills it, with random flags and len8_dlc."""
    can_id = rng.getrandbits(29) | rng.choice((0, EFF)) if rng.random() < 0.2 else rng.choice(KNOWN)
    can_id |= (RTR if rng.random() < 0.1 else 0) | (ERR if rng.random() < 0.1 else 0)
    n = rng.randrange(9)
    len8 = rng.randrange(9, 16) if n == 8 and rng.random() < 0.2 else 0
    return struct.pack("=IBB1xB8s", can_id, n, 0, len8, bytes(rng.getrandbits(8) for _ in range(8)))


class FakeCanSocket:
    """recv_into from a socketpair carrying can_frame bytes; recvmsg as python-can reads an
    AF_CAN socket (the frame and its SO_TIMESTAMPNS)."""

    def __init__(self):
        self.mine, self.peer = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.mine.setblocking(False)
        self.error = None

    def recv_into(self, buf, n, flags=0):
        if self.error is not None:
            raise OSError(self.error, os.strerror(self.error))
        return self.mine.recv_into(buf, n, flags)

    def recvmsg(self, n, anc):
        frame = self.mine.recv(n)
        ts = struct.pack("@ll", 1, 5)
        return frame, [(socket.SOL_SOCKET, pcsc.constants.SO_TIMESTAMPNS, ts)], 0, ("vcan0",)

    def fileno(self):
        return self.mine.fileno()

    def close(self):
        self.mine.close()
        self.peer.close()


def fake_socketcan():
    bus = LinkSocketcanBus.__new__(LinkSocketcanBus)
    bus.socket, bus.channel, bus._filters, bus._is_filtered = FakeCanSocket(), "vcan0", None, True
    bus._down_at, bus.link_down = None, 0
    return bus


def test_parse_can_frame_equals_python_can_capture():
    rng = random.Random(9)
    sock = FakeCanSocket()
    try:
        for _ in range(3000):
            frame = can_frame(rng)
            sock.peer.send(frame)
            msg = pcsc.capture_message(sock)
            assert parse_can_frame(frame) == cc.raw_of(msg), frame.hex()
    finally:
        sock.close()


def test_socketcan_recv_raw_reads_can_frames_and_rides_over_link_down(caplog):
    rng = random.Random(10)
    bus = fake_socketcan()
    try:
        frames = [can_frame(rng) for _ in range(200)]
        for f in frames:
            bus.socket.peer.send(f)
        got = [bus.recv_raw() for _ in frames]
        assert got == [parse_can_frame(f) for f in frames] and bus.recv_raw() is None
        assert raw_receiver(bus) == bus.recv_raw
        bus.socket.error = errno.ENETDOWN              # reported once, as the kernel does
        assert bus.recv_raw() is None and bus.link_down == 1
        assert bus._down_at is not None and "link down" in caplog.text
        bus.socket.error = None                        # while down: python-can's own path
        bus.socket.peer.send(frames[0])
        assert bus.recv_raw() == parse_can_frame(frames[0])
        bus._down_at, bus.socket.error = None, errno.EBADF
        with pytest.raises(can.CanOperationError):
            bus.recv_raw()
    finally:
        bus.socket.close()


# --- the fault bus -------------------------------------------------------------------------
class ListBus:
    def __init__(self, frames=()):
        self.rx, self.tx = list(frames), []

    def recv(self, timeout=None):
        return self.rx.pop(0) if self.rx else None

    def send(self, msg, timeout=None):
        self.tx.append(msg)


FAULTS = [{"kind": "drop", "start": 1.0, "duration": 1.0, "probability": 0.3, "direction": "both"},
          {"kind": "corrupt", "start": 1.5, "duration": 2.0, "probability": 0.5, "direction": "both"},
          {"kind": "duplicate", "start": 2.5, "duration": 1.0, "probability": 0.4, "direction": "rx"},
          {"kind": "delay", "start": 3.0, "duration": 1.0, "probability": 0.5, "delay": 0.03,
           "direction": "both"},
          {"kind": "silent", "start": 4.2, "duration": 0.3, "probability": 1.0, "direction": "rx"}]


def test_fault_bus_raw_path_equals_the_message_path():
    rng = random.Random(11)
    frames = [cc.pose(2, rng.uniform(-5, 5), 1.0, 0.1, i % 15) if i % 3 == 0 else
              cc.encoder_estimates(4, rng.uniform(-5, 5), 0.5) for i in range(600)]
    t = [0.0]
    a = FaultBus(ListBus(frames), FAULTS, seed=3, time_fn=lambda: t[0])
    b = FaultBus(ListBus(frames), FAULTS, seed=3, time_fn=lambda: t[0])
    got, want = [], []
    for k in range(600):
        t[0] = k * 0.01
        for _ in range(rng.randrange(3)):
            got.append(a.recv_raw())
            m = b.recv(0.0)
            want.append(None if m is None else cc.raw_of(m))
        burst = [cc.set_input_torque(5, 0.1 * k), cc.set_input_torque(4, -0.1 * k)]
        a.send_raw_many([cc.raw_of(m) for m in burst])
        b.send_many(burst)
    assert got == want and a.counts == b.counts
    assert [cc.raw_of(m) for m in a.bus.tx] == [cc.raw_of(m) for m in b.bus.tx]
    assert {"rx_drop", "rx_corrupt", "rx_duplicate", "rx_delay", "rx_silent", "tx_drop",
            "tx_delay"} <= set(a.counts)
    send_raw(a, [(0x123, 1, b"\x01")])                 # no fault at t = 6: straight through
    assert cc.raw_of(a.bus.tx[-1]) == (0x123, 1, b"\x01")


class SendSocket(FakeCanSocket):
    """send records what python-can or the raw path writes; ``error`` fails it."""

    def __init__(self):
        super().__init__()
        self.sent = []

    def send(self, data):
        if self.error is not None:
            raise OSError(self.error, os.strerror(self.error))
        self.sent.append(bytes(data))
        return len(data)


def test_socketcan_send_raw_many_writes_python_can_s_bytes():
    """What the robots' torque bursts and the plant's sensor bursts write on SocketCAN: the
    same struct can_frame bytes as python-can's send of the same frame as a can.Message
    (random ids, flags, DLCs, payloads; a remote frame takes python-can's own path)."""
    rng = random.Random(11)
    raw_bus, msg_bus = fake_socketcan(), fake_socketcan()
    raw_bus.socket, msg_bus.socket = SendSocket(), SendSocket()
    try:
        frames = [cc.raw_of(random_message(rng)) for _ in range(3000)]
        for i in range(0, len(frames), 3):
            raw_bus.send_raw_many(frames[i:i + 3])
            for f in frames[i:i + 3]:
                pcsc.SocketcanBus.send(msg_bus, cc.message_of(*f))
        assert raw_bus.socket.sent == msg_bus.socket.sent
        assert len(raw_bus.socket.sent) == len(frames)
        send_raw(raw_bus, [(0x02E, 4, bytes(4))])                  # protocol.bus.send_raw's way
        assert raw_bus.socket.sent[-1] == pcsc.build_can_frame(cc.message_of(0x02E, 4, bytes(4)))
        raw_bus.socket.error = errno.ENETDOWN                      # the link down: as python-can
        with pytest.raises(can.CanOperationError) as e:
            raw_bus.send_raw_many([(0x02E, 4, bytes(4))])
        assert e.value.error_code == errno.ENETDOWN
    finally:
        raw_bus.socket.close()
        msg_bus.socket.close()


def test_udp_recv_raw_never_returns_its_own_bursts_and_still_counts_what_is_malformed(udp):
    """Our own looped-back burst is not returned; a short datagram after it (too short for
    the kernel filter to read a sender) still reaches us and is counted malformed."""
    a, b = udp(), udp()
    mine = [cc.encoder_estimates(4, float(i), 0.0) for i in range(3)]
    theirs = [cc.encoder_estimates(5, float(i), 1.0) for i in range(3)]
    a.send_raw_many([cc.raw_of(m) for m in mine])
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    raw.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
    raw.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
    raw.sendto(b"FCAN\x01", (a.group, a.port))
    raw.close()
    b.send_raw_many([cc.raw_of(m) for m in theirs])
    got = []
    while len(got) < 3 and select.select([a], [], [], 5.0)[0]:
        while (f := a.recv_raw()) is not None:
            got.append(f)
    assert got == [cc.raw_of(m) for m in theirs]
    assert a.stats["malformed"] == 1 and a.stats["own"] == 0 and a.stats["received"] == 3


def test_udp_own_bursts_are_dropped_in_the_kernel(udp):
    """With the socket filter our own looped-back burst never reaches our socket: the
    first datagram waiting after ours and a peer's is the peer's (loopback keeps the
    order), and a peer's is never dropped, whatever its sender's low bytes."""
    a, b = udp(), udp()
    assert a.kernel_own_filter and b.kernel_own_filter
    mine = [cc.raw_of(cc.encoder_estimates(4, 1.0, 0.0))]
    theirs = [cc.raw_of(cc.encoder_estimates(5, 2.0, 0.0))]
    for _ in range(3):
        a.send_raw_many(mine)
        b.send_raw_many(theirs)
    got = []
    while len(got) < 3 and select.select([a], [], [], 5.0)[0]:
        got.append(a._sock.recv(65535))
    assert [udp_bus._records(d)[0][3] for d in got] == [b._sender] * 3
