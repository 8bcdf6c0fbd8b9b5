"""CAN codec of the formation stack: every CAN frame is encoded/decoded here, through
``protocol/formation.dbc`` (read with cantools; the DBC is the single source of truth, and
firmware generates its C codec from the same file with ``cantools generate_c_source``).

ODrive CANSimple
----------------
Wheel axes speak ODrive's CANSimple protocol as of **ODrive firmware v0.6.10**
(docs.odriverobotics.com/v/0.6.10/can-protocol.html and ODrive's odrive-cansimple-0.6.10.dbc),
so a robot process can drive a real ODrive pair: standard 11-bit ids,
``arbitration_id = node_id << 5 | cmd_id``, little-endian, IEEE-754 float32.

====  =====================  =====  =============================================  =========
cmd   message                DLC    signals (byte offset)                          direction
====  =====================  =====  =============================================  =========
0x01  Heartbeat              8      axis_error u32 (0), axis_state u8 (4),         axis->host
                                    procedure_result u8 (5), trajectory_done_flag
                                    u8 0/1 (6)
0x02  Estop                  0      -                                              host->axis
0x07  Set_Axis_State         4      axis_requested_state u32 (0)                   host->axis
0x09  Get_Encoder_Estimates  8      pos_estimate f32 turns (0), vel_estimate f32   axis->host
                                    turns/s (4)
0x0B  Set_Controller_Mode    8      control_mode u32 (0), input_mode u32 (4)       host->axis
0x0E  Set_Input_Torque       4      input_torque f32 N*m (0)                       host->axis
0x18  Clear_Errors           1      identify u8 (0)                                host->axis
====  =====================  =====  =============================================  =========

The layouts are cantools' reading of the DBC; the bytes are packed by :class:`Layout`, compiled
from it at import (integer shifts and ``struct`` for the DBC's little-endian signals, cantools'
own scaling and strict range rules), 1.5-2x cheaper per frame than cantools' generic codec
(``python -m benchmarks``: Set_Input_Torque encode+decode 9.0 against 13.5 us).  ``reference_encode`` / ``reference_decode``
are cantools' codec itself; the tests hold the two byte for byte equal (random values in
and out of range, random payloads), and the firmware-parity test holds the C codec that
cantools generates equal to them.

The DLC is the one the byte layout needs (ODrive's own DBC pads every message to 8 bytes; the
firmware reads only the documented bytes).  ``decode`` insists on exactly this DLC.

Node ids and wheel signs
------------------------
Robot ``r`` (1..``MAX_ROBOT_ID`` = 27) owns axis nodes ``2r`` (left wheel) and ``2r + 1``
(right wheel): :func:`axis_nodes`.  So ids are unique even when all robots share one bus
(nodes 2..55); nodes 0 and 1, the ODrive factory defaults, stay unused so an unconfigured
ODrive cannot collide.  Node ids 56 and 57 are never axes: they hold our own frames,
``Pose = 0x700 | r`` and ``Robot_Status = 0x720 | r``.  :func:`node_role` inverts the map.

Wheel sign: on the robot the left motor is mounted mirrored, so a positive *forward* wheel
torque (and forward wheel rotation) is a *negative* axis torque (axis rotation) on the left
axis.  ``WHEEL_SIGN = {"left": -1, "right": +1}`` (``LEFT_SIGN``, ``RIGHT_SIGN``):
``axis_torque = WHEEL_SIGN[side] * wheel_torque``, ``wheel_turns = WHEEL_SIGN[side] *
axis_turns``.  The frames carry axis-side values; :func:`wheel_to_axis` / :func:`axis_to_wheel`
apply the sign (the same function both ways since the sign is +-1).

Our frames (E2E protected)
--------------------------
``Pose`` (0x700 | r, 8 bytes, from the plant's localisation source at the control rate):
x, y in m at 1 mm resolution, range -262.144..262.143 m; theta in rad at 2*pi/16384
(0.022 deg), wrapped to [-pi, pi) before encoding.  The body velocities v, w come from the
encoder estimates, not from this frame.

``Robot_Status`` (0x720 | r, 8 bytes, 10 Hz): mode (``MODE_*``), flags done / leader_timeout /
pose_timeout / axis_fault / torque_saturated, loop_time in s (10 us resolution,
0..0.65535 s), overruns 0..65535.

Both carry byte 0 = CRC-8 SAE J1850 over data id (= arbitration id, 2 bytes LE) + bytes 1..7
and a 4-bit alive counter 0..14 (AUTOSAR E2E profile 1, see :mod:`protocol.e2e`).

Public API
----------
Encoders (return ``can.Message``, standard id, raise ``ProtocolError(kind="out_of_range")``
on a value outside the documented range - cantools ``strict`` - or a non-finite float):

* ``set_input_torque(node, torque)``, ``set_axis_state(node, state)``,
  ``set_controller_mode(node, control_mode, input_mode)``, ``clear_errors(node, identify=0)``,
  ``estop(node)``
* ``heartbeat(node, axis_error, axis_state, procedure_result=0, trajectory_done=False)``,
  ``encoder_estimates(node, pos_turns, vel_turns_s)``
* ``pose(robot_id, x, y, theta, counter)``,
  ``robot_status(robot_id, mode, counter, *, done, leader_timeout, pose_timeout, axis_fault,
  torque_saturated, loop_time, overruns)``

``decode(msg) -> (name, node_or_robot_id, signals)``: ``name`` is the DBC message name
(``"Set_Input_Torque"``, ``"Pose"``, ...; also the ``NAME_*`` constants), the second item is the
axis node id for ODrive messages and the robot id for ours, ``signals`` a dict with lower-case
signal names (``{"input_torque": 1.5}``, ``{"x":..,"y":..,"theta":..,"counter":..,"crc":..}``).
Raises ``ProtocolError`` with ``kind`` one of ``unknown_id``, ``remote_frame``, ``wrong_dlc``,
``out_of_range``, ``wrong_crc`` (E2E frames, unless ``verify_crc=False``).

``decode_e2e(msg, receiver, now) -> (status, name, robot_id, signals | None)`` decodes one of
our frames and classifies it with an :class:`protocol.e2e.E2EReceiver` (signals is None unless
the status is OK).

Constants: ``AXIS_STATE_IDLE = 1``, ``AXIS_STATE_CLOSED_LOOP_CONTROL = 8`` (and the rest of
ODrive's ``AxisState``), ``CONTROL_MODE_TORQUE_CONTROL = 1``, ``INPUT_MODE_PASSTHROUGH = 1``,
``AXIS_ERROR_*`` (ODriveError bits of fw 0.6, e.g. ``AXIS_ERROR_WATCHDOG_TIMER_EXPIRED =
0x01000000``, ``AXIS_ERROR_ESTOP_REQUESTED = 0x02000000``), ``PROCEDURE_RESULT_*``,
``MODE_*`` (robot status), ``CMD_*``, ``POSE_BASE_ID``, ``STATUS_BASE_ID``.
"""

