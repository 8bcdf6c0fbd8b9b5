"""CAN codec: golden frames from the ODrive CANSimple docs (fw 0.6.10), round trips, ranges."""

import math
import struct

import can
import pytest
from hypothesis import given, settings, strategies as st

from protocol import can_codec as c
from protocol.errors import ProtocolError

SETTINGS = settings(max_examples=200, deadline=None, derandomize=True)
f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
u32 = st.integers(0, 2**32 - 1)
node = st.integers(0, c.MAX_AXIS_NODE)
robot = st.integers(1, c.MAX_ROBOT_ID)
counter = st.integers(0, 14)


# --- golden frames, hand-computed from the ODrive CAN protocol table -------------------------
# id = node << 5 | cmd; little-endian; float32 per IEEE-754 (1.5 = 0x3FC00000).
GOLDEN = [
    (c.set_input_torque(3, 1.5), 0x06E, "0000c03f"),
    (c.set_input_torque(2, -1.0), 0x04E, "000080bf"),
    (c.set_axis_state(3, c.AXIS_STATE_CLOSED_LOOP_CONTROL), 0x067, "08000000"),
    (c.set_axis_state(2, c.AXIS_STATE_IDLE), 0x047, "01000000"),
    (c.set_controller_mode(5, c.CONTROL_MODE_TORQUE_CONTROL, c.INPUT_MODE_PASSTHROUGH), 0x0AB,
     "0100000001000000"),
    (c.clear_errors(4), 0x098, "00"),
    (c.estop(6), 0x0C2, ""),
    (c.heartbeat(3, c.AXIS_ERROR_WATCHDOG_TIMER_EXPIRED, c.AXIS_STATE_IDLE, 0, True), 0x061,
     "0000000101000100"),
    (c.heartbeat(7, 0, c.AXIS_STATE_CLOSED_LOOP_CONTROL, c.PROCEDURE_RESULT_SUCCESS, False), 0x0E1,
     "0000000008000000"),
    (c.encoder_estimates(3, 1.0, -2.0), 0x069, "0000803f000000c0"),
]


@pytest.mark.parametrize("msg,arb,hexdata", GOLDEN)
def test_golden_frames(msg, arb, hexdata):
    assert msg.arbitration_id == arb
    assert not msg.is_extended_id
    assert msg.data.hex() == hexdata
    assert msg.dlc == len(hexdata) // 2


def test_odrive_constants_match_fw_0_6():
    assert (c.AXIS_STATE_IDLE, c.AXIS_STATE_CLOSED_LOOP_CONTROL) == (1, 8)
    assert c.CONTROL_MODE_TORQUE_CONTROL == 1 and c.INPUT_MODE_PASSTHROUGH == 1
    assert c.AXIS_ERROR_WATCHDOG_TIMER_EXPIRED == 0x01000000
    assert c.AXIS_ERROR_ESTOP_REQUESTED == 0x02000000
    assert (c.CMD_HEARTBEAT, c.CMD_ESTOP, c.CMD_SET_AXIS_STATE, c.CMD_GET_ENCODER_ESTIMATES,
            c.CMD_SET_CONTROLLER_MODE, c.CMD_SET_INPUT_TORQUE, c.CMD_CLEAR_ERRORS) == \
        (0x01, 0x02, 0x07, 0x09, 0x0B, 0x0E, 0x18)
    assert f"firmware v{c.ODRIVE_FIRMWARE}" in open(c.DBC_PATH).read()
    assert f"firmware v{c.ODRIVE_FIRMWARE}" in c.__doc__


def test_golden_decode():
    name, n, sig = c.decode(can.Message(arbitration_id=0x6E, data=bytes.fromhex("0000c03f"),
                                        is_extended_id=False))
    assert (name, n, sig) == (c.NAME_SET_INPUT_TORQUE, 3, {"input_torque": 1.5})


# --- node ids and signs -----------------------------------------------------------------------

def test_axis_nodes_unique_and_clear_of_our_ids():
    seen = {}
    for r in range(1, c.MAX_ROBOT_ID + 1):
        left, right = c.axis_nodes(r)
        assert (left, right) == (2 * r, 2 * r + 1)
        assert c.node_role(left) == (r, "left") and c.node_role(right) == (r, "right")
        ids = [n << 5 | cmd for n in (left, right) for cmd in range(32)]
        ids += [c.POSE_BASE_ID | r, c.STATUS_BASE_ID | r]
        for i in ids:
            assert i not in seen, f"id 0x{i:03X} of robot {r} collides with robot {seen[i]}"
            seen[i] = r
    assert max(seen) <= 0x7FF
    with pytest.raises(ProtocolError):
        c.axis_nodes(c.MAX_ROBOT_ID + 1)
    with pytest.raises(ProtocolError):
        c.axis_nodes(0)


