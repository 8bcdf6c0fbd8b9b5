"""Issue 15: one angle-wrapping rule (formation.core.angles) and one end rule
(formation.core.end_rule), the same for floats and arrays, the simulator and the merge."""
import math

import numpy as np

from formation.core.angles import wrap
from formation.core.end_rule import EndRule, settled_tick
from formation.metrics import wrap_angle
from protocol.can_codec import wrap_angle as wire_wrap

SAMPLES = [0.0, math.pi, -math.pi, 3 * math.pi, -3 * math.pi, 1e-12, 7.5, -7.5, 100.25, -1e6 / 3]


def test_wrap_range_and_scalar_equals_array():
    a = np.array(SAMPLES)
    w = wrap(a)
    assert np.all((w >= -math.pi) & (w < math.pi))
    assert [wrap(x) for x in SAMPLES] == w.tolist()          # bit for bit
    assert wrap(math.pi) == -math.pi and wrap(-math.pi) == -math.pi


def test_protocol_copy_is_the_same_rule():
    # protocol imports nothing of the project, so the codec keeps its own copy
    assert [wire_wrap(x) for x in SAMPLES] == [wrap(x) for x in SAMPLES]


def test_metrics_wrap_is_half_open_the_other_way():
    assert wrap_angle(-math.pi) == math.pi
    assert wrap_angle(np.array(SAMPLES[5:])).tolist() == wrap(np.array(SAMPLES[5:])).tolist()


def test_end_rule_counts_ticks():
    rate = 100
    done = [False] * 5 + [True] * 100 + [False] + [True] * 101
    # 100 done ticks after the first done one: k - k0 = 100 at the 101st
    assert settled_tick(done, rate) == 106 + 100
    assert settled_tick([True] * 100, rate) is None
    assert settled_tick([True] * 101, rate) == 100


def test_end_rule_with_sparse_ticks_and_margin():
    rule = EndRule(100, extra=1.0)                 # the launcher: truth at 10 Hz, 1 s margin
    out = [rule.update(k, True) for k in range(0, 200, 10)] + [rule.update(200, True)]
    assert out.index(True) == 20                   # k = 200: 2 s after the first done sample
    assert not rule.update(210, False)
    assert rule.since is None