from __future__ import annotations

import math
import struct
from pathlib import Path

import can
import cantools
from cantools.database.errors import EncodeError

from protocol.e2e import E2EReceiver, E2EStatus, crc8_p01
from protocol.errors import ProtocolError

DBC_PATH = Path(__file__).with_name("formation.dbc")
DB = cantools.database.load_file(str(DBC_PATH), strict=True)
ODRIVE_FIRMWARE = "0.6.10"

# --- ODrive CANSimple command ids (fw 0.6.10) ---------------------------------------------
CMD_HEARTBEAT = 0x01
CMD_ESTOP = 0x02
CMD_SET_AXIS_STATE = 0x07
CMD_GET_ENCODER_ESTIMATES = 0x09
CMD_SET_CONTROLLER_MODE = 0x0B
CMD_SET_INPUT_TORQUE = 0x0E
CMD_CLEAR_ERRORS = 0x18

# --- ODrive enums (fw 0.6.10, ODrive.Axis.AxisState / ControlMode / InputMode / ODriveError) -
AXIS_STATE_UNDEFINED = 0
AXIS_STATE_IDLE = 1
AXIS_STATE_STARTUP_SEQUENCE = 2
AXIS_STATE_FULL_CALIBRATION_SEQUENCE = 3
AXIS_STATE_MOTOR_CALIBRATION = 4
AXIS_STATE_ENCODER_INDEX_SEARCH = 6
AXIS_STATE_ENCODER_OFFSET_CALIBRATION = 7
AXIS_STATE_CLOSED_LOOP_CONTROL = 8
AXIS_STATE_LOCKIN_SPIN = 9
AXIS_STATE_ENCODER_DIR_FIND = 10
AXIS_STATE_HOMING = 11

