"""CAN bus load of the formation traffic (ISO 11898-1 classic CAN, worst-case bit stuffing).

Bits on the wire of one data frame with ``n`` data bytes, including the 3-bit interframe space
(Davis, Burns, Bril, Lukkien, "Controller Area Network (CAN) schedulability analysis", 2007):

    standard (11-bit id):  g = 34 stuffable bits,  bits = g + 8n + 13 + floor((g + 8n - 1) / 4)
    extended (29-bit id):  g = 54

``g + 8n`` bits (SOF .. CRC) are subject to stuffing, at worst one stuff bit per 4 bits after
the first; 13 = CRC delimiter, ACK slot + delimiter, 7-bit EOF, 3-bit IFS.  An 8-byte standard
frame takes 135 bits worst case (111 unstuffed).

One robot's traffic at control rate f (default 100 Hz), DLCs from the DBC:
2 x Set_Input_Torque and 2 x Get_Encoder_Estimates at f, Pose at f, 2 x Heartbeat at 10 Hz,
Robot_Status at 10 Hz.
"""

from __future__ import annotations

from dataclasses import dataclass

from protocol.can_codec import DB, NAME_ENCODER_ESTIMATES, NAME_HEARTBEAT, NAME_POSE, \
    NAME_ROBOT_STATUS, NAME_SET_INPUT_TORQUE

BITRATES = (500_000, 1_000_000)
HEARTBEAT_HZ = 10.0
STATUS_HZ = 10.0


def frame_bits(dlc: int, extended: bool = False, worst_case: bool = True) -> int:
    """Bits of one classic CAN data frame with ``dlc`` data bytes, incl. 3-bit IFS."""
    if not 0 <= dlc <= 8:
        raise ValueError(f"classic CAN DLC {dlc!r} outside 0..8")
    g = 54 if extended else 34
    stuff = (g + 8 * dlc - 1) // 4 if worst_case else 0
    return g + 8 * dlc + 13 + stuff


@dataclass(frozen=True)
class Stream:
    name: str
    dlc: int
    rate_hz: float
    count: int = 1          # identical streams (e.g. one per wheel)

    @property
    def bits_per_s(self) -> float:
        return frame_bits(self.dlc) * self.rate_hz * self.count

    @property
    def frames_per_s(self) -> float:
        return self.rate_hz * self.count


def _dlc(name: str) -> int:
    return DB.get_message_by_name(name).length


def robot_traffic(rate_hz: float = 100.0, heartbeat_hz: float = HEARTBEAT_HZ,
                  status_hz: float = STATUS_HZ) -> list[Stream]:
    """The CAN streams of one robot at control rate ``rate_hz``."""
    return [
        Stream(NAME_SET_INPUT_TORQUE, _dlc(NAME_SET_INPUT_TORQUE), rate_hz, 2),
        Stream(NAME_ENCODER_ESTIMATES, _dlc(NAME_ENCODER_ESTIMATES), rate_hz, 2),
        Stream(NAME_POSE, _dlc(NAME_POSE), rate_hz, 1),
        Stream(NAME_HEARTBEAT, _dlc(NAME_HEARTBEAT), heartbeat_hz, 2),
        Stream(NAME_ROBOT_STATUS, _dlc(NAME_ROBOT_STATUS), status_hz, 1),
    ]


def bus_load(streams: list[Stream], bitrate: float, robots: int = 1) -> float:
    """Fraction of ``bitrate`` used by ``robots`` copies of ``streams`` (1.0 = saturated)."""
    return robots * sum(s.bits_per_s for s in streams) / bitrate


def load_table(rate_hz: float = 100.0, robots: int = 1, bitrates=BITRATES) -> str:
    """Human-readable table: per stream bits/s and the load on each bitrate."""
    streams = robot_traffic(rate_hz)
    head = f"{'stream':<24}{'dlc':>4}{'bits':>6}{'frames/s':>10}{'bit/s':>10}" + \
        "".join(f"{f'load@{b // 1000}k':>11}" for b in bitrates)
    lines = [f"CAN bus load, {robots} robot(s), control rate {rate_hz:g} Hz, worst-case stuffing", head]
    for s in streams:
        lines.append(f"{s.name + (f' x{s.count}' if s.count > 1 else ''):<24}{s.dlc:>4}"
                     f"{frame_bits(s.dlc):>6}{s.frames_per_s * robots:>10.0f}{s.bits_per_s * robots:>10.0f}"
                     + "".join(f"{100 * robots * s.bits_per_s / b:>10.2f}%" for b in bitrates))
    total = sum(s.bits_per_s for s in streams) * robots
    lines.append(f"{'total':<24}{'':>4}{'':>6}{sum(s.frames_per_s for s in streams) * robots:>10.0f}"
                 f"{total:>10.0f}" + "".join(f"{100 * bus_load(streams, b, robots):>10.2f}%" for b in bitrates))
    return "\n".join(lines)


if __name__ == "__main__":
    print(load_table())
    print()
    print(load_table(robots=3))
