"""Shared pieces of the simulator and controller nodes: message codecs, QoS, parameters, spinning.

The numpy models (``sim_nodes/cartpole.py``, ``queues.py``, ``path_graph.py``) know nothing about
ROS; this module maps their state and action rows to the messages of the lockstep protocol
(docs/design.md) and back, without changing a single bit (every value travels as a float64).

State messages (``sensor_msgs/msg/JointState``)
    cartpole: name=[cart, pole], position=[x, theta], velocity=[x_dot, theta_dot]. The model's
    state row is [x, x_dot, theta, theta_dot] (gymnasium's order), i.e. joint-interleaved
    (position, velocity) pairs, so decoding a message with velocities interleaves them back.
    queues / path graph: name=[queue_1..queue_n], position=lengths, no velocity.
Command messages
    cartpole: ``geometry_msgs/msg/WrenchStamped``, force.x = the action (N).
    queues: ``sensor_msgs/msg/JointState``, name=[queue_1..], position=the service vector (0/1).
"""
from __future__ import annotations

import array
import math
import os

import numpy as np
import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

__all__ = ['STREAM_QOS', 'LATCHED_QOS', 'CLOCK_QOS', 'PLANT_COMMAND_TYPES', 'CONTROLLER_COMMAND_TYPES',
           'StateCodec', 'WrenchCommandCodec', 'JointCommandCodec', 'command_codec', 'declare_defaults',
           'parameters_dict', 'make_executor', 'spin_nodes', 'run_node', 'stamp_ns']

# docs/design.md: reliable, keep_last depth 100 for state/command/reward/selected.
STREAM_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.VOLATILE)
LATCHED_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
# rclpy's TimeSource subscribes best-effort depth 1; a reliable publisher serves it too.
CLOCK_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE)

# Command message type by plant kind (what the plant subscribes to) and by controller kind.
PLANT_COMMAND_TYPES = {'cartpole': 'geometry_msgs/msg/WrenchStamped', 'two_queues': 'sensor_msgs/msg/JointState',
                       'path_graph': 'sensor_msgs/msg/JointState'}
CONTROLLER_COMMAND_TYPES = {'linear_feedback': 'geometry_msgs/msg/WrenchStamped', 'queue': 'sensor_msgs/msg/JointState'}


def stamp_ns(stamp) -> int:
    return stamp.sec * 1_000_000_000 + stamp.nanosec


class StateCodec:
    """State row <-> ``JointState`` for one plant kind.

    ``interleaved`` (cartpole): the row is [p0, v0, p1, v1, ...], published as position=[p0, p1],
    velocity=[v0, v1] under ``joint_names``. Otherwise the row is published as position.
    """

    def __init__(self, state_dim: int, interleaved: bool, joint_names=None):
        self.state_dim = int(state_dim)
        self.interleaved = bool(interleaved)
        n = self.state_dim // 2 if interleaved else self.state_dim
        if joint_names is None:
            joint_names = ['cart', 'pole'] if interleaved and n == 2 else [f'queue_{i + 1}' for i in range(n)]
        self.joint_names = list(joint_names)
        if len(self.joint_names) != n:
            raise ValueError(f'{len(self.joint_names)} joint names for a state of {state_dim} entries')

    @classmethod
    def for_plant_kind(cls, kind: str, state_dim: int) -> 'StateCodec':
        return cls(state_dim, interleaved=(kind == 'cartpole'))

    @classmethod
    def for_controller_kind(cls, kind: str, state_dim: int) -> 'StateCodec':
        return cls(state_dim, interleaved=(kind == 'linear_feedback'))

    def fill(self, msg, row) -> None:
        """Write a state row (1-D, length state_dim) into a JointState (name already set)."""
        values = row.tolist()
        if self.interleaved:
            msg.position = array.array('d', values[0::2])
            msg.velocity = array.array('d', values[1::2])
        else:
            msg.position = array.array('d', values)

    def decode(self, msg, out: np.ndarray) -> bool:
        """Read a JointState into ``out`` (shape (1, state_dim)); False if it has the wrong size."""
        pos = msg.position
        if self.interleaved:
            vel = msg.velocity
            if len(pos) * 2 != self.state_dim or len(vel) * 2 != self.state_dim:
                return False
            row = out[0]
            row[0::2] = pos
            row[1::2] = vel
        else:
            if len(pos) != self.state_dim:
                return False
            out[0] = pos
        return True

    def new_message(self):
        from sensor_msgs.msg import JointState
        msg = JointState()
        msg.name = list(self.joint_names)
        return msg