def test_wheel_signs():
    assert c.WHEEL_SIGN == {"left": -1, "right": +1}
    assert c.wheel_to_axis("left", 0.5) == -0.5 and c.wheel_to_axis("right", 0.5) == 0.5
    assert c.axis_to_wheel("left", c.wheel_to_axis("left", 0.25)) == 0.25


# --- round trips ------------------------------------------------------------------------------

def _rt(msg):
    return c.decode(msg)


@SETTINGS
@given(node, f32)
def test_roundtrip_set_input_torque(n, t):
    assert _rt(c.set_input_torque(n, t)) == (c.NAME_SET_INPUT_TORQUE, n, {"input_torque": t})


@SETTINGS
@given(node, u32)
def test_roundtrip_set_axis_state(n, s):
    assert _rt(c.set_axis_state(n, s)) == (c.NAME_SET_AXIS_STATE, n, {"axis_requested_state": s})


@SETTINGS
@given(node, u32, u32)
def test_roundtrip_set_controller_mode(n, cm, im):
    assert _rt(c.set_controller_mode(n, cm, im)) == \
        (c.NAME_SET_CONTROLLER_MODE, n, {"control_mode": cm, "input_mode": im})


@SETTINGS
@given(node, st.integers(0, 1))
def test_roundtrip_clear_errors_estop(n, ident):
    assert _rt(c.clear_errors(n, ident)) == (c.NAME_CLEAR_ERRORS, n, {"identify": ident})
    assert _rt(c.estop(n)) == (c.NAME_ESTOP, n, {})


@SETTINGS
@given(node, u32, st.integers(0, 255), st.integers(0, 255), st.booleans())
def test_roundtrip_heartbeat(n, err, state, proc, done):
    assert _rt(c.heartbeat(n, err, state, proc, done)) == (c.NAME_HEARTBEAT, n, {
        "axis_error": err, "axis_state": state, "procedure_result": proc,
        "trajectory_done_flag": int(done)})


@SETTINGS
@given(node, f32, f32)
def test_roundtrip_encoder_estimates(n, p, v):
    assert _rt(c.encoder_estimates(n, p, v)) == \
        (c.NAME_ENCODER_ESTIMATES, n, {"pos_estimate": p, "vel_estimate": v})


@SETTINGS
@given(robot, st.floats(-262.143, 262.143), st.floats(-262.143, 262.143),
       st.floats(-50.0, 50.0), counter)
def test_roundtrip_pose(r, x, y, th, k):
    name, rid, sig = _rt(c.pose(r, x, y, th, k))
    assert (name, rid, sig["counter"]) == (c.NAME_POSE, r, k)
    assert abs(sig["x"] - x) <= 0.0005 + 1e-9 and abs(sig["y"] - y) <= 0.0005 + 1e-9
    lsb = 2 * math.pi / 16384
    err = abs(c.wrap_angle(sig["theta"] - th + math.pi) - math.pi)   # distance on the circle
    assert min(err, 2 * math.pi - err) <= lsb / 2 + 1e-9
    assert -math.pi - 1e-12 <= sig["theta"] < math.pi


@SETTINGS
@given(robot, st.integers(0, 5), counter, st.booleans(), st.booleans(), st.booleans(),
       st.booleans(), st.booleans(), st.floats(0, 0.65535), st.integers(0, 65535))
def test_roundtrip_robot_status(r, mode, k, d, lt, pt, af, ts, loop, ov):
    name, rid, sig = _rt(c.robot_status(r, mode, k, done=d, leader_timeout=lt, pose_timeout=pt,
                                        axis_fault=af, torque_saturated=ts, loop_time=loop,
                                        overruns=ov))
    assert (name, rid) == (c.NAME_ROBOT_STATUS, r)
    assert sig["mode"] == mode and sig["counter"] == k and sig["overruns"] == ov
    assert (sig["done"], sig["leader_timeout"], sig["pose_timeout"], sig["axis_fault"],
            sig["torque_saturated"]) == tuple(map(int, (d, lt, pt, af, ts)))
    assert abs(sig["loop_time"] - loop) <= 5e-6 + 1e-12


def test_pose_theta_wraps_to_minus_pi():
    for th in (math.pi, -math.pi, 3 * math.pi, math.pi - 1e-6):
        assert c.decode(c.pose(1, 0, 0, th, 0))[2]["theta"] == pytest.approx(-math.pi)
    assert c.decode(c.pose(1, 0, 0, 2 * math.pi + 0.1, 0))[2]["theta"] == pytest.approx(0.1, abs=2e-4)


# --- fuzz: random frames raise only ProtocolError ---------------------------------------------

