"""The loops' cyclic frames as raw frames ``(can_id, dlc, data)`` (protocol.can_codec): the
robot's two Set_Input_Torque a tick, the plant's sensor burst a robot a tick (two
Get_Encoder_Estimates and the Pose fix).

The bytes are can_codec's encoders' (``set_input_torque``, ``encoder_estimates``, ``pose``),
with the nodes checked once per robot instead of once per frame and no ``can.Message``;
a float signal that is plain IEEE-754 in the DBC (no scaling, no range) is packed with
``struct``, checked at import against the DBC's layout, else by the general encoder.
"""
from __future__ import annotations

import struct

from protocol import can_codec as cc
from protocol.can_layout import LAYOUTS
from protocol.errors import ProtocolError


def _float_pack(name: str):
    """``pack(*values) -> payload`` of message ``name`` if its signals are float32 fields
    back to back from bit 0 with no scaling or range, in the DBC's order; else None."""
    lay = LAYOUTS[name]
    for k, (_, start, length, _, _, flt, conv, lo, hi) in enumerate(lay.signals):
        if not (flt and length == 32 and start == 32 * k and lo is None and hi is None
                and conv.scale == 1 and conv.offset == 0):
            return None
    if lay.length != 4 * len(lay.signals):
        return None
    return struct.Struct("<" + "f" * len(lay.signals)).pack


def _packer(name: str):
    fast = _float_pack(name)
    if fast is not None:
        return fast
    names = [s[0] for s in LAYOUTS[name].signals]
    return lambda *v: cc._encode(LAYOUTS[name], dict(zip(names, v)))


_TORQUE = _packer(cc.NAME_SET_INPUT_TORQUE)
_ENCODER = _packer(cc.NAME_ENCODER_ESTIMATES)


def _packed(pack, name: str, *values) -> bytes:
    try:
        return pack(*values)
    except (struct.error, OverflowError) as e:
        raise ProtocolError(f"cannot encode {name}: {e}", "out_of_range") from None


class TorqueFrames:
    """The tick's two Set_Input_Torque frames of a robot's (right, left) nodes, checked once:
    ``frames(tau_right, tau_left)`` (axis-side N*m) -> [(can_id, dlc, data)] x 2, the bytes
    of ``set_input_torque``; ProtocolError(out_of_range) for a non-finite value."""

    def __init__(self, right: int, left: int):
        cc._check_node(right)
        cc._check_node(left)
        self.ids = (right << 5 | cc.CMD_SET_INPUT_TORQUE, left << 5 | cc.CMD_SET_INPUT_TORQUE)

    def frames(self, tau_right: float, tau_left: float) -> list:
        name = cc.NAME_SET_INPUT_TORQUE
        dr = _packed(_TORQUE, name, cc._finite("torque", tau_right))
        dl = _packed(_TORQUE, name, cc._finite("torque", tau_left))
        return [(self.ids[0], 4, dr), (self.ids[1], 4, dl)]


class SensorFrames:
    """One robot's sensor burst of a tick, its nodes checked once: ``encoders(axes)`` -> a
    Get_Encoder_Estimates per ``(node, pos_turns, vel_turns_s)`` of ``axes``, in that order;
    ``fix(x, y, theta, counter)`` -> the Pose frame (the bytes of ``encoder_estimates`` and
    ``pose``; ProtocolError as those raise it)."""

    def __init__(self, robot_id: int, nodes):
        cc._check_robot(robot_id)
        for n in nodes:
            cc._check_node(n)
        self.robot_id = robot_id
        self.pose_id = cc.POSE_BASE_ID | robot_id
        self.enc_ids = {n: n << 5 | cc.CMD_GET_ENCODER_ESTIMATES for n in nodes}

    def encoders(self, axes) -> list:
        name, ids = cc.NAME_ENCODER_ESTIMATES, self.enc_ids
        return [(ids[node], 8, _packed(_ENCODER, name, cc._finite("pos_turns", pos),
                                       cc._finite("vel_turns_s", vel)))
                for node, pos, vel in axes]

    def fix(self, x: float, y: float, theta: float, counter: int) -> tuple:
        return (self.pose_id, 8, cc.pose_payload(self.robot_id, x, y, theta, counter))