class WrenchCommandCodec:
    """Cartpole command: ``geometry_msgs/msg/WrenchStamped`` with the force in force.x."""

    type_name = 'geometry_msgs/msg/WrenchStamped'

    def __init__(self, action_dim: int = 1):
        if action_dim != 1:
            raise ValueError(f'a WrenchStamped command carries one force, the plant wants {action_dim}')
        from geometry_msgs.msg import WrenchStamped
        self.msg_class = WrenchStamped
        self.action_dim = 1

    def new_message(self):
        return self.msg_class()

    def fill(self, msg, row) -> None:
        msg.wrench.force.x = float(row[0])

    def action(self, msg):
        """The action row as a list of floats, or None when it is malformed or not finite."""
        x = msg.wrench.force.x
        return [x] if math.isfinite(x) else None


class JointCommandCodec:
    """Queue command: ``sensor_msgs/msg/JointState`` with the service vector in position."""

    type_name = 'sensor_msgs/msg/JointState'

    def __init__(self, action_dim: int, names=None):
        from sensor_msgs.msg import JointState
        self.msg_class = JointState
        self.action_dim = int(action_dim)
        self.names = list(names) if names is not None else [f'queue_{i + 1}' for i in range(self.action_dim)]

    def new_message(self):
        msg = self.msg_class()
        msg.name = list(self.names)
        return msg

    def fill(self, msg, row) -> None:
        msg.position = array.array('d', row.tolist())

    def action(self, msg):
        pos = msg.position
        if len(pos) != self.action_dim:
            return None
        values = pos.tolist()
        for v in values:
            if not math.isfinite(v):
                return None
        return values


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


DEFAULT_EXECUTOR = 'events'


def make_executor(kind: str | None = None, context=None):
    """The executor for our nodes: ``events`` (rclpy.experimental.EventsExecutor) or ``single``.

    Chosen by measurement (bench/ros_loop.py): the EventsExecutor is the faster one here. The
    environment variable IMPROPER_MIXER_EXECUTOR overrides the default.
    """
    kind = kind or os.environ.get('IMPROPER_MIXER_EXECUTOR', DEFAULT_EXECUTOR)
    if kind == 'events':
        from rclpy.experimental import EventsExecutor
        return EventsExecutor(context=context)
    if kind == 'single':
        return SingleThreadedExecutor(context=context)
    raise ValueError(f"IMPROPER_MIXER_EXECUTOR must be 'events' or 'single', got {kind!r}")


def spin_nodes(nodes, executor=None, until=None) -> None:
    """Spin ``nodes`` on one executor until shutdown, or until ``until()`` turns true."""
    executor = executor or make_executor()
    for n in nodes:
        executor.add_node(n)
    # A spin_once loop, never executor.spin(): rclpy 7.1.6's EventsExecutor.spin() busy-waits
    # (a core at 30-100 % while idle) and ignores the context's shutdown, so SIGINT could not stop
    # it; its spin_once(timeout) blocks properly and returns on shutdown.
    context = executor.context if hasattr(executor, 'context') else None
    ok = (lambda: context.ok()) if context is not None else rclpy.ok
    try:
        while ok() and (until is None or not until()):
            executor.spin_once(timeout_sec=0.1)
    finally:
        for n in nodes:
            executor.remove_node(n)
        shutdown = getattr(executor, 'shutdown', None)
        if shutdown is not None:
            shutdown()


def run_node(factory, args=None) -> int:
    """``main`` of a node process in the ros2/examples style: init, spin, clean exit on SIGINT/SIGTERM."""
    node = None
    try:
        rclpy.init(args=args)
        node = factory()
        spin_nodes([node])
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            closer = getattr(node, 'close', None)
            if closer is not None:
                closer()
            node.destroy_node()
        rclpy.try_shutdown()
    return 0