CONTROL_MODE_VOLTAGE_CONTROL = 0
CONTROL_MODE_TORQUE_CONTROL = 1
CONTROL_MODE_VELOCITY_CONTROL = 2
CONTROL_MODE_POSITION_CONTROL = 3

INPUT_MODE_INACTIVE = 0
INPUT_MODE_PASSTHROUGH = 1
INPUT_MODE_VEL_RAMP = 2
INPUT_MODE_TORQUE_RAMP = 6

AXIS_ERROR_NONE = 0
AXIS_ERROR_INITIALIZING = 0x00000001
AXIS_ERROR_SYSTEM_LEVEL = 0x00000002
AXIS_ERROR_TIMING_ERROR = 0x00000004
AXIS_ERROR_MISSING_ESTIMATE = 0x00000008
AXIS_ERROR_BAD_CONFIG = 0x00000010
AXIS_ERROR_DRV_FAULT = 0x00000020
AXIS_ERROR_MISSING_INPUT = 0x00000040
AXIS_ERROR_DC_BUS_OVER_VOLTAGE = 0x00000100
AXIS_ERROR_DC_BUS_UNDER_VOLTAGE = 0x00000200
AXIS_ERROR_DC_BUS_OVER_CURRENT = 0x00000400
AXIS_ERROR_DC_BUS_OVER_REGEN_CURRENT = 0x00000800
AXIS_ERROR_CURRENT_LIMIT_VIOLATION = 0x00001000
AXIS_ERROR_MOTOR_OVER_TEMP = 0x00002000
AXIS_ERROR_INVERTER_OVER_TEMP = 0x00004000
AXIS_ERROR_VELOCITY_LIMIT_VIOLATION = 0x00008000
AXIS_ERROR_POSITION_LIMIT_VIOLATION = 0x00010000
AXIS_ERROR_WATCHDOG_TIMER_EXPIRED = 0x01000000
AXIS_ERROR_ESTOP_REQUESTED = 0x02000000
AXIS_ERROR_SPINOUT_DETECTED = 0x04000000
AXIS_ERROR_BRAKE_RESISTOR_DISARMED = 0x08000000
AXIS_ERROR_THERMISTOR_DISCONNECTED = 0x10000000
AXIS_ERROR_CALIBRATION_ERROR = 0x40000000

PROCEDURE_RESULT_SUCCESS = 0
PROCEDURE_RESULT_BUSY = 1
PROCEDURE_RESULT_CANCELLED = 2
PROCEDURE_RESULT_DISARMED = 3

# --- robot status modes ---------------------------------------------------------------------
MODE_INIT = 0
MODE_WAITING = 1
MODE_RUNNING = 2
MODE_DONE = 3
MODE_FAULT = 4
MODE_ESTOP = 5

# --- ids ----------------------------------------------------------------------------------
MAX_ROBOT_ID = 27
MAX_AXIS_NODE = 55
POSE_NODE = 56
STATUS_NODE = 57
POSE_BASE_ID = POSE_NODE << 5          # 0x700
STATUS_BASE_ID = STATUS_NODE << 5      # 0x720

LEFT_SIGN = -1
RIGHT_SIGN = +1
WHEEL_SIGN = {"left": LEFT_SIGN, "right": RIGHT_SIGN}

NAME_HEARTBEAT = "Heartbeat"
NAME_ESTOP = "Estop"
NAME_SET_AXIS_STATE = "Set_Axis_State"
NAME_ENCODER_ESTIMATES = "Get_Encoder_Estimates"
NAME_SET_CONTROLLER_MODE = "Set_Controller_Mode"
NAME_SET_INPUT_TORQUE = "Set_Input_Torque"
NAME_CLEAR_ERRORS = "Clear_Errors"
NAME_POSE = "Pose"
NAME_ROBOT_STATUS = "Robot_Status"

