"""msgpack payloads: property-based round trips and hostile-input decoding."""

import math

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from protocol import messages as m
from protocol.errors import ProtocolError

KINDS = {"not_msgpack", "bad_schema", "bad_version", "not_finite", "out_of_range"}
CLASSES = (m.Pose, m.Status, m.Obstacles, m.Truth)


def fl(bound):
    return st.floats(-bound, bound, allow_nan=False, allow_infinity=False)


def nonneg(bound):
    return st.floats(0.0, bound, allow_nan=False, allow_infinity=False)


seqs = st.integers(0, m.MAX_SEQ)
stamps = nonneg(m.MAX_TIME)
ids = st.integers(0, m.MAX_ROBOT_ID)
modes = st.sampled_from(m.MODES)
xy = st.tuples(fl(m.MAX_POS), fl(m.MAX_POS))
vxy = st.tuples(fl(m.MAX_V), fl(m.MAX_V))
radius = st.floats(0.0, m.MAX_RADIUS, exclude_min=True, allow_nan=False)
state5 = st.tuples(fl(m.MAX_POS), fl(m.MAX_POS), fl(m.MAX_THETA), fl(m.MAX_V), fl(m.MAX_W))

poses = st.builds(m.Pose, robot_id=ids, seq=seqs, stamp=stamps, x=fl(m.MAX_POS), y=fl(m.MAX_POS),
                  theta=fl(m.MAX_THETA), v=fl(m.MAX_V), w=fl(m.MAX_W), mode=modes)
loop_stats = st.builds(m.LoopStats, ticks=st.integers(0, m.MAX_COUNTER),
                       overruns=st.integers(0, m.MAX_COUNTER),
                       jitter_p50=nonneg(1e4), jitter_p99=nonneg(1e4), jitter_max=nonneg(1e4),
                       exec_p50=nonneg(1e4), exec_p99=nonneg(1e4), exec_max=nonneg(1e4))
statuses = st.builds(m.Status, robot_id=ids, seq=seqs, stamp=stamps, mode=modes,
                     reason=st.text(max_size=m.MAX_REASON), stats=loop_stats,
                     counters=st.dictionaries(st.text(max_size=m.MAX_COUNTER_NAME),
                                              st.integers(0, m.MAX_COUNTER), max_size=8))


@st.composite
def obstacle_sets(draw):
    n = draw(st.integers(0, 12))
    return m.Obstacles(seq=draw(seqs), stamp=draw(stamps), t=draw(fl(m.MAX_TIME)),
                       centers=tuple(draw(st.lists(xy, min_size=n, max_size=n))),
                       radii=tuple(draw(st.lists(radius, min_size=n, max_size=n))),
                       velocities=tuple(draw(st.lists(vxy, min_size=n, max_size=n))))


@st.composite
def truths(draw):
    rids = draw(st.lists(ids, max_size=10, unique=True))
    return m.Truth(seq=draw(seqs), stamp=draw(stamps), t=draw(fl(m.MAX_TIME)), robot_ids=tuple(rids),
                   states=tuple(draw(st.lists(state5, min_size=len(rids), max_size=len(rids)))))


any_message = st.one_of(poses, statuses, obstacle_sets(), truths())


# --- round trips ----------------------------------------------------------------------------

@given(poses)
def test_pose_round_trip(p):
    assert m.Pose.decode(p.encode()) == p


@given(statuses)
def test_status_round_trip(s):
    assert m.Status.decode(s.encode()) == s


@given(obstacle_sets())
def test_obstacles_round_trip(o):
    back = m.Obstacles.decode(o.encode())
    assert back == o
    c, r, v = back.arrays()
    assert c.shape == (len(o.radii), 2) and r.shape == (len(o.radii),) and v.shape == c.shape


@given(truths())
def test_truth_round_trip(t):
    assert m.Truth.decode(t.encode()) == t


@given(any_message)
def test_decode_any_dispatches_on_kind(msg):
    assert m.decode_any(msg.encode()) == msg


@given(any_message)
def test_decoding_as_another_kind_is_bad_schema(msg):
    for cls in CLASSES:
        if cls is not type(msg):
            with pytest.raises(ProtocolError) as e:
                cls.decode(msg.encode())
            assert e.value.kind == "bad_schema"


