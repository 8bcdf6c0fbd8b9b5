"""The DBC's layouts compiled to integer bit fields and ``struct`` (protocol.can_codec packs
every frame through them); cantools' own codec kept beside them as the reference.

``Layout.decode_checked`` is the receive side's decoder: generated at import from the same
signal table (shifts, masks, the signal's own scale and offset, the decode-side range rule
inlined), so a frame costs one call instead of a loop over cantools conversion objects.
"""
from __future__ import annotations

import math
import struct

from cantools.database.conversion import (IdentityConversion, LinearConversion,
                                          LinearIntegerConversion, NamedSignalConversion)
from cantools.database.errors import EncodeError

from protocol.can_ids import _E2E_NAMES, _ODRIVE, _OURS, DB

def _crc_byte(msg) -> int:
    sig = msg.get_signal_by_name("CRC")
    assert sig.start % 8 == 0 and sig.length == 8 and sig.byte_order == "little_endian"
    return sig.start // 8


_CRC_BYTE = {name: _crc_byte(DB.get_message_by_name(name)) for name in _E2E_NAMES}


class Layout:
    """One DBC message's codec, compiled from cantools' reading of the DBC: every signal is
    little-endian (``@1``), so the payload is one little-endian integer and each signal a
    bit field of it; float signals are IEEE-754 bit patterns (``struct``).  Scaling is the
    signal's own cantools conversion; encoding applies cantools' strict rules (every signal
    given and no other, scaled value within [minimum, maximum] +- 1e-6 LSB)."""

    _FLOAT = {32: struct.Struct("<f"), 64: struct.Struct("<d")}

    def __init__(self, dbmsg):
        self.name = dbmsg.name
        self.length = dbmsg.length
        self.names = frozenset(sig.name for sig in dbmsg.signals)
        self.signals = []
        for sig in dbmsg.signals:
            if sig.byte_order != "little_endian" or sig.multiplexer_ids or \
                    (sig.conversion.is_float and sig.length not in self._FLOAT):
                raise ValueError(f"{dbmsg.name}.{sig.name}: only plain little-endian signals")
            tol = abs(sig.conversion.scale) * 1e-6
            lo = None if sig.minimum is None else sig.minimum - tol
            hi = None if sig.maximum is None else sig.maximum + tol
            self.signals.append((sig.name, sig.start, sig.length, (1 << sig.length) - 1,
                                 sig.is_signed, sig.conversion.is_float and self._FLOAT[sig.length],
                                 sig.conversion, lo, hi))
        # decode-side range rule (cantools does not check on decode): floats finite, the
        # rest within [minimum, maximum] +- half an LSB; "Reserved" is not passed on
        self.checks = []
        for sig in dbmsg.signals:
            if sig.name == "Reserved":
                continue
            tol = abs(sig.scale) * 0.5
            self.checks.append((sig.name, sig.name.lower(), sig.is_float,
                                None if sig.minimum is None else sig.minimum - tol,
                                None if sig.maximum is None else sig.maximum + tol,
                                sig.minimum, sig.maximum))
        self.e2e = dbmsg.name in _E2E_NAMES
        self.crc_byte = _CRC_BYTE.get(dbmsg.name)
        self.decode_checked = _compile_decoder(self)

    def decode(self, data: bytes) -> dict:
        """Payload (exactly ``length`` bytes) -> {DBC signal name: scaled value}."""
        raw = int.from_bytes(data, "little")
        out = {}
        for name, start, length, mask, signed, flt, conv, _, _ in self.signals:
            v = (raw >> start) & mask
            if flt:
                v = flt.unpack(v.to_bytes(length >> 3, "little"))[0]
            elif signed and v >> (length - 1):
                v -= 1 << length
            out[name] = conv.raw_to_scaled(v, False)
        return out

    def encode(self, values: dict) -> bytes:
        """{DBC signal name: scaled value} -> payload; EncodeError / KeyError / TypeError as
        cantools' strict ``encode`` (mapped to ProtocolError by the caller)."""
        if values.keys() != self.names:
            raise EncodeError(f"{self.name} needs exactly the signals {sorted(self.names)}, "
                              f"got {sorted(values)}")
        raw = 0
        for name, start, length, mask, signed, flt, conv, lo, hi in self.signals:
            value = values[name]
            if not isinstance(value, (int, float)):
                raise TypeError(f"{name}: {type(value).__name__} is not a number")
            if (lo is not None and value < lo) or (hi is not None and value > hi):
                # at the range's edge cantools' rule depends on the signal (a value with
                # choices is checked after rounding): out-of-range input is rare, so it
                # decides, and both codecs accept and refuse the same values
                return reference_encode(self.name, values)
            r = conv.numeric_scaled_to_raw(value)
            if flt:
                r = int.from_bytes(flt.pack(r), "little")
            elif not (-(1 << (length - 1)) <= r < (1 << (length - 1)) if signed else 0 <= r <= mask):
                raise EncodeError(f"{self.name}.{name} = {value!r} does not fit {length} bits")
            raw |= (r & mask) << start
        return raw.to_bytes(self.length, "little")


