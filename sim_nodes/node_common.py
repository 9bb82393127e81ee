"""Shared pieces of the simulator and controller nodes: message codecs, QoS, parameters, spinning.

The numpy models (``sim_nodes/cartpole.py``, ``queues.py``, ``path_graph.py``) know nothing about
ROS; this module maps their state and action rows to the messages of the lockstep protocol
(docs/design.md) and back, without changing a single bit (every value travels as a float64).
Which layout and which command type a plant uses is its registry entry's
(:class:`improper_mixer.plants.PlantSpec`); the codecs here only know message types.

State messages (``sensor_msgs/msg/JointState``)
    interleaved (the cartpole: name=[cart, pole], position=[x, theta], velocity=[x_dot,
    theta_dot]): the state row is joint-interleaved (position, velocity) pairs, so decoding a
    message with velocities interleaves them back. Otherwise (the queues: name=[queue_1..],
    position=lengths) the row is the position array, no velocity.
Command messages
    ``geometry_msgs/msg/WrenchStamped``: force.x = the one action entry (the cartpole, N).
    ``sensor_msgs/msg/JointState``: position = the action row (the queues' 0/1 service vector).
"""
from __future__ import annotations

import array
import math
import sys

import numpy as np
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.parameter import Parameter

# The raw CDR codecs live in improper_mixer.cdr (the mixer reads the same messages); re-exported.
from improper_mixer.cdr import STAMP as _STAMP
from improper_mixer.cdr import (JointStatePacker, WrenchPacker, pack_clock, parse_joint_state,  # noqa: F401
                                parse_wrench_force_x)
from improper_mixer.ros_util import (CLOCK_QOS, DEFAULT_EXECUTOR, LATCHED_QOS, STREAM_QOS,  # noqa: F401
                                     check_params_files, fail, init_or_fail, make_executor,
                                     node_name_from_args, release_nodes, spin_nodes, stamp_ns)

__all__ = ['STREAM_QOS', 'LATCHED_QOS', 'CLOCK_QOS', 'StateCodec', 'WrenchCommandCodec', 'JointCommandCodec', 'command_codec', 'JointStatePacker',
           'WrenchPacker', 'pack_clock', 'parse_joint_state', 'parse_wrench_force_x', 'declare_defaults',
           'parameters_dict', 'ParameterEntry', 'entries_from_spec', 'coerce_parameter', 'declare_entries', 'make_executor', 'spin_nodes', 'run_node', 'stamp_ns', 'DEFAULT_EXECUTOR']

# QoS, executors and the spin loop are shared with the mixer (improper_mixer.ros_util). The hot loop
# reads and writes serialized messages (subscriptions with raw=True, publish(bytes)) through
# improper_mixer.cdr; the codecs below map them to the models' rows.

