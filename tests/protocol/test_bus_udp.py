"""Loopback UDP fallback bus, in one process: CAN semantics, malformed datagrams, loopback pinning."""

import logging
import os
import socket
import struct

import can
import pytest

from protocol import udp_bus
from protocol.bus import channel_name, open_bus, socketcan_available
from protocol.udp_bus import LoopbackUdpBus, channel_address, pack_datagram, unpack_datagram


@pytest.fixture
def buses(request):
    opened = []

    def make(channel, **kw):
        b = LoopbackUdpBus(channel=channel, **kw)
        opened.append(b)
        return b

    yield make
    for b in opened:
        b.shutdown()


def _chan(request_name: str) -> str:
    """A channel private to this test and this process (concurrent test runs do not mix)."""
    return f"t{os.getpid()}-{request_name[-40:]}"


FRAMES = [
    can.Message(arbitration_id=0x06E, data=bytes.fromhex("0000c03f"), is_extended_id=False),
    can.Message(arbitration_id=0x002, data=b"", is_extended_id=False),
    can.Message(arbitration_id=0x7FF, data=bytes(range(8)), is_extended_id=False),
    can.Message(arbitration_id=0x1ABCDEF0, data=b"\x01\x02\x03", is_extended_id=True),
    can.Message(arbitration_id=0x069, is_remote_frame=True, dlc=8, is_extended_id=False),
    can.Message(arbitration_id=0x123, data=bytes(range(12)), is_fd=True, bitrate_switch=True,
                is_extended_id=False),
]


def test_every_node_sees_every_frame_ids_and_dlc_preserved(buses, request):
    ch = _chan(request.node.name)
    a, b, c_ = buses(ch), buses(ch), buses(ch)
    for f in FRAMES:
        a.send(f)
        for rx in (b, c_):
            m = rx.recv(timeout=2.0)
            assert m is not None
            assert (m.arbitration_id, m.is_extended_id, m.is_remote_frame, m.dlc, bytes(m.data), m.is_fd) == \
                (f.arbitration_id, f.is_extended_id, f.is_remote_frame, f.dlc, bytes(f.data), f.is_fd)
            assert m.channel == ch and m.is_rx
    assert a.recv(timeout=0.05) is None          # not its own frames
    assert b.stats["received"] == len(FRAMES) and b.stats["lost"] == 0


def test_receive_own_messages_on_request(buses, request):
    ch = _chan(request.node.name)
    a = buses(ch, receive_own_messages=True)
    b = buses(ch)
    a.send(FRAMES[0])
    own = a.recv(timeout=2.0)
    assert own is not None and own.arbitration_id == 0x06E and not own.is_rx
    assert b.recv(timeout=2.0).arbitration_id == 0x06E


def test_channels_are_isolated_and_deterministic(buses, request):
    assert channel_address("robot1") == channel_address("robot1")
    assert channel_address("robot1") != channel_address("robot2")
    g, p = channel_address("robot1")
    assert g.startswith("239.255.") and 15000 <= p < 30000
    a, b = buses(_chan(request.node.name) + "a"), buses(_chan(request.node.name) + "b")
    a.send(FRAMES[0])
    assert b.recv(timeout=0.1) is None


@pytest.mark.parametrize("junk", [b"", b"garbage", b"FCAN" + bytes(40),
                                  pack_datagram(FRAMES[0], 0, 1, 1)[:-1],
                                  pack_datagram(FRAMES[0], 0, 1, 1) + b"x"])
def test_malformed_datagram_counted_and_skipped(buses, request, junk):
    ch = _chan(request.node.name)
    rx = buses(ch)
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    raw.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
    raw.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
    try:
        raw.sendto(junk, (rx.group, rx.port))
        tx = buses(ch)
        tx.send(FRAMES[2])
        m = rx.recv(timeout=2.0)                 # the reader survived and got the next frame
        assert m is not None and m.arbitration_id == 0x7FF
        assert rx.stats["malformed"] == 1
    finally:
        raw.close()


def test_unpack_rejects_inconsistent_frames():
    good = pack_datagram(FRAMES[0], 7, 1, 1)
    assert unpack_datagram(good)[3].arbitration_id == 0x06E
    bad_id = bytearray(good)
    struct.pack_into("<I", bad_id, udp_bus.HEADER_SIZE - 4, 0x800)   # 12-bit id, standard frame
    with pytest.raises(ValueError):
        unpack_datagram(bytes(bad_id))
    bad_dlc = bytearray(good)
    bad_dlc[6] = 9
    with pytest.raises(ValueError):
        unpack_datagram(bytes(bad_dlc))


def test_lost_frames_counted_from_sequence_gaps(buses, request):
    ch = _chan(request.node.name)
    rx, tx = buses(ch), buses(ch)
    tx.send(FRAMES[0])
    tx._seq += 3                                  # pretend three datagrams vanished
    tx.send(FRAMES[0])
    assert rx.recv(2.0) and rx.recv(2.0)
    assert rx.stats["lost"] == 3


def test_socket_pinned_to_loopback(buses, request):
    b = buses(_chan(request.node.name))
    s = b._sock
    assert socket.inet_ntoa(s.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, 4)) == "127.0.0.1"
    assert s.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL) == 0
    assert s.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP) == 1
    assert s.getsockname() == (b.group, b.port)          # bound to the group, not 0.0.0.0
    # the group is joined on lo and on no other interface (/proc/net/igmp is per netns)
    group_hex = "%08X" % struct.unpack("<I", socket.inet_aton(b.group))[0]
    joined, dev = [], None
    with open("/proc/net/igmp") as f:
        for line in f.readlines()[1:]:
            if not line.startswith("\t"):
                dev = line.split()[1]
            elif line.split()[0] == group_hex:
                joined.append(dev)
    assert joined == ["lo"]


