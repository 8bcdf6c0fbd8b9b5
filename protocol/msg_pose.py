"""The pose message (protocol.messages): one robot's estimated state every control tick."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

from protocol.payload import (MAX_PAYLOAD, MAX_POS, MAX_ROBOT_ID, MAX_SEQ, MAX_THETA, MAX_TIME,
                              MAX_V, MAX_W, SCHEMA_VERSION, _MODE_SET, _POSE_KEYS, _Message,
                              _ZBytes, _float, _int, _mode, _new, _unpackb, payload_bytes)


@dataclass(frozen=True)
class Pose(_Message):
    """One robot's estimated state, published every control tick on ``pose_key``."""

    robot_id: int
    seq: int
    stamp: float
    x: float
    y: float
    theta: float
    v: float
    w: float
    mode: str
    # the frame this robot's followers turn their slots with (formation.core.agent
    # Agent.step ``frame``): on the wire in every pose; None here means the robot's own
    # heading and turn rate (a leader's, or a follower's that hands no frame on)
    frame_theta: float | None = None
    frame_w: float | None = None

    KIND: ClassVar[str] = "pose"
    _fields: ClassVar[frozenset[str]] = frozenset({"id", "x", "y", "th", "vel", "om", "mode",
                                                          "fth", "fom"})

    def __post_init__(self) -> None:
        self._check_header()
        s = object.__setattr__
        s(self, "robot_id", _int("id", self.robot_id, 0, MAX_ROBOT_ID))
        s(self, "x", _float("x", self.x, -MAX_POS, MAX_POS))
        s(self, "y", _float("y", self.y, -MAX_POS, MAX_POS))
        s(self, "theta", _float("th", self.theta, -MAX_THETA, MAX_THETA))
        s(self, "v", _float("vel", self.v, -MAX_V, MAX_V))
        s(self, "w", _float("om", self.w, -MAX_W, MAX_W))
        s(self, "mode", _mode(self.mode))
        fth, fom = self.frame_theta, self.frame_w
        s(self, "frame_theta",
          self.theta if fth is None else _float("fth", fth, -MAX_THETA, MAX_THETA))
        s(self, "frame_w", self.w if fom is None else _float("fom", fom, -MAX_W, MAX_W))

    def _body(self) -> dict:
        return {"id": self.robot_id, "x": self.x, "y": self.y, "th": self.theta,
                "vel": self.v, "om": self.w, "mode": self.mode,
                "fth": self.frame_theta, "fom": self.frame_w}

    @classmethod
    def _from(cls, d: dict) -> "Pose":
        return cls(robot_id=d["id"], seq=d["seq"], stamp=d["ts"], x=d["x"], y=d["y"],
                   theta=d["th"], v=d["vel"], w=d["om"], mode=d["mode"],
                   # checked here: nil on the wire is no frame, not "our own heading"
                   frame_theta=_float("fth", d["fth"], -MAX_THETA, MAX_THETA),
                   frame_w=_float("fom", d["fom"], -MAX_W, MAX_W))

    @property
    def state(self) -> tuple[float, float, float, float, float]:
        """(x, y, theta, v, w), e.g. ``State(*pose.state)``."""
        return (self.x, self.y, self.theta, self.v, self.w)

    @property
    def frame(self) -> tuple[float, float]:
        """(heading, turn rate) of the frame this robot's followers turn their slots with."""
        return (self.frame_theta, self.frame_w)

    @classmethod
    def decode(cls, data: Any) -> "Pose":
        """Decode and validate; raises only ProtocolError.  Every robot decodes its
        leader's pose 100 times a second (issue 14): a pose that is plainly valid (the
        exact keys, floats in range, a known mode) is checked in one pass and built
        without the constructor's re-validation; anything else goes the general way,
        which names what is wrong."""
        try:
            b = data if type(data) is bytes else (
                data.to_bytes() if type(data) is _ZBytes else payload_bytes(data))
            if len(b) <= MAX_PAYLOAD:
                d = _unpackb(b, raw=False, strict_map_key=False)
                if type(d) is dict and d.keys() == _POSE_KEYS and d["v"] == SCHEMA_VERSION \
                        and type(d["v"]) is int and d["k"] == "pose":
                    rid, seq, ts = d["id"], d["seq"], d["ts"]
                    x, y, th, vel, om = d["x"], d["y"], d["th"], d["vel"], d["om"]
                    mode, fth, fom = d["mode"], d["fth"], d["fom"]
                    if (type(rid) is int and 0 <= rid <= MAX_ROBOT_ID
                            and type(seq) is int and 0 <= seq <= MAX_SEQ
                            and type(ts) is float and 0.0 <= ts <= MAX_TIME
                            and type(x) is float and -MAX_POS <= x <= MAX_POS
                            and type(y) is float and -MAX_POS <= y <= MAX_POS
                            and type(th) is float and -MAX_THETA <= th <= MAX_THETA
                            and type(vel) is float and -MAX_V <= vel <= MAX_V
                            and type(om) is float and -MAX_W <= om <= MAX_W
                            and type(fth) is float and -MAX_THETA <= fth <= MAX_THETA
                            and type(fom) is float and -MAX_W <= fom <= MAX_W
                            and type(mode) is str and mode in _MODE_SET):
                        p = _new(cls)
                        p.__dict__.update(robot_id=rid, seq=seq, stamp=ts, x=x, y=y, theta=th,
                                          v=vel, w=om, mode=mode, frame_theta=fth,
                                          frame_w=fom)
                        return p
        except Exception:                 # the general path below says what is wrong
            pass
        return super().decode(data)