class StateCodec:
    """State row <-> serialized ``JointState`` for one plant.

    ``interleaved`` (cartpole): the row is [p0, v0, p1, v1, ...], published as position=[p0, p1],
    velocity=[v0, v1] under ``joint_names``. Otherwise the row is published as position.
    """

    def __init__(self, state_dim: int, interleaved: bool, joint_names=None):
        self.state_dim = int(state_dim)
        self.interleaved = bool(interleaved)
        n = self.state_dim // 2 if interleaved else self.state_dim
        if joint_names is None:
            joint_names = [f'joint_{i + 1}' for i in range(n)]
        self.joint_names = list(joint_names)
        if len(self.joint_names) != n:
            raise ValueError(f'{len(self.joint_names)} joint names for a state of {state_dim} entries')
        self.packer = JointStatePacker(self.joint_names, n, n if interleaved else 0)

    @classmethod
    def for_plant(cls, spec, state_dim: int) -> 'StateCodec':
        """The codec of a plant's state (a :class:`improper_mixer.plants.PlantSpec`)."""
        n = state_dim // 2 if spec.interleaved_state else state_dim
        names = spec.joint_names(n) if spec.joint_names is not None else None
        return cls(state_dim, interleaved=spec.interleaved_state, joint_names=names)

    @classmethod
    def for_controller(cls, kind, state_dim: int) -> 'StateCodec':
        """The decoder a controller of ``kind`` (a :class:`improper_mixer.plants.ControllerKind`) reads states with."""
        return cls(state_dim, interleaved=kind.interleaved_state)

    def pack(self, sec: int, nanosec: int, row) -> bytes:
        """The serialized state message of a state row (1-D, length state_dim)."""
        values = row.tolist()
        if self.interleaved:
            return self.packer.pack(sec, nanosec, values[0::2], values[1::2])
        return self.packer.pack(sec, nanosec, values)

    def decode(self, position, velocity, out: np.ndarray) -> bool:
        """Write a state's arrays into ``out`` (shape (1, state_dim)); False if the sizes are wrong."""
        if self.interleaved:
            if len(position) * 2 != self.state_dim or len(velocity) * 2 != self.state_dim:
                return False
            row = out[0]
            row[0::2] = position
            row[1::2] = velocity
        else:
            if len(position) != self.state_dim:
                return False
            out[0] = position
        return True


class WrenchCommandCodec:
    """Cartpole command: ``geometry_msgs/msg/WrenchStamped`` with the force in force.x."""

    type_name = 'geometry_msgs/msg/WrenchStamped'

    def __init__(self, action_dim: int = 1):
        if action_dim != 1:
            raise ValueError(f'a WrenchStamped command carries one force, the plant wants {action_dim}')
        from geometry_msgs.msg import WrenchStamped
        self.msg_class = WrenchStamped
        self.action_dim = 1
        self._packer = WrenchPacker()

    def pack(self, stamp: bytes, row) -> bytes:
        """Serialized command answering the state stamped ``stamp`` (8 raw bytes)."""
        sec, nanosec = _STAMP.unpack(stamp)
        return self._packer.pack(sec, nanosec, float(row[0]))

    def parse(self, buf):
        """(stamp bytes, action list or None when malformed / not finite, is_empty)."""
        stamp, x = parse_wrench_force_x(buf)
        return stamp, ([x] if math.isfinite(x) else None), False


class JointCommandCodec:
    """Queue command: ``sensor_msgs/msg/JointState`` with the service vector in position."""

    type_name = 'sensor_msgs/msg/JointState'

    def __init__(self, action_dim: int, names=None):
        from sensor_msgs.msg import JointState
        self.msg_class = JointState
        self.action_dim = int(action_dim)
        self.names = list(names) if names is not None else [f'queue_{i + 1}' for i in range(self.action_dim)]
        self._packer = JointStatePacker(self.names, self.action_dim)

    def pack(self, stamp: bytes, row) -> bytes:
        sec, nanosec = _STAMP.unpack(stamp)
        return self._packer.pack(sec, nanosec, row.tolist())

    def parse(self, buf):
        """(stamp bytes, action list or None, empty) — an empty position is the mixer's safe command."""
        stamp, position, _, _ = parse_joint_state(buf)
        if not position:
            return stamp, None, True
        if len(position) != self.action_dim:
            return stamp, None, False
        for v in position:
            if not math.isfinite(v):
                return stamp, None, False
        return stamp, list(position), False


def command_codec(type_name: str, action_dim: int):
    if type_name == WrenchCommandCodec.type_name:
        return WrenchCommandCodec(action_dim)
    if type_name == JointCommandCodec.type_name:
        return JointCommandCodec(action_dim)
    raise ValueError(f'unsupported command type {type_name!r}')


