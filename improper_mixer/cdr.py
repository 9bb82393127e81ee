"""Serialized (CDR) messages read and written without rclpy message objects, for the hot loop.

Every node of the lockstep loop subscribes with ``raw=True`` and publishes bytes (rclpy's
``Publisher.publish`` takes ``bytes`` for a raw publish): building and parsing Python message
objects was most of a tick's Python time (deserialising a ``JointState`` costs ~11 us here, reading
the same numbers from its bytes ~0.6 us once its layout is known). The layouts are those of the
message types the protocol uses (docs/design.md): ``sensor_msgs/JointState``,
``geometry_msgs/WrenchStamped``, ``rosgraph_msgs/Clock``, and the header stamp of any message
whose first field is a ``std_msgs/Header``. The mixer reads any other type through rclpy
(:func:`stamp_reader`, and the mixer node's generic command path).

The bytes written are exactly what ``rclpy.serialization.serialize_message`` produces (XCDR1
little endian; alignment relative to the end of the 4-byte encapsulation header), except that
padding bytes are zeros. Readers take little-endian buffers directly and deserialise a big-endian
one through rclpy (Fast DDS on this machine only writes little endian). test/test_cdr.py checks
every function against rclpy's (de)serializer on random messages.

The module knows message layouts only, nothing of plants or controllers, so both
:mod:`improper_mixer.mixer_node` and the simulator nodes (``sim_nodes/node_common.py``) use it.
"""
from __future__ import annotations

import struct
from typing import NamedTuple

__all__ = ['ENCAPSULATION', 'STAMP', 'JointStatePacker', 'WrenchPacker', 'pack_clock', 'parse_joint_state',
           'parse_wrench', 'parse_wrench_force_x', 'header_stamp_ns', 'stamp_reader', 'joint_state_numbers',
           'wrench_stamped_numbers', 'NUMBER_READERS']

ENCAPSULATION = b'\x00\x01\x00\x00'  # CDR little endian, no options
STAMP = struct.Struct('<iI')          # builtin_interfaces/Time: int32 sec, uint32 nanosec
_STAMP_BE = struct.Struct('>iI')
_U32 = struct.Struct('<I')
_SIX_DOUBLES = struct.Struct('<6d')


# -- writing ---------------------------------------------------------------------------------------
def _cdr_string(text: str, off: int):
    """(bytes, new offset) of a CDR string at relative offset ``off`` (4-aligned length + NUL)."""
    pad = (-off) % 4
    data = text.encode() + b'\0'
    return b'\0' * pad + _U32.pack(len(data)) + data, off + pad + 4 + len(data)


class _Layout:
    """Builds the constant parts of a message with fixed names and array sizes."""

    def __init__(self):
        self.parts = []     # bytes constants and ('d', n) double slots
        self.off = 8        # relative offset after the stamp

    def const(self, data: bytes):
        self.parts.append(data)
        self.off += len(data)

    def string(self, text: str):
        data, self.off = _cdr_string(text, self.off)
        self.parts.append(data)

    def align(self, n: int):
        pad = (-self.off) % n
        if pad:
            self.const(b'\0' * pad)

    def count(self, n: int):
        self.align(4)
        self.const(_U32.pack(n))

    def doubles(self, n: int):
        self.count(n)
        if n:
            self.align(8)
            self.parts.append(('d', n))
            self.off += 8 * n

    def build(self):
        """(format of the whole message after the stamp, constant args) for one struct.pack."""
        fmt, consts = ['<4siI'], []
        for p in self.parts:
            if isinstance(p, bytes):
                fmt.append(f'{len(p)}s')
                consts.append(p)
            else:
                fmt.append(f'{p[1]}d')
                consts.append(None)  # slot
        return ''.join(fmt), consts