def test_obstacles_from_numpy_arrays():
    o = m.Obstacles.from_arrays(3, 1.5, 2.0, np.array([[1.0, 2.0], [3.0, 4.0]]),
                                np.array([0.5, 0.25]), np.zeros((2, 2)))
    c, r, v = m.Obstacles.decode(o.encode()).arrays()
    np.testing.assert_array_equal(c, [[1.0, 2.0], [3.0, 4.0]])
    np.testing.assert_array_equal(r, [0.5, 0.25])


def test_pose_state_tuple_and_ints_accepted_as_floats():
    p = m.Pose(robot_id=1, seq=0, stamp=0, x=1, y=2, theta=3, v=4, w=5, mode="run")
    assert p.state == (1.0, 2.0, 3.0, 4.0, 5.0) and all(type(x) is float for x in p.state)


# --- hostile input ----------------------------------------------------------------------------

def _raises_only_protocol_error(data):
    for decode in (*(c.decode for c in CLASSES), m.decode_any):
        try:
            decode(data)
        except ProtocolError as e:
            assert e.kind in KINDS, e.kind


@settings(max_examples=300)
@given(st.binary(max_size=256))
def test_random_bytes_raise_only_protocol_error(data):
    _raises_only_protocol_error(data)


msgpack_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats()
    | st.text(max_size=20) | st.binary(max_size=20),
    lambda kids: st.lists(kids, max_size=5) | st.dictionaries(
        st.text(max_size=5) | st.integers(-5, 5), kids, max_size=5),
    max_leaves=20)


@settings(max_examples=300)
@given(msgpack_values)
def test_random_msgpack_objects_raise_only_protocol_error(obj):
    _raises_only_protocol_error(msgpack.packb(obj, use_bin_type=True))


@st.composite
def mutated(draw):
    """A valid message with one field replaced by an arbitrary msgpack value."""
    msg = draw(any_message)
    d = msgpack.unpackb(msg.encode(), raw=False)
    key = draw(st.sampled_from(sorted(d)))
    d[key] = draw(msgpack_values | st.sampled_from([math.nan, math.inf, -math.inf, 1e300, -1]))
    return msgpack.packb(d, use_bin_type=True)


@settings(max_examples=500)
@given(mutated())
def test_mutated_fields_raise_only_protocol_error(data):
    _raises_only_protocol_error(data)


def _pose_dict(**over):
    d = msgpack.unpackb(m.Pose(0, 1, 2.0, 0.0, 0.0, 0.0, 0.0, 0.0, "run").encode(), raw=False)
    d.update(over)
    return msgpack.packb(d)


@pytest.mark.parametrize("data, kind", [
    (b"", "not_msgpack"),
    (b"\xc1", "not_msgpack"),
    (msgpack.packb(1) + b"\x00", "not_msgpack"),          # trailing bytes
    (b"\xa2\xff\xfe", "not_msgpack"),                      # invalid utf-8 str
    (msgpack.packb([1, 2]), "bad_schema"),
    (_pose_dict(v=2), "bad_version"),
    (_pose_dict(v=0), "bad_version"),
    (_pose_dict(v="1"), "bad_schema"),
    (_pose_dict(k="status"), "bad_schema"),
    (_pose_dict(extra=1), "bad_schema"),
    (_pose_dict(x=math.nan), "not_finite"),
    (_pose_dict(vel=math.inf), "not_finite"),
    (_pose_dict(x=2e6), "out_of_range"),
    (_pose_dict(seq=-1), "out_of_range"),
    (_pose_dict(seq=True), "bad_schema"),
    (_pose_dict(mode="flying"), "out_of_range"),
    (_pose_dict(mode=3), "bad_schema"),
    (_pose_dict(ts=-1.0), "out_of_range"),
    (_pose_dict(id=2**31), "out_of_range"),
    (_pose_dict(x="1.0"), "bad_schema"),
    (_pose_dict(fth=math.nan), "not_finite"),
    (_pose_dict(fom=-math.inf), "not_finite"),
    (_pose_dict(fth=2e4), "out_of_range"),
    (_pose_dict(fom=-2e4), "out_of_range"),
    (_pose_dict(fth=None), "bad_schema"),
    (_pose_dict(fom="0.1"), "bad_schema"),
    (_pose_dict(fth=1.0, extra=1), "bad_schema"),
])
def test_specific_rejections(data, kind):
    with pytest.raises(ProtocolError) as e:
        m.Pose.decode(data)
    assert e.value.kind == kind


