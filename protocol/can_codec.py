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

Raw frames (the loops' path, no ``can.Message``): ``(can_id, dlc, data)``, can_id as in
SocketCAN's ``struct can_frame`` (id | ``CAN_EFF_FLAG`` / ``CAN_RTR_FLAG`` / ``CAN_ERR_FLAG``):
``decode_raw`` / ``decode_e2e_raw`` = ``decode`` / ``decode_e2e``, same errors; ``raw_of`` /
``message_of``.  The loops' cyclic frames built as raw frames: protocol.can_frames.

Constants: ``AXIS_STATE_IDLE = 1``, ``AXIS_STATE_CLOSED_LOOP_CONTROL = 8`` (and the rest of
ODrive's ``AxisState``), ``CONTROL_MODE_TORQUE_CONTROL = 1``, ``INPUT_MODE_PASSTHROUGH = 1``,
``AXIS_ERROR_*`` (ODriveError bits of fw 0.6, e.g. ``AXIS_ERROR_WATCHDOG_TIMER_EXPIRED =
0x01000000``, ``AXIS_ERROR_ESTOP_REQUESTED = 0x02000000``), ``PROCEDURE_RESULT_*``,
``MODE_*`` (robot status), ``CMD_*``, ``POSE_BASE_ID``, ``STATUS_BASE_ID``.
"""

from __future__ import annotations

import math
from functools import partial

import can
from cantools.database.errors import EncodeError

from protocol.can_ids import *  # noqa: F401,F403  (every id, enum and name: importable from here)
from protocol.can_ids import _E2E_NAMES, _ODRIVE, _OURS, _THETA_LSB  # noqa: F401
from protocol.can_layout import (  # noqa: F401
    _CRC_BYTE, _ODRIVE_LAYOUT, _OURS_LAYOUT, LAYOUTS, Layout, crc8_data_id, reference_decode,
    reference_encode,
)
from protocol.e2e import E2EReceiver, E2EStatus
from protocol.errors import ProtocolError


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
    return _message(arbitration_id, e2e_payload(name, arbitration_id, data))


def e2e_payload(name: str, arbitration_id: int, data: dict) -> bytes:
    """The payload of E2E frame ``name``: ``data``'s signals, the CRC over the data id and
    the other bytes in its byte."""
    data["CRC"] = 0
    payload = bytearray(_encode(DB.get_message_by_name(name), data))
    i = _CRC_BYTE[name]
    payload[i] = crc8_data_id(arbitration_id, payload, i)
    return bytes(payload)


def pose(robot_id: int, x: float, y: float, theta: float, counter: int) -> can.Message:
    """Pose of ``robot_id``: x, y in m (+-262.143), theta in rad (wrapped), counter 0..14."""
    _check_robot(robot_id)
    return _message(POSE_BASE_ID | robot_id, pose_payload(robot_id, x, y, theta, counter))


def pose_payload(robot_id: int, x: float, y: float, theta: float, counter: int) -> bytes:
    """The Pose frame's payload (:func:`pose`; ``robot_id`` checked by the caller)."""
    x = _finite("x", x)
    y = _finite("y", y)
    q = round(wrap_angle(_finite("theta", theta)) / _THETA_LSB)
    if q >= 8192:                     # rounds up to +pi: the same angle as -pi
        q -= 16384
    return e2e_payload(NAME_POSE, POSE_BASE_ID | robot_id,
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
    """``_check_range(lay, lay.decode(data))``, compiled (protocol.can_layout)."""
    try:
        return lay.decode_checked(data)
    except ProtocolError:
        raise
    except Exception as e:  # a malformed payload must come out as the protocol's error
        raise ProtocolError(f"cannot decode {lay.name}: {e}", "invalid") from None


def _crc_matches(arb: int, lay: Layout, data: bytes) -> bool:
    """data's CRC byte == crc8_p01(arb, the other bytes) (arb is a standard id here)."""
    return data[lay.crc_byte] == crc8_data_id(arb, data, lay.crc_byte)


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


# --- raw frames (module doc) ----------------------------------------------------------------
CAN_EFF_FLAG, CAN_RTR_FLAG, CAN_ERR_FLAG = 0x80000000, 0x40000000, 0x20000000
CAN_EFF_MASK, CAN_SFF_MASK = 0x1FFFFFFF, 0x7FF


def raw_id(can_id: int) -> int:
    """The arbitration id of a raw frame's can_id (python-can's reading of the flags)."""
    return can_id & (CAN_EFF_MASK if can_id & CAN_EFF_FLAG else CAN_SFF_MASK)


def raw_of(msg: can.Message) -> tuple[int, int, bytes]:
    """A can.Message as a raw frame."""
    return ((msg.arbitration_id | (CAN_EFF_FLAG if msg.is_extended_id else 0)
             | (CAN_RTR_FLAG if msg.is_remote_frame else 0)
             | (CAN_ERR_FLAG if msg.is_error_frame else 0)), msg.dlc, bytes(msg.data))


def message_of(can_id: int, dlc: int, data: bytes) -> can.Message:
    """A raw frame as a can.Message (what a python-can bus would have returned)."""
    return can.Message(arbitration_id=raw_id(can_id), is_extended_id=bool(can_id & CAN_EFF_FLAG),
                       is_remote_frame=bool(can_id & CAN_RTR_FLAG),
                       is_error_frame=bool(can_id & CAN_ERR_FLAG), dlc=dlc, data=data, check=False)


def _lookup_raw(can_id: int):
    """:func:`_lookup` of a raw frame -> (Layout, ident, arbitration id)."""
    arb = raw_id(can_id)
    if can_id & CAN_EFF_FLAG:
        raise ProtocolError(f"extended id 0x{arb:X} is not ours", "unknown_id")
    if can_id & CAN_RTR_FLAG:
        raise ProtocolError(f"remote frame 0x{arb:03X} not supported", "remote_frame")
    node, cmd = arb >> 5, arb & 0x1F
    if node <= MAX_AXIS_NODE:
        lay = _ODRIVE_LAYOUT.get(cmd)
        if lay is None:
            raise ProtocolError(f"ODrive cmd 0x{cmd:02X} (id 0x{arb:03X}) not supported", "unknown_id")
        return lay, node, arb
    lay = _OURS_LAYOUT.get(node)
    if lay is None or not 1 <= cmd <= MAX_ROBOT_ID:
        raise ProtocolError(f"unknown CAN id 0x{arb:03X}", "unknown_id")
    return lay, cmd, arb


def _payload_raw(arb: int, dlc: int, data, lay: Layout) -> bytes:
    if dlc != lay.length or len(data) != lay.length:
        raise ProtocolError(f"{lay.name} (id 0x{arb:03X}) needs DLC {lay.length}, "
                            f"got DLC {dlc} with {len(data)} data bytes", "wrong_dlc")
    return data if type(data) is bytes else bytes(data)


def decode_raw(can_id: int, dlc: int, data: bytes, verify_crc: bool = True) -> tuple[str, int, dict]:
    """:func:`decode` of a raw frame."""
    lay, ident, arb = _lookup_raw(can_id)
    data = _payload_raw(arb, dlc, data, lay)
    if lay.e2e and verify_crc and not _crc_matches(arb, lay, data):
        raise ProtocolError(f"{lay.name} (id 0x{arb:03X}) CRC mismatch", "wrong_crc")
    return lay.name, ident, _decode(lay, data)


def raw_decoders(can_ids) -> dict[int, tuple[str, int, int, object]]:
    """can_id -> (name, ident, length, decode) of plain (not E2E) data frames the DBC knows,
    for a receiver's hot path: ``decode(data)`` of a payload of exactly ``length`` bytes
    is :func:`decode_raw`'s signals (or its ProtocolError); any other frame, or length,
    goes through :func:`decode_raw`, which names what is wrong."""
    out = {}
    for can_id in can_ids:
        lay, ident, _ = _lookup_raw(can_id)
        if not lay.e2e:
            out[can_id] = (lay.name, ident, lay.length, partial(_decode, lay))
    return out


def decode_e2e_raw(can_id: int, dlc: int, data: bytes, receiver: E2EReceiver, now: float):
    """:func:`decode_e2e` of a raw frame."""
    lay, robot, arb = _lookup_raw(can_id)
    if not lay.e2e:
        raise ProtocolError(f"{lay.name} is not an E2E-protected frame", "unknown_id")
    data = _payload_raw(arb, dlc, data, lay)
    if not _crc_matches(arb, lay, data):
        return receiver.receive(0, False, now), lay.name, robot, None
    sig = _decode(lay, data)
    status = receiver.receive(int(sig["counter"]), True, now)
    return status, lay.name, robot, (sig if status is E2EStatus.OK else None)