class ParameterEntry:
    """One parameter a node declares: name, default (None: unset unless given), ROS type name
    (:data:`improper_mixer.plants.PARAMETER_TYPES`), description, inclusive range of a number,
    and whether ``ros2 param set`` may change it while the node runs (otherwise read-only)."""

    __slots__ = ('name', 'default', 'type', 'description', 'range', 'dynamic')

    def __init__(self, name, default, description, type=None, range=None, dynamic=False):  # noqa: A002
        self.name = name
        self.default = default
        self.type = type or _type_of(name, default)
        self.description = description
        self.range = range
        self.dynamic = bool(dynamic)


def _type_of(name, value) -> str:
    if isinstance(value, bool):
        return 'bool'
    if isinstance(value, int):
        return 'integer'
    if isinstance(value, float):
        return 'double'
    if isinstance(value, str):
        return 'string'
    if isinstance(value, (list, tuple)) and value:
        inner = _type_of(name, value[0])
        if inner in ('integer', 'double', 'string') and all(_type_of(name, v) in (inner, 'integer') for v in value):
            return 'double_array' if any(isinstance(v, float) for v in value) else inner + '_array'
    raise ValueError(f'parameter {name!r}: cannot tell the ROS type of the default {value!r}; give '
                     'the type (improper_mixer.plants.NodeParameter(type=...))')


def entries_from_spec(defaults, infos, owner: str) -> list:
    """:class:`ParameterEntry` rows of a registry entry's ``defaults`` and ``parameters``
    (:class:`improper_mixer.plants.NodeParameter`); a parameter without one gets a generic description."""
    out = []
    for name, default in defaults.items():
        info = infos.get(name)
        if info is None:
            out.append(ParameterEntry(name, default, f'parameter of {owner} (default {default!r})'))
        else:
            out.append(ParameterEntry(name, default, info.description, info.type, info.range))
    return out


_ROS_TYPES = {'bool': Parameter.Type.BOOL, 'integer': Parameter.Type.INTEGER, 'double': Parameter.Type.DOUBLE,
              'string': Parameter.Type.STRING, 'integer_array': Parameter.Type.INTEGER_ARRAY,
              'double_array': Parameter.Type.DOUBLE_ARRAY, 'string_array': Parameter.Type.STRING_ARRAY}
_WHAT = {'bool': 'true or false', 'integer': 'an integer', 'double': 'a number', 'string': 'a string',
         'integer_array': 'a list of integers', 'double_array': 'a list of numbers',
         'string_array': 'a list of strings'}


def coerce_parameter(entry: ParameterEntry, value):
    """``value`` (as the overrides gave it) as ``entry.type``, or ValueError naming the parameter.

    Widenings only: an integer where a number is expected (``rate: 100``), an integral float
    where an integer is (``buffer: 500.0``); an empty list is unset (None)."""
    if value is None:
        return None
    kind = entry.type

    def scalar(v, k):
        if k == 'bool' and isinstance(v, bool):
            return v
        if k == 'string' and isinstance(v, str):
            return v
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            return _BAD
        if k == 'double':
            return float(v)
        if k == 'integer' and (isinstance(v, int) or (math.isfinite(v) and v == int(v))):
            return int(v)
        return _BAD

    if kind.endswith('_array'):
        if isinstance(value, (array.array, tuple)) or type(value).__name__ == 'ndarray':
            value = list(value)
        if not isinstance(value, list):
            out = _BAD
        else:
            out = [scalar(v, kind[:-6]) for v in value]
            out = _BAD if any(v is _BAD for v in out) else (out or None)
    else:
        out = scalar(value, kind)
    if out is _BAD:
        raise ValueError(f'parameter {entry.name!r} must be {_WHAT[kind]}, got {value!r}')
    if entry.range is not None and out is not None and not kind.endswith('_array'):
        low, high = entry.range
        if not (low <= out <= high):
            raise ValueError(f'parameter {entry.name!r} must lie in [{low}, {high}], got {out!r}')
    return out


_BAD = object()