def _linear(conv):
    """(scale, offset) of a conversion whose raw_to_scaled(raw, False) is raw * scale +
    offset, None for the identity; anything else is called as cantools calls it."""
    if isinstance(conv, NamedSignalConversion):
        conv = conv._conversion
    if type(conv) is IdentityConversion:
        return None
    if type(conv) in (LinearConversion, LinearIntegerConversion):
        return conv.scale, conv.offset
    return conv


def range_error(lay: Layout, i: int, v):
    """The ProtocolError of check ``i`` of ``lay`` failing on value ``v`` (as can_codec's
    general rule words it)."""
    from protocol.errors import ProtocolError
    name, _, flt, _, _, lo_s, hi_s = lay.checks[i]
    if flt:
        return ProtocolError(f"{lay.name}.{name} = {v!r} is not finite", "out_of_range")
    return ProtocolError(f"{lay.name}.{name} = {v!r} outside [{lo_s}, {hi_s}]", "out_of_range")


def _compile_decoder(lay: Layout):
    """``decode_checked(data) -> {lower-case name: value}``: ``Layout.decode`` followed by
    can_codec's range rule, as one generated function (ProtocolError out_of_range)."""
    env = {"from_bytes": int.from_bytes, "isfinite": math.isfinite, "err": range_error, "lay": lay}
    src = ["def decode_checked(data):", "    raw = from_bytes(data, 'little')"]
    var = {}
    for i, (name, start, length, mask, signed, flt, conv, _, _) in enumerate(lay.signals):
        v = var[name] = f"v{i}"
        if flt and start % 8 == 0:
            env[f"F{i}"] = flt.unpack_from
            src.append(f"    {v} = F{i}(data, {start >> 3})[0]")
        else:
            src.append(f"    {v} = (raw >> {start}) & {mask}")
            if flt:
                env[f"F{i}"] = flt.unpack
                src.append(f"    {v} = F{i}({v}.to_bytes({length >> 3}, 'little'))[0]")
            elif signed:
                src.append(f"    if {v} >> {length - 1}: {v} -= {1 << length}")
        lin = _linear(conv)
        if isinstance(lin, tuple):
            env[f"S{i}"], env[f"O{i}"] = lin
            src.append(f"    {v} = {v} * S{i} + O{i}")
        elif lin is not None:
            env[f"C{i}"] = lin.raw_to_scaled
            src.append(f"    {v} = C{i}({v}, False)")
    out = []
    for j, (name, lname, flt, lo, hi, _, _) in enumerate(lay.checks):
        v = var[name]
        if flt:
            src.append(f"    if not isfinite({v}): raise err(lay, {j}, {v})")
        else:
            for bound, op in ((lo, "<"), (hi, ">")):
                if bound is not None:
                    env[f"B{j}{op == '>'}"] = bound
                    src.append(f"    if {v} {op} B{j}{op == '>'}: raise err(lay, {j}, {v})")
        out.append(f"{lname!r}: {v}")
    src.append("    return {" + ", ".join(out) + "}")
    exec("\n".join(src), env)                # noqa: S102 (generated from the DBC only)
    return env["decode_checked"]


# CRC-8 SAE J1850 (protocol.e2e.crc8_p01: poly 0x1D, init 0xFF, xor-out 0xFF), by table
def _crc_table() -> bytes:
    t = bytearray(256)
    for b in range(256):
        c = b
        for _ in range(8):
            c = ((c << 1) ^ 0x1D) & 0xFF if c & 0x80 else (c << 1) & 0xFF
        t[b] = c
    return bytes(t)


CRC8_TABLE = _crc_table()


def crc8_data_id(arb: int, data, skip: int) -> int:
    """crc8_p01(arb, data without byte ``skip``) for a data id of 0..0x7FF (a standard id)."""
    t = CRC8_TABLE
    c = t[0xFF ^ (arb & 0xFF)]
    c = t[c ^ (arb >> 8)]
    for i, b in enumerate(data):
        if i != skip:
            c = t[c ^ b]
    return c ^ 0xFF


LAYOUTS = {m.name: Layout(m) for m in DB.messages}
_ODRIVE_LAYOUT = {cmd: LAYOUTS[m.name] for cmd, m in _ODRIVE.items()}
_OURS_LAYOUT = {node: LAYOUTS[m.name] for node, m in _OURS.items()}


def reference_encode(name: str, values: dict) -> bytes:
    """cantools' own strict encoder (what :class:`Layout` must equal; tests)."""
    return DB.get_message_by_name(name).encode(values, scaling=True, padding=False, strict=True)


def reference_decode(name: str, data: bytes) -> dict:
    """cantools' own decoder (what :class:`Layout` must equal; tests)."""
    return DB.get_message_by_name(name).decode(bytes(data), decode_choices=False, scaling=True)
