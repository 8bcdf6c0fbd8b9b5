"""The robot's own pose publish (agents.poses.own_pose): the constructor's checks folded into
one chain of comparisons; what it builds must encode to the bytes Pose(...) encodes, and
anything the constructor refuses it must refuse the same way."""
import math
import random

import numpy as np

from agents.poses import own_pose
from formation.core.agent import State
from protocol.errors import ProtocolError
from protocol.messages import Pose
from protocol.payload import MAX_POS, MAX_THETA, MAX_V, MAX_W, MODES


def outcome(fn):
    try:
        return ("ok", fn().encode())
    except ProtocolError as e:
        return ("error", e.kind, str(e))


EDGE = [0.0, -0.0, 1.5, MAX_POS, -MAX_POS, MAX_POS * (1 + 1e-15), MAX_THETA, MAX_THETA + 1, MAX_V,
        MAX_W, 1e300, float("nan"), float("inf"), -float("inf"), 5e-324]


def test_own_pose_encodes_as_the_constructor_and_refuses_what_it_refuses():
    rng = random.Random(14)
    seen = set()
    for i in range(6000):
        n = 7 if rng.random() < 0.5 else 5            # with a frame (fth, fom) or without
        vals = [rng.choice(EDGE) if rng.random() < 0.15 else rng.uniform(-10, 10) for _ in range(n)]
        if rng.random() < 0.1:
            vals[rng.randrange(n)] = np.float64(vals[0])
        if rng.random() < 0.05:
            vals[rng.randrange(n)] = rng.choice((3, True, "1.0", None))
        rid = rng.choice((0, 2, 27, -1, 2**31, True, 2.0)) if rng.random() < 0.1 else 2
        seq = rng.choice((0, -1, 2**64, 7.0)) if rng.random() < 0.05 else rng.randrange(10**9)
        stamp = rng.choice((0.0, -1.0, 1e11, 5, float("nan"))) if rng.random() < 0.05 else rng.uniform(0, 1e4)
        mode = rng.choice(MODES + ("bogus", 3)) if rng.random() < 0.2 else "run"
        own, frame = State(*vals[:5]), (tuple(vals[5:]) or None)
        want = outcome(lambda: Pose(rid, seq, stamp, *vals[:5], mode, *vals[5:]))
        got = outcome(lambda: own_pose(rid, seq, stamp, own, mode, frame))
        assert got == want, (rid, seq, stamp, vals, mode)
        seen.add(want[0] if want[0] == "ok" else want[1])
    assert seen >= {"ok", "out_of_range", "not_finite", "bad_schema"}


def test_own_pose_is_a_plain_pose():
    p = own_pose(3, 9, 1.25, State(1.0, np.float64(2.0), 0.5, 0.1, -0.2), "hold")
    assert p == Pose(3, 9, 1.25, 1.0, 2.0, 0.5, 0.1, -0.2, "hold")
    assert type(p.y) is float and p.state == (1.0, 2.0, 0.5, 0.1, -0.2)
    assert Pose.decode(p.encode()) == p and not math.isnan(p.x)
    assert p.frame == (0.5, -0.2)
    f = own_pose(3, 9, 1.25, State(1.0, 2.0, 0.5, 0.1, -0.2), "run", (np.float64(-3.0), 0.4))
    assert f == Pose(3, 9, 1.25, 1.0, 2.0, 0.5, 0.1, -0.2, "run", -3.0, 0.4)
    assert type(f.frame_theta) is float and Pose.decode(f.encode()).frame == (-3.0, 0.4)