_ODRIVE = {m.frame_id: m for m in DB.messages if m.frame_id < 0x20}
_OURS = {POSE_NODE: DB.get_message_by_name(NAME_POSE), STATUS_NODE: DB.get_message_by_name(NAME_ROBOT_STATUS)}
_E2E_NAMES = {NAME_POSE, NAME_ROBOT_STATUS}
_THETA_LSB = DB.get_message_by_name(NAME_POSE).get_signal_by_name("Theta").scale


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


LAYOUTS = {m.name: Layout(m) for m in DB.messages}
_ODRIVE_LAYOUT = {cmd: LAYOUTS[m.name] for cmd, m in _ODRIVE.items()}
_OURS_LAYOUT = {node: LAYOUTS[m.name] for node, m in _OURS.items()}


def reference_encode(name: str, values: dict) -> bytes:
    """cantools' own strict encoder (what :class:`Layout` must equal; tests)."""
    return DB.get_message_by_name(name).encode(values, scaling=True, padding=False, strict=True)


def reference_decode(name: str, data: bytes) -> dict:
    """cantools' own decoder (what :class:`Layout` must equal; tests)."""
    return DB.get_message_by_name(name).decode(bytes(data), decode_choices=False, scaling=True)


def axis_nodes(robot_id: int) -> tuple[int, int]:
    """(left, right) ODrive node ids of robot ``robot_id`` (1..27): (2r, 2r + 1)."""
    _check_robot(robot_id)
    return 2 * robot_id, 2 * robot_id + 1


def node_role(node: int) -> tuple[int, str]:
    """Inverse of :func:`axis_nodes`: node -> (robot_id, "left" | "right")."""
    if not 2 <= node <= MAX_AXIS_NODE:
        raise ProtocolError(f"node {node!r} is not an axis node of any robot (2..{MAX_AXIS_NODE})", "unknown_id")
    return node // 2, ("left" if node % 2 == 0 else "right")


def wheel_to_axis(side: str, value: float) -> float:
    """Wheel-frame (forward positive) torque/position/velocity -> axis-frame value of ``side``."""
    return WHEEL_SIGN[side] * value


axis_to_wheel = wheel_to_axis   # the sign is +-1, so the map is its own inverse


def wrap_angle(theta: float) -> float:
    """theta wrapped to [-pi, pi)."""
    return (theta + math.pi) % (2.0 * math.pi) - math.pi


def _check_robot(robot_id) -> None:
    if not isinstance(robot_id, int) or isinstance(robot_id, bool) or not 1 <= robot_id <= MAX_ROBOT_ID:
        raise ProtocolError(f"robot id {robot_id!r} outside 1..{MAX_ROBOT_ID}", "out_of_range")


def _check_node(node) -> None:
    if not isinstance(node, int) or isinstance(node, bool) or not 0 <= node <= MAX_AXIS_NODE:
        raise ProtocolError(f"axis node id {node!r} outside 0..{MAX_AXIS_NODE}", "out_of_range")


def _finite(name: str, value) -> float:
    v = float(value)
    if not math.isfinite(v) or abs(v) > 3.4028234663852886e38:
        raise ProtocolError(f"{name}={value!r} is not a finite float32", "out_of_range")
    return v


def _encode(msg, data: dict) -> bytes:
    try:
        return LAYOUTS[msg.name].encode(data)
    except (EncodeError, KeyError, TypeError, ValueError, OverflowError) as e:
        raise ProtocolError(f"cannot encode {msg.name}: {e}", "out_of_range") from None


def _message(arbitration_id: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False,
                       dlc=len(data))


def _odrive(node: int, cmd: int, data: dict) -> can.Message:
    _check_node(node)
    return _message(node << 5 | cmd, _encode(_ODRIVE[cmd], data))


# --- ODrive encoders ------------------------------------------------------------------------