def test_pose_frame_round_trip_and_default():
    p = m.Pose(2, 5, 1.5, 1.0, 2.0, 0.5, 0.3, 0.1, "run", frame_theta=-2.5, frame_w=0.25)
    d = msgpack.unpackb(p.encode(), raw=False)
    from protocol.payload import _POSE_KEYS       # the fast path's key set: the schema's
    assert (d["fth"], d["fom"]) == (-2.5, 0.25) and set(d) == _POSE_KEYS
    assert _POSE_KEYS == m.Pose._fields | {"v", "k", "seq", "ts"}
    q = m.Pose.decode(p.encode())
    assert q == p and q.frame == (-2.5, 0.25) and type(q.frame_w) is float
    # ints on the wire go the general path and come out as floats, like th / om
    d.update(fth=1, fom=0)
    r = m.Pose.decode(msgpack.packb(d))
    assert r.frame == (1.0, 0.0) and all(type(x) is float for x in r.frame)
    # no frame given: the robot's own heading and turn rate
    assert m.Pose(2, 5, 1.5, 1.0, 2.0, 0.5, 0.3, 0.1, "run").frame == (0.5, 0.1)


@pytest.mark.parametrize("key", ["fth", "fom"])
def test_pose_without_a_frame_key_rejected(key):
    d = msgpack.unpackb(m.Pose(0, 1, 2.0, 0.0, 0.0, 0.0, 0.0, 0.0, "run").encode(), raw=False)
    del d[key]
    with pytest.raises(ProtocolError) as e:
        m.Pose.decode(msgpack.packb(d))
    assert e.value.kind == "bad_schema" and key in str(e.value)


@pytest.mark.parametrize("field, value, kind", [
    ("frame_theta", math.nan, "not_finite"), ("frame_w", math.inf, "not_finite"),
    ("frame_theta", 1e5, "out_of_range"), ("frame_w", 1e5, "out_of_range"),
    ("frame_theta", "0", "bad_schema")])
def test_pose_frame_checked_when_built(field, value, kind):
    with pytest.raises(ProtocolError) as e:
        m.Pose(0, 1, 2.0, 0.0, 0.0, 0.0, 0.0, 0.0, "run", **{field: value})
    assert e.value.kind == kind


def test_non_bytes_payload_rejected():
    for bad in ("text", None, 3, [1]):
        with pytest.raises(ProtocolError):
            m.Pose.decode(bad)


def test_oversized_payload_rejected_before_unpacking():
    with pytest.raises(ProtocolError) as e:
        m.Pose.decode(b"\x00" * (m.MAX_PAYLOAD + 1))
    assert e.value.kind == "out_of_range"


def test_deeply_nested_payload_is_protocol_error():
    _raises_only_protocol_error(b"\x91" * 100_000 + b"\xc0")


def test_invalid_messages_cannot_be_built():
    with pytest.raises(ProtocolError):
        m.Pose(0, 0, 0.0, math.nan, 0.0, 0.0, 0.0, 0.0, "run")
    with pytest.raises(ProtocolError):
        m.Obstacles(0, 0.0, 0.0, centers=((0.0, 0.0),), radii=(0.0,), velocities=((0.0, 0.0),))
    with pytest.raises(ProtocolError):
        m.Obstacles(0, 0.0, 0.0, centers=((0.0, 0.0),), radii=(), velocities=())
    with pytest.raises(ProtocolError):
        m.Truth(0, 0.0, 0.0, robot_ids=(1, 1), states=((0.0,) * 5,) * 2)
    with pytest.raises(ProtocolError):
        m.Status(0, 0, 0.0, "run", counters={"n": -1})


def test_payload_bytes_accepts_zbytes():
    import zenoh
    p = m.Pose(0, 1, 2.0, 0.0, 0.0, 0.0, 0.0, 0.0, "run")
    assert m.Pose.decode(zenoh.ZBytes(p.encode())) == p