def test_python_can_entry_point_and_open_bus(request, caplog):
    ch = _chan(request.node.name)
    with can.Bus(interface="formation_udp", channel=ch) as a:      # the can.interface entry point
        assert isinstance(a, LoopbackUdpBus)
        with caplog.at_level(logging.INFO, logger="protocol.bus"):
            b = open_bus("auto", ch)
        try:
            assert isinstance(b, LoopbackUdpBus)
            assert any("formation_udp" in r.getMessage() for r in caplog.records
                       if r.name == "protocol.bus")
            a.send(FRAMES[0])
            assert b.recv(2.0).arbitration_id == 0x06E
        finally:
            b.shutdown()


def test_channel_names():
    assert channel_name(3) == "robot3"
    assert channel_name(3, kind="socketcan") == "vcan3"
    assert channel_name(3, kind="socketcan", prefix="can") == "can3"
    assert channel_name(kind="formation_udp", shared=True) == "formation"
    assert channel_name(kind="socketcan", shared=True) == "vcan0"
    assert not socketcan_available("no-such-if0")
    with pytest.raises(ValueError):
        channel_name()


def test_open_bus_auto_from_robot_id(caplog):
    with caplog.at_level(logging.INFO, logger="protocol.bus"):
        b = open_bus(robot_id=27)
    try:
        expected = "vcan27" if socketcan_available("vcan27") else "robot27"
        assert b.channel_info and expected in str(b.channel_info) + str(getattr(b, "channel", ""))
        assert len([r for r in caplog.records if r.name == "protocol.bus"]) == 1
    finally:
        b.shutdown()


from hypothesis import given, settings, strategies as st  # noqa: E402


@settings(max_examples=500, deadline=None, derandomize=True)
@given(st.binary(max_size=64))
def test_unpack_random_datagrams_raise_only_value_error(buf):
    try:
        unpack_datagram(buf)
    except ValueError:
        pass


@settings(max_examples=300, deadline=None, derandomize=True)
@given(st.binary(min_size=udp_bus.HEADER_SIZE - 4, max_size=udp_bus.HEADER_SIZE + 8))
def test_unpack_random_headers_with_valid_magic(tail):
    buf = b"FCAN\x01" + tail
    try:
        unpack_datagram(buf)
    except ValueError:
        pass


def test_open_bus_auto_prefers_socketcan_when_the_interface_exists(monkeypatch, caplog):
    import protocol.bus as pb
    calls = []
    monkeypatch.setattr(pb, "socketcan_available", lambda ch: ch == "vcan4")
    # (SocketCAN opens through open_socketcan: python-can's bus with the link-down handling)
    monkeypatch.setattr(pb, "open_socketcan",
                        lambda channel, **kw: calls.append({"channel": channel, **kw}) or "socketcan-bus")
    with caplog.at_level(logging.INFO, logger="protocol.bus"):
        assert pb.open_bus(robot_id=4) == "socketcan-bus"
    assert calls == [{"channel": "vcan4"}]
    lines = [r.getMessage() for r in caplog.records if r.name == "protocol.bus"]
    assert len(lines) == 1 and "socketcan" in lines[0] and "vcan4" in lines[0]


def test_send_many_delivers_each_frame_in_order_in_one_datagram(buses, request):
    ch = _chan(request.node.name)
    tx, rx = buses(ch), buses(ch)
    tx.send_many(FRAMES[:3])
    got = [rx.recv(timeout=2.0) for _ in range(3)]
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == \
        [(f.arbitration_id, bytes(f.data)) for f in FRAMES[:3]]
    assert rx.recv(timeout=0.05) is None and tx.recv(timeout=0.05) is None   # not its own
    assert rx.stats["received"] == 3 and rx.stats["lost"] == 0 and tx.stats["sent"] == 3
    # one datagram on the wire: three records back to back, each with its own sequence
    recs = udp_bus.unpack_records(b"".join(pack_datagram(f, 1, 2, i) for i, f in enumerate(FRAMES[:3])))
    assert [seq for _, _, seq, _ in recs] == [0, 1, 2]
    with pytest.raises(ValueError):                        # unpack_datagram: one frame only
        unpack_datagram(b"".join(pack_datagram(f, 1, 2, 0) for f in FRAMES[:2]))


def test_send_many_splits_below_the_datagram_limit(buses, request, monkeypatch):
    ch = _chan(request.node.name)
    tx, rx = buses(ch), buses(ch)
    sizes = []
    real = tx._sendto
    monkeypatch.setattr(tx, "_sendto", lambda d, t: (sizes.append(len(d)), real(d, t)))
    burst = [can.Message(arbitration_id=i, data=bytes(8), is_extended_id=False) for i in range(100)]
    tx.send_many(burst)
    assert len(sizes) > 1 and max(sizes) <= udp_bus.MAX_DATAGRAM
    assert [rx.recv(timeout=2.0).arbitration_id for _ in burst] == list(range(100))
    assert rx.stats["lost"] == 0


def test_a_malformed_record_drops_its_datagram_counted_once(buses, request):
    ch = _chan(request.node.name)
    rx = buses(ch)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
        tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
        h = udp_bus.channel_hash(ch)
        good = pack_datagram(FRAMES[0], h, 9, 1)
        tx.sendto(good + good[:-1], (rx.group, rx.port))     # second record truncated
        tx.sendto(pack_datagram(FRAMES[2], h, 9, 3), (rx.group, rx.port))
        m = rx.recv(timeout=2.0)
    finally:
        tx.close()
    assert m is not None and m.arbitration_id == FRAMES[2].arbitration_id
    assert rx.stats["malformed"] == 1 and rx.stats["received"] == 1
