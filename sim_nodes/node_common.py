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

import numpy as np
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.parameter import Parameter

# The raw CDR codecs live in improper_mixer.cdr (the mixer reads the same messages); re-exported.
from improper_mixer.cdr import STAMP as _STAMP
from improper_mixer.cdr import (JointStatePacker, WrenchPacker, pack_clock, parse_joint_state,  # noqa: F401
                                parse_wrench_force_x)
from improper_mixer.ros_util import (CLOCK_QOS, DEFAULT_EXECUTOR, LATCHED_QOS, STREAM_QOS,  # noqa: F401
                                     make_executor, spin_nodes, stamp_ns)

__all__ = ['STREAM_QOS', 'LATCHED_QOS', 'CLOCK_QOS', 'StateCodec', 'WrenchCommandCodec', 'JointCommandCodec', 'command_codec', 'JointStatePacker',
           'WrenchPacker', 'pack_clock', 'parse_joint_state', 'parse_wrench_force_x', 'declare_defaults',
           'parameters_dict', 'make_executor', 'spin_nodes', 'run_node', 'stamp_ns', 'DEFAULT_EXECUTOR']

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


def declare_defaults(node, defaults: dict) -> None:
    """Declare every parameter of ``defaults`` the overrides did not already declare.

    The nodes are created with ``automatically_declare_parameters_from_overrides``: whatever the
    scenario file (or ``-p``) sets is declared with its own type, so an integer where a double is
    expected (``rate: 100``) does not fail; the defaults fill in the rest with dynamic typing.
    """
    from rcl_interfaces.msg import ParameterDescriptor
    for name, value in defaults.items():
        if not node.has_parameter(name):
            if isinstance(value, (list, tuple)) and not value:
                node.declare_parameter(name, Parameter.Type.STRING_ARRAY,
                                       ParameterDescriptor(dynamic_typing=True))
            else:
                node.declare_parameter(name, value, ParameterDescriptor(dynamic_typing=True))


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


def run_node(factory, args=None) -> int:
    """``main`` of a node process in the ros2/examples style: init, spin, clean exit on SIGINT/SIGTERM."""
    node = None
    code = 0
    try:
        rclpy.init(args=args)
        node = factory()
        spin_nodes([node])
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except ValueError as exc:  # a bad parameter: say which, without a traceback
        import sys
        print(f'error: {exc}', file=sys.stderr, flush=True)
        code = 2
    finally:
        if node is not None:
            closer = getattr(node, 'close', None)
            if closer is not None:
                closer()
            node.destroy_node()
        rclpy.try_shutdown()
    return code