class JointStatePacker:
    """Serialized ``sensor_msgs/JointState`` with fixed names and array sizes, in one struct.pack.

    Parameters
    ----------
    names : list of str
        The joint names (constant for the packer).
    n_position, n_velocity : int
        Sizes of the position and velocity arrays; effort is always empty.
    frame_id : str
        The header's frame_id.
    """

    def __init__(self, names, n_position: int, n_velocity: int = 0, frame_id: str = ''):
        lay = _Layout()
        lay.string(frame_id)
        lay.count(len(names))
        for n in names:
            lay.string(n)
        lay.doubles(n_position)
        lay.doubles(n_velocity)
        lay.doubles(0)  # effort
        fmt, consts = lay.build()
        self._struct = struct.Struct(fmt)
        # the constants around the double slots: [before, position, between, velocity, after],
        # a slot only where its array is not empty
        segments, segment = [], []
        for c in consts:
            if c is None:
                segments.append(tuple(segment))
                segment = []
            else:
                segment.append(c)
        segments.append(tuple(segment))
        if not n_position:
            segments.insert(1, ())
        self._head, self._mid, self._tail = (segments + [(), ()])[:3]
        self.n_position, self.n_velocity = int(n_position), int(n_velocity)

    def pack(self, sec: int, nanosec: int, position, velocity=()) -> bytes:
        """The serialized message stamped ``sec.nanosec`` carrying ``position`` (and ``velocity``)."""
        return self._struct.pack(ENCAPSULATION, sec, nanosec, *self._head, *position, *self._mid, *velocity,
                                 *self._tail)


class WrenchPacker:
    """Serialized ``geometry_msgs/WrenchStamped`` carrying a force along x."""

    def __init__(self, frame_id: str = ''):
        lay = _Layout()
        lay.string(frame_id)
        lay.align(8)
        fmt, consts = lay.build()
        self._struct = struct.Struct(fmt + '6d')
        self._consts = tuple(consts)

    def pack(self, sec: int, nanosec: int, force_x: float) -> bytes:
        return self._struct.pack(ENCAPSULATION, sec, nanosec, *self._consts, force_x, 0.0, 0.0, 0.0, 0.0, 0.0)


def pack_clock(sec: int, nanosec: int) -> bytes:
    """Serialized ``rosgraph_msgs/Clock``."""
    return ENCAPSULATION + STAMP.pack(sec, nanosec)


# -- reading ---------------------------------------------------------------------------------------
def _little_endian(buf) -> bool:
    return buf[1] == 1  # the encapsulation's representation id: 0x0001 CDR_LE, 0x0000 CDR_BE


def _deserialize(buf, msg_class):
    from rclpy.serialization import deserialize_message
    return deserialize_message(bytes(buf), msg_class)


def _skip_string(buf, off: int) -> int:
    off += (-off) % 4
    (n,) = _U32.unpack_from(buf, 4 + off)
    return off + 4 + n


def header_stamp_ns(buf) -> int:
    """header.stamp (integer ns) of a serialized message whose first field is a ``std_msgs/Header``.

    The stamp is the first thing in such a message, at offset 0 after the encapsulation header,
    whatever follows it.
    """
    sec, nanosec = (STAMP if buf[1] == 1 else _STAMP_BE).unpack_from(buf, 4)  # see _little_endian
    return sec * 1_000_000_000 + nanosec


def stamp_reader(msg_class):
    """A function ``buf -> header.stamp in ns`` for serialized messages of ``msg_class`` (0 if the
    type has no header): straight from the bytes when the header is the first field, otherwise
    through rclpy's deserializer."""
    fields = msg_class.get_fields_and_field_types()
    if fields.get('header') != 'std_msgs/Header':
        return lambda buf: 0
    if next(iter(fields)) == 'header':
        return header_stamp_ns

    def deserialized_stamp(buf):
        stamp = _deserialize(buf, msg_class).header.stamp
        return stamp.sec * 1_000_000_000 + stamp.nanosec
    return deserialized_stamp


class _JointStateLayout(NamedTuple):
    """Where the arrays of a serialized JointState are, given its header and names bytes."""

    arrays_at: int      # absolute offset of the bytes after the position count
    head: bytes         # the bytes from frame_id to the position count (inclusive)
    arrays: struct.Struct  # position doubles, velocity count and doubles, effort count and doubles
    n_position: int
    n_velocity: int
    n_effort: int


# The layouts of the JointStates parsed so far, by message size. A topic's messages keep their
# frame_id, names and array sizes tick after tick, so once the offsets are known one unpack_from
# reads a message (half the time of walking its strings); a message whose head bytes or array
# sizes differ is walked again and its layout kept instead.
_joint_state_layouts = {}
_MAX_LAYOUTS = 64