@settings(max_examples=1500, deadline=None, derandomize=True)
@given(st.integers(0, 0x7FF), st.binary(max_size=8), st.booleans(), st.booleans())
def test_random_frames_raise_only_protocol_error(arb, data, ext, rtr):
    msg = can.Message(arbitration_id=arb, data=data, is_extended_id=ext, is_remote_frame=rtr,
                      dlc=len(data), check=False)
    try:
        name, ident, sig = c.decode(msg)
    except ProtocolError as e:
        assert e.kind in {"unknown_id", "remote_frame", "wrong_dlc", "out_of_range", "wrong_crc",
                          "invalid"}
        return
    assert isinstance(sig, dict)


@settings(max_examples=500, deadline=None, derandomize=True)
@given(st.sampled_from([c.POSE_BASE_ID | 1, c.STATUS_BASE_ID | 2, 0x069, 0x061]), st.binary(min_size=8, max_size=8))
def test_random_payloads_of_known_ids(arb, data):
    msg = can.Message(arbitration_id=arb, data=data, is_extended_id=False)
    try:
        c.decode(msg)
    except ProtocolError:
        pass


# --- errors with kinds --------------------------------------------------------------------------

@pytest.mark.parametrize("make", [
    lambda: c.pose(1, 262.2, 0, 0, 0),
    lambda: c.pose(1, 0, -300, 0, 0),
    lambda: c.pose(1, 0, 0, 0, 15),
    lambda: c.pose(1, math.nan, 0, 0, 0),
    lambda: c.pose(0, 0, 0, 0, 0),
    lambda: c.pose(28, 0, 0, 0, 0),
    lambda: c.robot_status(1, 6, 0),
    lambda: c.robot_status(1, 0, 0, loop_time=0.7),
    lambda: c.robot_status(1, 0, 0, overruns=65536),
    lambda: c.set_input_torque(3, math.inf),
    lambda: c.set_input_torque(3, 1e39),
    lambda: c.set_input_torque(56, 0.0),
    lambda: c.set_axis_state(3, -1),
    lambda: c.set_axis_state(3, 2**32),
    lambda: c.heartbeat(3, 0, 256),
    lambda: c.encoder_estimates(3, math.nan, 0.0),
])
def test_encode_out_of_range_raises(make):
    with pytest.raises(ProtocolError) as e:
        make()
    assert e.value.kind == "out_of_range"


def _with_crc(arb, payload7):
    from protocol.e2e import crc8_p01
    return can.Message(arbitration_id=arb, data=bytes([crc8_p01(arb, payload7)]) + payload7,
                       is_extended_id=False)


def test_decoded_out_of_range_rejected():
    # counter 15 (invalid in profile 1) with a valid CRC
    good = c.pose(1, 1.0, 2.0, 0.5, 3)
    bad = bytearray(good.data)
    bad[1] = (bad[1] & 0xF0) | 0x0F
    with pytest.raises(ProtocolError) as e:
        c.decode(_with_crc(good.arbitration_id, bytes(bad[1:])))
    assert e.value.kind == "out_of_range"
    # robot status mode 7
    st_ = bytearray(c.robot_status(2, 0, 0).data)
    st_[1] = (st_[1] & 0x0F) | 0x70
    with pytest.raises(ProtocolError) as e:
        c.decode(_with_crc(c.STATUS_BASE_ID | 2, bytes(st_[1:])))
    assert e.value.kind == "out_of_range"
    # Trajectory_Done_Flag is a u8 holding 0/1
    with pytest.raises(ProtocolError) as e:
        c.decode(can.Message(arbitration_id=0x061, data=bytes.fromhex("0000000001000200"), is_extended_id=False))
    assert e.value.kind == "out_of_range"
    # NaN encoder estimate
    nan = struct.pack("<ff", math.nan, 0.0)
    with pytest.raises(ProtocolError) as e:
        c.decode(can.Message(arbitration_id=0x069, data=nan, is_extended_id=False))
    assert e.value.kind == "out_of_range"


@pytest.mark.parametrize("msg,kind", [
    (can.Message(arbitration_id=0x06E, data=b"\0\0\xc0\x3f\0\0\0\0", is_extended_id=False), "wrong_dlc"),
    (can.Message(arbitration_id=0x069, data=b"\0" * 4, is_extended_id=False), "wrong_dlc"),
    (can.Message(arbitration_id=0x06D, data=b"\0" * 8, is_extended_id=False), "unknown_id"),   # Set_Input_Vel
    (can.Message(arbitration_id=0x7E0, data=b"\0" * 8, is_extended_id=False), "unknown_id"),
    (can.Message(arbitration_id=0x700, data=b"\0" * 8, is_extended_id=False), "unknown_id"),   # robot 0
    (can.Message(arbitration_id=0x06E, data=b"\0" * 4, is_extended_id=True), "unknown_id"),
    (can.Message(arbitration_id=0x069, is_remote_frame=True, dlc=8, is_extended_id=False), "remote_frame"),
])
def test_decode_error_kinds(msg, kind):
    with pytest.raises(ProtocolError) as e:
        c.decode(msg)
    assert e.value.kind == kind


