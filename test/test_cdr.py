"""improper_mixer.cdr against rclpy's (de)serializer, on random messages (hypothesis).

* parse_joint_state reads what deserialize_message reads from rclpy's bytes, whatever the
  frame_id, names and array sizes, also when several layouts of one size alternate (its layout
  cache must not mix them up), and from big-endian bytes (the fallback through rclpy).
* The command numbers the mixer validates from the bytes (NUMBER_READERS) are command_values of
  the deserialised message, in the same order, so a rejection names the same value.
* Header stamps straight from the bytes, for every kind of type stamp_reader handles.
* The packers' bytes deserialise to what they were given.
"""
from __future__ import annotations

import struct

import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

pytest.importorskip('rclpy')

from geometry_msgs.msg import Twist, TwistStamped, WrenchStamped  # noqa: E402
from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402

from improper_mixer import cdr  # noqa: E402
from improper_mixer.mixer import command_is_valid, command_values, numbers_are_valid  # noqa: E402

texts = st.text(st.characters(codec='utf-8', exclude_characters='\0'), max_size=12)
floats = st.floats(allow_nan=True, allow_infinity=True, width=64)
arrays = st.lists(floats, max_size=5)
stamps = st.tuples(st.integers(-2**31, 2**31 - 1), st.integers(0, 2**32 - 1))


def joint_state(stamp, frame, names, position, velocity, effort) -> JointState:
    m = JointState(name=names, position=position, velocity=velocity, effort=effort)
    m.header.frame_id = frame
    m.header.stamp.sec, m.header.stamp.nanosec = stamp
    return m


def big_endian_joint_state(stamp, frame, names, position, velocity, effort) -> bytes:
    """A JointState serialized as CDR big endian, written out field by field."""
    out = bytearray(b'\x00\x00\x00\x00')

    def align(n):
        out.extend(b'\0' * ((-(len(out) - 4)) % n))

    def count(n):
        align(4)
        out.extend(struct.pack('>I', n))

    def string(text):
        data = text.encode() + b'\0'
        count(len(data))
        out.extend(data)

    def doubles(xs):
        count(len(xs))
        if xs:
            align(8)
            out.extend(struct.pack(f'>{len(xs)}d', *xs))

    out.extend(struct.pack('>iI', *stamp))
    string(frame)
    count(len(names))
    for n in names:
        string(n)
    for xs in (position, velocity, effort):
        doubles(xs)
    return bytes(out)


def same_floats(a, b) -> bool:
    """Equal as float64 bit patterns (NaN included)."""
    return len(a) == len(b) and struct.pack(f'<{len(a)}d', *a) == struct.pack(f'<{len(b)}d', *b)


def check_joint_state(raw: bytes, msg: JointState) -> None:
    stamp, position, velocity, effort = cdr.parse_joint_state(raw)
    assert cdr.STAMP.unpack(stamp) == (msg.header.stamp.sec, msg.header.stamp.nanosec)
    assert same_floats(position, msg.position)
    assert same_floats(velocity, msg.velocity)
    assert same_floats(effort, msg.effort)


@settings(max_examples=300, deadline=None)
@given(stamps, texts, st.lists(texts, max_size=4), arrays, arrays, arrays)
@example((1, 2), '', ['queue_1', 'queue_2'], [1.0, 0.0], [], [])
def test_parse_joint_state_matches_rclpy(stamp, frame, names, position, velocity, effort):
    raw = serialize_message(joint_state(stamp, frame, names, position, velocity, effort))
    msg = deserialize_message(raw, JointState)
    check_joint_state(raw, msg)
    check_joint_state(raw, msg)  # the second time through the layout kept by the first
    be = big_endian_joint_state(stamp, frame, names, position, velocity, effort)
    check_joint_state(be, deserialize_message(be, JointState))


def test_layouts_of_one_size_are_not_mixed_up():
    """Same size, same names, other array sizes: each parse reads its own message."""
    a = joint_state((3, 4), 'f', ['a', 'bb'], [1.0], [2.0, 3.0, 4.0], [])
    b = joint_state((3, 4), 'f', ['a', 'bb'], [1.0], [], [2.0, 3.0, 4.0])
    c = joint_state((3, 4), 'g', ['a', 'bb'], [1.0], [], [2.0, 3.0, 4.0])  # other head bytes
    raws = [serialize_message(m) for m in (a, b, c)]
    assert len({len(r) for r in raws}) == 1
    for _ in range(3):
        for raw, m in zip(raws, (a, b, c)):
            check_joint_state(raw, m)


