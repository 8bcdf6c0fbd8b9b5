"""End-to-end protection of our own CAN frames (AUTOSAR E2E profile 1 style).

Sender side: :func:`crc8_p01` computes the CRC-8 SAE J1850 (polynomial 0x1D, init 0xFF,
xor-out 0xFF, as AUTOSAR ``Crc_CalculateCRC8``; taken from ``crccheck.crc.Crc8SaeJ1850``)
over the 16-bit *data id* (low byte first, then high byte: profile 1 "BOTH" mode) followed
by the payload bytes that are not the CRC byte.  We use the frame's arbitration id as data id,
so a frame replayed under another id fails the CRC.  The alive counter is 4 bits and counts
0..14 (15 is invalid in profile 1), see :func:`next_counter`.

Receiver side: one :class:`E2EReceiver` per source (per arbitration id).  It classifies every
frame and counts each class; time is always passed in by the caller (``now`` in seconds of
whatever monotonic clock the caller uses) - nothing here reads the clock.

==================  =================================================================
status              meaning
==================  =================================================================
``OK``              CRC good and counter advanced by 1..``max_delta`` (first frame: OK)
``REPEATED``        CRC good, same counter as the last accepted frame (stale / duplicate)
``WRONG_SEQUENCE``  CRC good but counter jumped by more than ``max_delta`` (or went back);
                    the receiver resynchronises on it, so the next +1 frame is OK again
``WRONG_CRC``       CRC mismatch: the frame must not be used; state unchanged
``TIMEOUT``         :meth:`E2EReceiver.check` found no OK frame for ``timeout`` seconds
                    (counted once per outage)
``NO_DATA``         :meth:`E2EReceiver.check` before any frame arrived and no ``since``
                    start time was given (not a fault yet)
==================  =================================================================

``lost`` counts frames skipped inside an OK jump (delta - 1).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

from crccheck.crc import Crc8SaeJ1850

COUNTER_MODULO = 15          # profile 1 counter: 0..14


def crc8_p01(data_id: int, payload: bytes) -> int:
    """CRC-8 SAE J1850 over data id (2 bytes, little-endian) + payload (without the CRC byte)."""
    if not 0 <= data_id <= 0xFFFF:
        raise ValueError(f"data id {data_id!r} outside 0..0xFFFF")
    return Crc8SaeJ1850.calc(bytes((data_id & 0xFF, data_id >> 8)) + bytes(payload))


def next_counter(counter: int) -> int:
    """The alive counter after ``counter`` (0..14, wraps 14 -> 0)."""
    return (counter + 1) % COUNTER_MODULO


def counter_at(tick: int) -> int:
    """The alive counter of the frame a sender puts out on tick ``tick`` of the shared clock
    grid (+1 per tick, so a receiver can tell an earlier or later tick's frame)."""
    return tick % COUNTER_MODULO


def counter_age(counter: int, tick: int) -> int:
    """Ticks from the one ``counter`` was stamped on (counter_at) to ``tick``, the nearest
    way round: -7..7 (negative: the frame is of a later tick)."""
    half = COUNTER_MODULO // 2
    return (tick - counter + half) % COUNTER_MODULO - half


class E2EStatus(enum.Enum):
    OK = "ok"
    REPEATED = "repeated"
    WRONG_SEQUENCE = "wrong_sequence"
    WRONG_CRC = "wrong_crc"
    TIMEOUT = "timeout"
    NO_DATA = "no_data"


@dataclass
class E2EReceiver:
    """E2E receiver state of one source.  ``timeout`` in seconds; ``max_delta`` >= 1 is the
    largest counter jump still accepted as OK (``max_delta - 1`` lost frames tolerated)."""

    timeout: float
    max_delta: int = 2
    since: float | None = None      # optional start time: TIMEOUT if nothing OK by since+timeout
    last_counter: int | None = None
    last_ok_time: float | None = None
    timed_out: bool = False
    lost: int = 0
    counts: dict[E2EStatus, int] = field(default_factory=lambda: {s: 0 for s in E2EStatus})

    def __post_init__(self):
        if not self.timeout > 0:
            raise ValueError("timeout must be > 0")
        if not 1 <= self.max_delta < COUNTER_MODULO:
            raise ValueError(f"max_delta must be in 1..{COUNTER_MODULO - 1}")

    def _count(self, status: E2EStatus) -> E2EStatus:
        self.counts[status] += 1
        return status

    def receive(self, counter: int, crc_ok: bool, now: float) -> E2EStatus:
        """Classify one received frame with alive counter ``counter`` at time ``now``."""
        if not crc_ok:
            return self._count(E2EStatus.WRONG_CRC)
        if not 0 <= counter < COUNTER_MODULO:
            return self._count(E2EStatus.WRONG_SEQUENCE)
        if self.last_counter is None:
            status = E2EStatus.OK
        else:
            delta = (counter - self.last_counter) % COUNTER_MODULO
            if delta == 0:
                return self._count(E2EStatus.REPEATED)
            if delta <= self.max_delta:
                status = E2EStatus.OK
                self.lost += delta - 1
            else:
                status = E2EStatus.WRONG_SEQUENCE
        self.last_counter = counter          # resynchronise on WRONG_SEQUENCE too
        if status is E2EStatus.OK:
            self.last_ok_time = now
            self.timed_out = False
        return self._count(status)

    def check(self, now: float) -> E2EStatus:
        """Timeout supervision: OK while an OK frame arrived within ``timeout`` of ``now``."""
        ref = self.last_ok_time if self.last_ok_time is not None else self.since
        if ref is None:
            return E2EStatus.NO_DATA
        if now - ref > self.timeout:
            if not self.timed_out:
                self.timed_out = True
                self.counts[E2EStatus.TIMEOUT] += 1
            return E2EStatus.TIMEOUT
        return E2EStatus.OK
