"""E2E profile 1 style protection: CRC-8 SAE J1850 vectors, receiver classification, timeout."""

import can
import pytest

from protocol import can_codec as c
from protocol.e2e import COUNTER_MODULO, E2EReceiver, E2EStatus, crc8_p01, next_counter
from crccheck.crc import Crc8SaeJ1850


def _bitwise_j1850(data: bytes) -> int:
    """Independent bit-by-bit reference: poly 0x1D, init 0xFF, xorout 0xFF, no reflection."""
    crc = 0xFF
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


# AUTOSAR SWS CRC Library, CRC8 (SAE J1850) check values
VECTORS = [("00000000", 0x59), ("F20183", 0x37), ("0FAA0055", 0x79), ("00FF5511", 0xB8),
           ("33225 5AABBCCDDEEFF".replace(" ", ""), 0xCB), ("926B55", 0x8C), ("FFFFFFFF", 0x74)]


@pytest.mark.parametrize("hexdata,crc", VECTORS)
def test_crc8_sae_j1850_autosar_vectors(hexdata, crc):
    data = bytes.fromhex(hexdata)
    assert Crc8SaeJ1850.calc(data) == crc
    assert _bitwise_j1850(data) == crc


def test_crc_covers_data_id_then_payload():
    payload = bytes(range(1, 8))
    assert crc8_p01(0x0701, payload) == _bitwise_j1850(b"\x01\x07" + payload)
    assert crc8_p01(0x0701, payload) != crc8_p01(0x0702, payload)
    msg = c.pose(1, 1.0, 2.0, 0.3, 4)
    assert msg.data[0] == _bitwise_j1850(bytes([0x01, 0x07]) + bytes(msg.data[1:]))


def test_counter_wraps_at_14():
    assert COUNTER_MODULO == 15
    assert [next_counter(k) for k in (0, 13, 14)] == [1, 14, 0]


def _frames(robot=1, n=20, start=0):
    k = start
    for i in range(n):
        yield c.pose(robot, 0.01 * i, 0.0, 0.0, k)
        k = next_counter(k)


def test_receiver_ok_through_wrap():
    r = E2EReceiver(timeout=0.05)
    stats = [c.decode_e2e(m, r, now=0.01 * i)[0] for i, m in enumerate(_frames(n=40))]
    assert stats == [E2EStatus.OK] * 40
    assert r.counts[E2EStatus.OK] == 40 and r.lost == 0


def test_receiver_classifies_each_case():
    r = E2EReceiver(timeout=0.05, max_delta=2)
    f = list(_frames(n=10))
    assert c.decode_e2e(f[0], r, 0.00)[0] is E2EStatus.OK
    assert c.decode_e2e(f[0], r, 0.01)[0] is E2EStatus.REPEATED
    assert c.decode_e2e(f[2], r, 0.02)[0] is E2EStatus.OK           # one lost: within max_delta
    assert r.lost == 1
    assert c.decode_e2e(f[6], r, 0.03)[0] is E2EStatus.WRONG_SEQUENCE
    assert c.decode_e2e(f[7], r, 0.04)[0] is E2EStatus.OK           # resynchronised
    bad = bytearray(f[8].data)
    bad[3] ^= 0x10
    st, name, rid, sig = c.decode_e2e(can.Message(arbitration_id=f[8].arbitration_id, data=bytes(bad),
                                                  is_extended_id=False), r, 0.05)
    assert (st, name, rid, sig) == (E2EStatus.WRONG_CRC, c.NAME_POSE, 1, None)
    assert c.decode_e2e(f[8], r, 0.06)[0] is E2EStatus.OK           # CRC failure left state alone
    assert c.decode_e2e(f[1], r, 0.07)[0] is E2EStatus.WRONG_SEQUENCE   # went backwards
    counts = r.counts
    assert (counts[E2EStatus.OK], counts[E2EStatus.REPEATED], counts[E2EStatus.WRONG_SEQUENCE],
            counts[E2EStatus.WRONG_CRC]) == (4, 1, 2, 1)


def test_timeout_detected_with_injected_time_and_counted_once():
    r = E2EReceiver(timeout=0.1)
    assert r.check(0.0) is E2EStatus.NO_DATA
    f = list(_frames(n=3))
    c.decode_e2e(f[0], r, 1.00)
    assert r.check(1.05) is E2EStatus.OK
    assert r.check(1.09) is E2EStatus.OK
    assert r.check(1.11) is E2EStatus.TIMEOUT
    assert r.check(1.50) is E2EStatus.TIMEOUT
    assert r.counts[E2EStatus.TIMEOUT] == 1
    c.decode_e2e(f[1], r, 1.60)
    assert r.check(1.61) is E2EStatus.OK
    assert r.check(2.00) is E2EStatus.TIMEOUT
    assert r.counts[E2EStatus.TIMEOUT] == 2


def test_timeout_from_start_when_nothing_arrives():
    r = E2EReceiver(timeout=0.1, since=5.0)
    assert r.check(5.05) is E2EStatus.OK
    assert r.check(5.2) is E2EStatus.TIMEOUT


def test_status_frames_and_non_e2e_frames():
    r = E2EReceiver(timeout=1.0)
    st, name, rid, sig = c.decode_e2e(c.robot_status(3, c.MODE_RUNNING, 0, done=True), r, 0.0)
    assert (st, name, rid, sig["mode"], sig["done"]) == (E2EStatus.OK, c.NAME_ROBOT_STATUS, 3, 2, 1)
    from protocol.errors import ProtocolError
    with pytest.raises(ProtocolError):
        c.decode_e2e(c.set_input_torque(3, 1.0), r, 0.0)


def test_receiver_validates_arguments():
    with pytest.raises(ValueError):
        E2EReceiver(timeout=0)
    with pytest.raises(ValueError):
        E2EReceiver(timeout=1, max_delta=15)


from hypothesis import given, settings, strategies as st  # noqa: E402


@settings(max_examples=500, deadline=None, derandomize=True)
@given(st.sampled_from([c.POSE_BASE_ID | 1, c.STATUS_BASE_ID | 9]), st.binary(max_size=8))
def test_decode_e2e_random_payloads(arb, data):
    from protocol.errors import ProtocolError
    r = E2EReceiver(timeout=1.0)
    try:
        st_, name, rid, sig = c.decode_e2e(can.Message(arbitration_id=arb, data=data, is_extended_id=False),
                                           r, 0.0)
    except ProtocolError:
        return
    assert st_ in (E2EStatus.OK, E2EStatus.WRONG_CRC)
    assert (sig is not None) == (st_ is E2EStatus.OK)


def test_counter_of_a_tick_and_its_age():
    from protocol.e2e import counter_age, counter_at
    for k in range(40):
        assert counter_at(k + 1) == next_counter(counter_at(k))
        for back in range(-7, 8):
            assert counter_age(counter_at(k - back), k) == back