@settings(max_examples=200, deadline=None)
@given(stamps, texts, st.lists(texts, max_size=3), arrays, arrays, arrays, st.floats(0.5, 1e6))
def test_joint_state_numbers_are_command_values(stamp, frame, names, position, velocity, effort, limit):
    raw = serialize_message(joint_state(stamp, frame, names, position, velocity, effort))
    msg = deserialize_message(raw, JointState)
    stamp_ns, numbers = cdr.NUMBER_READERS['sensor_msgs/msg/JointState'](raw)
    assert stamp_ns == stamp[0] * 1_000_000_000 + stamp[1]
    assert same_floats(numbers, command_values(msg))
    assert numbers_are_valid(numbers, limit) == command_is_valid(msg, limit)


@settings(max_examples=200, deadline=None)
@given(stamps, texts, st.lists(floats, min_size=6, max_size=6), st.floats(0.5, 1e6))
def test_wrench_numbers_are_command_values(stamp, frame, xs, limit):
    m = WrenchStamped()
    m.header.frame_id = frame
    m.header.stamp.sec, m.header.stamp.nanosec = stamp
    f, t = m.wrench.force, m.wrench.torque
    f.x, f.y, f.z, t.x, t.y, t.z = xs
    raw = serialize_message(m)
    msg = deserialize_message(raw, WrenchStamped)
    got_stamp, wrench = cdr.parse_wrench(raw)
    assert cdr.STAMP.unpack(got_stamp) == stamp and same_floats(wrench, xs)
    force_stamp, force_x = cdr.parse_wrench_force_x(raw)
    assert force_stamp == got_stamp and same_floats([force_x], xs[:1])
    stamp_ns, numbers = cdr.NUMBER_READERS['geometry_msgs/msg/WrenchStamped'](raw)
    assert stamp_ns == stamp[0] * 1_000_000_000 + stamp[1]
    assert same_floats(numbers, command_values(msg))  # torque first, as command_values walks it
    assert numbers_are_valid(numbers, limit) == command_is_valid(msg, limit)


@settings(max_examples=100, deadline=None)
@given(stamps, texts)
def test_header_stamps_from_the_bytes(stamp, frame):
    ns = stamp[0] * 1_000_000_000 + stamp[1]
    js = joint_state(stamp, frame, ['x'], [1.0], [], [])
    ts = TwistStamped()
    ts.header.frame_id = frame
    ts.header.stamp.sec, ts.header.stamp.nanosec = stamp
    for cls, m in ((JointState, js), (TwistStamped, ts)):
        assert cdr.stamp_reader(cls) is cdr.header_stamp_ns
        assert cdr.header_stamp_ns(serialize_message(m)) == ns
    assert cdr.header_stamp_ns(big_endian_joint_state(stamp, frame, ['x'], [1.0], [], [])) == ns
    assert cdr.stamp_reader(Twist)(serialize_message(Twist())) == 0  # no header: stamp 0


def test_stamp_reader_deserialises_a_header_that_is_not_first():
    class HeaderSecond(JointState):
        @classmethod
        def get_fields_and_field_types(cls):
            fields = dict(JointState.get_fields_and_field_types())
            return {'name': fields.pop('name'), **fields}

    raw = serialize_message(joint_state((7, 9), 'f', ['a'], [], [], []))
    reader = cdr.stamp_reader(HeaderSecond)
    assert reader is not cdr.header_stamp_ns and reader(raw) == 7_000_000_009


@settings(max_examples=100, deadline=None)
@given(stamps, st.lists(texts, min_size=1, max_size=3), st.data())
def test_packers_match_rclpy(stamp, names, data):
    n_p = data.draw(st.integers(0, 4))
    n_v = data.draw(st.integers(0, 3))
    position = data.draw(st.lists(floats, min_size=n_p, max_size=n_p))
    velocity = data.draw(st.lists(floats, min_size=n_v, max_size=n_v))
    frame = data.draw(texts)
    raw = cdr.JointStatePacker(names, n_p, n_v, frame).pack(*stamp, position, velocity)
    m = deserialize_message(raw, JointState)
    assert (m.header.stamp.sec, m.header.stamp.nanosec) == stamp and m.header.frame_id == frame
    assert list(m.name) == names and same_floats(m.position, position) and same_floats(m.velocity, velocity)
    check_joint_state(raw, m)
    w = deserialize_message(cdr.WrenchPacker(frame).pack(*stamp, 0.25), WrenchStamped)
    assert (w.header.stamp.sec, w.header.stamp.nanosec) == stamp and w.wrench.force.x == 0.25
    c = deserialize_message(cdr.pack_clock(*stamp), Clock)
    assert (c.clock.sec, c.clock.nanosec) == stamp