def test_wrong_crc_detected_on_any_single_bit_flip():
    msg = c.pose(4, 12.5, -3.25, 1.0, 9)
    for bit in range(64):
        data = bytearray(msg.data)
        data[bit // 8] ^= 1 << (bit % 8)
        with pytest.raises(ProtocolError) as e:
            c.decode(can.Message(arbitration_id=msg.arbitration_id, data=bytes(data), is_extended_id=False))
        assert e.value.kind in {"wrong_crc", "out_of_range"}
    # the same payload under another robot's id fails the CRC (data id = arbitration id)
    with pytest.raises(ProtocolError) as e:
        c.decode(can.Message(arbitration_id=c.POSE_BASE_ID | 5, data=msg.data, is_extended_id=False))
    assert e.value.kind == "wrong_crc"


# --- the compiled codec (can_codec.Layout) equals cantools' own, byte for byte ----------------
NAMES = sorted(c.LAYOUTS)
_num = st.one_of(st.integers(-2**40, 2**40), st.floats(allow_nan=False, allow_infinity=False),
                 st.floats(width=32, allow_nan=False, allow_infinity=False))


def _values(draw, name, wild):
    """Signal values for message ``name``: within the DBC range, or anything numeric."""
    out = {}
    for sig in c.DB.get_message_by_name(name).signals:
        if wild and draw(st.booleans()):
            out[sig.name] = draw(_num)
        elif sig.is_float:
            out[sig.name] = draw(st.floats(width=32, allow_nan=False, allow_infinity=False))
        else:
            lo = sig.minimum if sig.minimum is not None else (-(2 ** (sig.length - 1)) if sig.is_signed else 0)
            hi = sig.maximum if sig.maximum is not None else (2 ** (sig.length - 1) - 1 if sig.is_signed else 2 ** sig.length - 1)
            raw = draw(st.integers(round((lo - sig.offset) / sig.scale), round((hi - sig.offset) / sig.scale)))
            out[sig.name] = raw * sig.scale + sig.offset if sig.scale != 1 else raw
    return out


@st.composite
def signal_values(draw, wild=False):
    name = draw(st.sampled_from(NAMES))
    return name, _values(draw, name, wild)


RAISED = "raised"


def _outcome(f, *a):
    try:
        return f(*a)
    except Exception:                     # cantools: EncodeError, bitstruct/struct errors, ...
        return RAISED                     # (any exception: can_codec maps it to ProtocolError)


@SETTINGS
@given(signal_values())
def test_layout_encodes_like_cantools_within_range(nv):
    name, values = nv
    assert c.LAYOUTS[name].encode(values) == c.reference_encode(name, values)


@settings(max_examples=600, deadline=None, derandomize=True)
@given(signal_values(wild=True))
def test_layout_accepts_and_rejects_what_cantools_does(nv):
    name, values = nv
    ours = _outcome(c.LAYOUTS[name].encode, values)
    theirs = _outcome(c.reference_encode, name, values)
    if isinstance(theirs, bytes) and not isinstance(ours, bytes):
        # the one difference: a float beyond float32's range, which cantools rounds to inf
        assert any(v != v or math.isinf(v) for v in c.reference_decode(name, theirs).values()), \
            (name, values, ours)
    elif isinstance(theirs, bytes):
        assert ours == theirs
    else:
        assert not isinstance(ours, bytes), (name, values, ours)


@settings(max_examples=600, deadline=None, derandomize=True)
@given(st.sampled_from(NAMES), st.data())
def test_layout_decodes_like_cantools(name, data):
    lay = c.LAYOUTS[name]
    payload = data.draw(st.binary(min_size=lay.length, max_size=lay.length))
    ours, theirs = lay.decode(payload), c.reference_decode(name, payload)
    assert ours.keys() == theirs.keys()
    for k in ours:                              # NaN payloads: compare the bit patterns
        a, b = ours[k], theirs[k]
        assert (a == b and type(a) is type(b)) or (a != a and b != b), (k, a, b)


def test_layout_rejects_missing_and_unknown_signals():
    for bad in ({}, {"Input_Torque": 1.0, "Extra": 0}):
        with pytest.raises(ProtocolError):
            c._encode(c.DB.get_message_by_name("Set_Input_Torque"), bad)