def set_input_torque(node: int, torque: float) -> can.Message:
    """Set_Input_Torque: axis-side torque in N*m (apply WHEEL_SIGN first)."""
    return _odrive(node, CMD_SET_INPUT_TORQUE, {"Input_Torque": _finite("torque", torque)})


def set_axis_state(node: int, state: int) -> can.Message:
    return _odrive(node, CMD_SET_AXIS_STATE, {"Axis_Requested_State": state})


def set_controller_mode(node: int, control_mode: int, input_mode: int) -> can.Message:
    return _odrive(node, CMD_SET_CONTROLLER_MODE, {"Control_Mode": control_mode, "Input_Mode": input_mode})


def clear_errors(node: int, identify: int = 0) -> can.Message:
    return _odrive(node, CMD_CLEAR_ERRORS, {"Identify": int(identify)})


def estop(node: int) -> can.Message:
    _check_node(node)
    return _message(node << 5 | CMD_ESTOP, b"")


def heartbeat(node: int, axis_error: int, axis_state: int, procedure_result: int = 0,
              trajectory_done: bool | int = False) -> can.Message:
    return _odrive(node, CMD_HEARTBEAT, {"Axis_Error": axis_error, "Axis_State": axis_state,
                                         "Procedure_Result": procedure_result,
                                         "Trajectory_Done_Flag": int(trajectory_done)})


def encoder_estimates(node: int, pos_turns: float, vel_turns_s: float) -> can.Message:
    """Get_Encoder_Estimates: axis-side position (turns) and velocity (turns/s)."""
    return _odrive(node, CMD_GET_ENCODER_ESTIMATES, {"Pos_Estimate": _finite("pos_turns", pos_turns),
                                                     "Vel_Estimate": _finite("vel_turns_s", vel_turns_s)})


# --- our E2E-protected frames --------------------------------------------------------------

def _e2e(name: str, arbitration_id: int, data: dict) -> can.Message:
    msg = DB.get_message_by_name(name)
    data["CRC"] = 0
    payload = bytearray(_encode(msg, data))
    i = _CRC_BYTE[name]
    payload[i] = crc8_p01(arbitration_id, bytes(payload[:i] + payload[i + 1:]))
    return _message(arbitration_id, bytes(payload))


def pose(robot_id: int, x: float, y: float, theta: float, counter: int) -> can.Message:
    """Pose of ``robot_id``: x, y in m (+-262.143), theta in rad (wrapped), counter 0..14."""
    _check_robot(robot_id)
    x = _finite("x", x)
    y = _finite("y", y)
    q = round(wrap_angle(_finite("theta", theta)) / _THETA_LSB)
    if q >= 8192:                     # rounds up to +pi: the same angle as -pi
        q -= 16384
    return _e2e(NAME_POSE, POSE_BASE_ID | robot_id,
                {"Counter": counter, "X": x, "Y": y, "Theta": q * _THETA_LSB})


def robot_status(robot_id: int, mode: int, counter: int, *, done: bool = False,
                 leader_timeout: bool = False, pose_timeout: bool = False,
                 axis_fault: bool = False, torque_saturated: bool = False,
                 loop_time: float = 0.0, overruns: int = 0) -> can.Message:
    """Status of robot process ``robot_id``; loop_time in s (0..0.65535), overruns 0..65535."""
    _check_robot(robot_id)
    return _e2e(NAME_ROBOT_STATUS, STATUS_BASE_ID | robot_id, {
        "Counter": counter, "Mode": mode, "Done": int(done), "Leader_Timeout": int(leader_timeout),
        "Pose_Timeout": int(pose_timeout), "Axis_Fault": int(axis_fault),
        "Torque_Saturated": int(torque_saturated), "Loop_Time": _finite("loop_time", loop_time),
        "Overruns": overruns, "Reserved": 0})


# --- decoding -------------------------------------------------------------------------------

