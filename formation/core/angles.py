"""The one angle-wrapping rule of the project (the simulator, the processes, the merge of a
launch's records); protocol/can_codec.py keeps the same expression for the wire's
quantisation because protocol imports nothing of ours (tests/core/test_angles.py holds
the two equal)."""
from __future__ import annotations

import math

_PI = math.pi
_TWO_PI = 2.0 * math.pi


def wrap(a):
    """An angle (a float, or a numpy array elementwise) wrapped to [-pi, pi)."""
    return (a + _PI) % _TWO_PI - _PI