def declare_entries(node, entries) -> dict:
    """Declare every entry on ``node`` with its type, description, range and read-only flag, and
    return ``{name: value}`` of the set ones (a parameter with no default and no override is
    declared by type and left out).

    Each parameter is first declared with dynamic typing to read what the overrides give, then
    checked (:func:`coerce_parameter`) and declared again, statically typed: so a file's integer
    for a number is taken, a wrong type or value is refused naming the parameter, and
    ``ros2 param set`` is held to the declared type by rclpy. Parameters that are not ``dynamic``
    are read-only: rclpy refuses to set them ("Trying to set a read-only parameter").
    """
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
    values = {}
    for e in entries:
        first = node.declare_parameter(e.name, None if e.default in (None, [], ()) else e.default,
                                       ParameterDescriptor(dynamic_typing=True))
        value = coerce_parameter(e, None if first.type_ == Parameter.Type.NOT_SET else first.value)
        node.undeclare_parameter(e.name)
        descriptor = ParameterDescriptor(description=e.description, read_only=not e.dynamic)
        if e.range is not None and e.type == 'double':
            descriptor.floating_point_range = [FloatingPointRange(from_value=float(e.range[0]),
                                                                  to_value=float(e.range[1]))]
        elif e.range is not None and e.type == 'integer':
            descriptor.integer_range = [IntegerRange(from_value=int(e.range[0]), to_value=int(e.range[1]), step=1)]
        if value is None:
            descriptor.additional_constraints = 'unset unless given'
            node.declare_parameter(e.name, _ROS_TYPES[e.type], descriptor, ignore_override=True)
        else:
            node.declare_parameter(e.name, value, descriptor, ignore_override=True)
            values[e.name] = value
    return values


def declare_defaults(node, defaults: dict) -> None:
    """Declare every parameter of ``defaults`` not declared yet, typed by its default (kept for
    nodes outside this package; the project's nodes use :func:`declare_entries`)."""
    declare_entries(node, [ParameterEntry(k, v, f'default {v!r}') for k, v in defaults.items()
                           if not node.has_parameter(k)])


def parameters_dict(node) -> dict:
    """Every declared parameter as plain Python values (arrays as lists; unset ones left out)."""
    out = {}
    for name, param in node.get_parameters_by_prefix('').items():
        if param.type_ == Parameter.Type.NOT_SET:
            continue
        value = param.value
        if isinstance(value, (array.array, tuple)) or type(value).__name__ == 'ndarray':
            value = list(value)
        out[name] = value
    return out


def run_node(factory, args=None, name: str = 'node') -> int:
    """``main`` of a node process in the ros2/examples style: init, spin, clean exit on SIGINT/SIGTERM.

    ``factory(argv)`` builds the node from the process's arguments (``-p`` overrides beat the
    parameters files: :func:`improper_mixer.ros_util.cli_parameter_overrides`). A bad parameters
    file, bad ``--ros-args`` or a bad parameter is one line ``[<node>] error: ...`` and exit
    code 2 (:func:`improper_mixer.ros_util.fail`); so is a node that refuses to run after start
    (its ``done`` future set with ``exit_code`` 2, e.g. a second plant on its topics).
    """
    from rclpy.exceptions import ParameterException

    argv = list(sys.argv if args is None else args)
    name = node_name_from_args(argv, name)
    init_or_fail(name, argv)
    try:
        node = factory(argv)
    except (ValueError, ParameterException) as exc:  # a bad parameter: say which, without a traceback
        fail(name, str(exc))
    except (KeyboardInterrupt, ExternalShutdownException):  # stopped while starting: as asked
        rclpy.try_shutdown()
        return 0
    except Exception:  # noqa: BLE001 - rcl calls fail once SIGINT has shut the context down
        if rclpy.ok():
            raise
        return 0
    try:
        spin_nodes([node], until=getattr(node, 'done', None))
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        closer = getattr(node, 'close', None)
        if closer is not None:
            closer()
        release_nodes([node])   # what a slow subscriber has not taken yet dies with the writer
    return int(getattr(node, 'exit_code', 0) or 0)