def _lookup(msg: can.Message):
    """-> (Layout, axis node id or robot id); ProtocolError for ids that are not ours."""
    arb = msg.arbitration_id
    if msg.is_extended_id or arb > 0x7FF:
        raise ProtocolError(f"extended id 0x{arb:X} is not ours", "unknown_id")
    if msg.is_remote_frame:
        raise ProtocolError(f"remote frame 0x{arb:03X} not supported", "remote_frame")
    node, cmd = arb >> 5, arb & 0x1F
    if node <= MAX_AXIS_NODE:
        lay = _ODRIVE_LAYOUT.get(cmd)
        if lay is None:
            raise ProtocolError(f"ODrive cmd 0x{cmd:02X} (id 0x{arb:03X}) not supported", "unknown_id")
        return lay, node
    lay = _OURS_LAYOUT.get(node)
    if lay is None or not 1 <= cmd <= MAX_ROBOT_ID:
        raise ProtocolError(f"unknown CAN id 0x{arb:03X}", "unknown_id")
    return lay, cmd


def _check_range(lay: Layout, values: dict) -> dict:
    """Decoded values within the DBC ranges (cantools does not check on decode) -> the
    signals with lower-case names; ProtocolError(out_of_range) otherwise."""
    out = {}
    for name, lname, flt, lo, hi, lo_s, hi_s in lay.checks:
        v = values[name]
        if flt:
            if not math.isfinite(v):
                raise ProtocolError(f"{lay.name}.{name} = {v!r} is not finite", "out_of_range")
        elif (lo is not None and v < lo) or (hi is not None and v > hi):
            raise ProtocolError(f"{lay.name}.{name} = {v!r} outside [{lo_s}, {hi_s}]", "out_of_range")
        out[lname] = v
    return out


def _payload(msg: can.Message, lay: Layout) -> bytes:
    data = msg.data
    data = data if type(data) is bytes else bytes(data)
    if msg.dlc != lay.length or len(data) != lay.length:
        raise ProtocolError(f"{lay.name} (id 0x{msg.arbitration_id:03X}) needs DLC {lay.length}, "
                            f"got DLC {msg.dlc} with {len(data)} data bytes", "wrong_dlc")
    return data


def _decode(lay: Layout, data: bytes) -> dict:
    try:
        values = lay.decode(data)
    except Exception as e:  # a malformed payload must come out as the protocol's error
        raise ProtocolError(f"cannot decode {lay.name}: {e}", "invalid") from None
    return _check_range(lay, values)


def _crc_matches(arb: int, lay: Layout, data: bytes) -> bool:
    i = lay.crc_byte
    return data[i] == crc8_p01(arb, data[:i] + data[i + 1:])


def decode(msg: can.Message, verify_crc: bool = True) -> tuple[str, int, dict]:
    """Decode one frame -> (message name, axis node id or robot id, signals); ProtocolError."""
    lay, ident = _lookup(msg)
    data = _payload(msg, lay)
    if lay.e2e and verify_crc and not _crc_matches(msg.arbitration_id, lay, data):
        raise ProtocolError(f"{lay.name} (id 0x{msg.arbitration_id:03X}) CRC mismatch", "wrong_crc")
    return lay.name, ident, _decode(lay, data)


def crc_ok(msg: can.Message) -> bool:
    """True if an E2E frame's CRC byte matches data id + the other payload bytes."""
    lay, _ = _lookup(msg)
    data = bytes(msg.data)
    if not lay.e2e or len(data) != lay.length:
        return False
    return _crc_matches(msg.arbitration_id, lay, data)


def decode_e2e(msg: can.Message, receiver: E2EReceiver, now: float):
    """Decode one of our E2E frames and classify it with ``receiver`` (one per source).

    Returns (status, name, robot_id, signals); signals is None unless status is OK.  Raises
    ProtocolError for frames that are not E2E frames or are malformed (id, DLC, range)."""
    lay, robot = _lookup(msg)
    if not lay.e2e:
        raise ProtocolError(f"{lay.name} is not an E2E-protected frame", "unknown_id")
    data = _payload(msg, lay)                         # raises wrong_dlc
    if not _crc_matches(msg.arbitration_id, lay, data):
        return receiver.receive(0, False, now), lay.name, robot, None
    sig = _decode(lay, data)
    status = receiver.receive(int(sig["counter"]), True, now)
    return status, lay.name, robot, (sig if status is E2EStatus.OK else None)