def parse_joint_state(buf):
    """(stamp bytes, position, velocity, effort) of a serialized sensor_msgs/JointState (any names).

    The stamp is its 8 little-endian CDR bytes (``STAMP`` unpacks them), so a node can copy it into
    the message it answers with.
    """
    if not _little_endian(buf):
        from sensor_msgs.msg import JointState
        m = _deserialize(buf, JointState)
        return (STAMP.pack(m.header.stamp.sec, m.header.stamp.nanosec), tuple(m.position), tuple(m.velocity),
                tuple(m.effort))
    layout = _joint_state_layouts.get(len(buf))
    if layout is not None and buf[12:layout.arrays_at] == layout.head:
        values = layout.arrays.unpack_from(buf, layout.arrays_at)
        n_p, n_v = layout.n_position, layout.n_velocity
        if values[n_p] == n_v and values[n_p + 1 + n_v] == layout.n_effort:
            return buf[4:12], values[:n_p], values[n_p + 1:n_p + 1 + n_v], values[n_p + 2 + n_v:]
    _learn_joint_state_layout(buf)
    return parse_joint_state(buf)  # the layout kept now is this message's


def _learn_joint_state_layout(buf) -> None:
    """Walk the strings of a little-endian serialized JointState and keep its layout."""
    off = _skip_string(buf, 8)             # header.frame_id
    off += (-off) % 4
    (n,) = _U32.unpack_from(buf, 4 + off)  # name[]
    off += 4
    for _ in range(n):
        off = _skip_string(buf, off)
    # position, velocity, effort: a uint32 count (4-aligned), then the doubles (8-aligned if any)
    fmt, counts = ['<'], []
    for k in range(3):
        pad = (-off) % 4
        if k == 0:
            arrays_at = 4 + off + pad + 4  # the head runs through the position count
        else:
            fmt.append(f'{pad}xI' if pad else 'I')
        (count,) = _U32.unpack_from(buf, 4 + off + pad)
        off += pad + 4
        counts.append(count)
        if count:
            pad = (-off) % 8
            fmt.append(f'{pad}x{count}d' if pad else f'{count}d')
            off += pad + 8 * count
    if len(_joint_state_layouts) >= _MAX_LAYOUTS:
        _joint_state_layouts.clear()
    _joint_state_layouts[len(buf)] = _JointStateLayout(arrays_at, bytes(buf[12:arrays_at]),
                                                       struct.Struct(''.join(fmt)), *counts)


def parse_wrench(buf):
    """(stamp bytes, (force.x, force.y, force.z, torque.x, torque.y, torque.z)) of a serialized
    geometry_msgs/WrenchStamped."""
    if not _little_endian(buf):
        from geometry_msgs.msg import WrenchStamped
        m = _deserialize(buf, WrenchStamped)
        f, t = m.wrench.force, m.wrench.torque
        return STAMP.pack(m.header.stamp.sec, m.header.stamp.nanosec), (f.x, f.y, f.z, t.x, t.y, t.z)
    off = _skip_string(buf, 8)
    off += (-off) % 8
    return buf[4:12], _SIX_DOUBLES.unpack_from(buf, 4 + off)


def parse_wrench_force_x(buf):
    """(stamp bytes, force.x) of a serialized geometry_msgs/WrenchStamped."""
    stamp, wrench = parse_wrench(buf)
    return stamp, wrench[0]


# What the mixer validates of a command, read from its bytes. The numbers come in the order of
# improper_mixer.mixer.command_values on the deserialised message (which walks the fields
# depth first, the last nested field first), so a rejection names the same value either way.
def joint_state_numbers(buf):
    """(header.stamp in ns, every float of the message) of a serialized sensor_msgs/JointState."""
    stamp, position, velocity, effort = parse_joint_state(buf)
    sec, nanosec = STAMP.unpack(stamp)
    return sec * 1_000_000_000 + nanosec, position + velocity + effort


def wrench_stamped_numbers(buf):
    """(header.stamp in ns, every float of the message) of a serialized geometry_msgs/WrenchStamped."""
    stamp, wrench = parse_wrench(buf)
    sec, nanosec = STAMP.unpack(stamp)
    return sec * 1_000_000_000 + nanosec, wrench[3:] + wrench[:3]  # torque, then force


# Command types whose numbers are read from the bytes (the demo plants' command types).
NUMBER_READERS = {'sensor_msgs/msg/JointState': joint_state_numbers,
                  'geometry_msgs/msg/WrenchStamped': wrench_stamped_numbers}
