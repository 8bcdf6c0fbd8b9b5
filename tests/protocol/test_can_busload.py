"""Bus load: ISO 11898 frame bits with worst-case stuffing and one robot's traffic."""

import pytest

from protocol.busload import bus_load, frame_bits, load_table, robot_traffic


def test_frame_bits_worst_case():
    # 8-byte standard frame: 111 bits unstuffed incl. 3-bit IFS, + 24 stuff bits = 135
    assert frame_bits(8) == 135 and frame_bits(8, worst_case=False) == 111
    assert frame_bits(0) == 55 and frame_bits(4) == 95
    assert frame_bits(8, extended=True) == 160
    with pytest.raises(ValueError):
        frame_bits(9)


def test_one_robot_load_at_100_hz():
    streams = robot_traffic(100.0)
    # 2x torque (4 B) + 2x encoder (8 B) + pose (8 B) at 100 Hz, 2x heartbeat + status at 10 Hz
    bits = 2 * 100 * 95 + 2 * 100 * 135 + 100 * 135 + 2 * 10 * 135 + 10 * 135
    assert sum(s.bits_per_s for s in streams) == bits == 63550
    assert bus_load(streams, 500_000) == pytest.approx(bits / 500_000)
    assert bus_load(streams, 1_000_000) == pytest.approx(0.06355)
    assert bus_load(streams, 500_000, robots=3) == pytest.approx(3 * bits / 500_000)
    assert bus_load(robot_traffic(200.0), 500_000) > bus_load(streams, 500_000)


def test_load_table_mentions_both_bitrates():
    t = load_table()
    assert "load@500k" in t and "load@1000k" in t and "12.71%" in t
