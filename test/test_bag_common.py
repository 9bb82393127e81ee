"""Helpers shared by the bag tests (no tests here): sample messages, comparison, processes."""
from __future__ import annotations

import array
import os
import pathlib
import signal
import subprocess
import threading
import time

import numpy as np
import pytest
import yaml

BASE_NS = 1_700_000_000_000_000_000


def sample_messages():
    """(topic, type, message, log_time) of several std/sensor/geometry/diagnostic types."""
    from builtin_interfaces.msg import Time
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from geometry_msgs.msg import Twist, WrenchStamped
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension, String

    out = []
    for i in range(30):
        t = BASE_NS + i * 10_000_000
        stamp = Time(sec=1_700_000_000 + i, nanosec=123 * i)
        probs = Float64MultiArray(data=[0.2 + 0.01 * i, 0.3, 0.5 - 0.01 * i])
        probs.layout.dim = [MultiArrayDimension(label='lqr,pid,bang', size=3, stride=3)]
        probs.layout.data_offset = i
        state = JointState(name=['cart', 'pole'], position=[0.1 * i, -0.2 * i],
                           velocity=[1.5, -2.5], effort=[])
        state.header.stamp = stamp
        state.header.frame_id = 'world'
        wrench = WrenchStamped()
        wrench.header.stamp = stamp
        wrench.wrench.force.x = 10.0 - i
        wrench.wrench.torque.z = 0.25 * i
        diag = DiagnosticArray(status=[
            DiagnosticStatus(level=bytes([i % 3]), name=f'controller_{j}', message='alive',
                             hardware_id='sim',
                             values=[KeyValue(key='rate', value=f'{100 + i}'),
                                     KeyValue(key='selections', value=str(i * j))])
            for j in range(2)])
        diag.header.stamp = stamp
        twist = Twist()
        twist.linear.x, twist.angular.z = float(i), -float(i)
        out += [
            ('/queues_equal/mixer/probabilities', 'std_msgs/msg/Float64MultiArray', probs, t),
            ('/queues_equal/plant/state', 'sensor_msgs/msg/JointState', state, t + 1),
            ('/queues_equal/plant/command', 'geometry_msgs/msg/WrenchStamped', wrench, t + 2),
            ('/diagnostics', 'diagnostic_msgs/msg/DiagnosticArray', diag, t + 3),
            ('/clock', 'rosgraph_msgs/msg/Clock', Clock(clock=stamp), t + 4),
            ('/cmd_vel', 'geometry_msgs/msg/Twist', twist, t + 5),
            ('/chatter', 'std_msgs/msg/String', String(data=f'hello {i} ünï'), t + 6),
        ]
    return out


def write_sample_bag(directory, *, metadata=None, type_hashes=None, **kwargs):
    """Write :func:`sample_messages` with :class:`BagWriter`; returns the message list."""
    from rclpy.qos import DurabilityPolicy, QoSProfile

    from improper_mixer.bag.writer import BagWriter, serialize

    messages = sample_messages()
    with BagWriter(directory, metadata=metadata, **kwargs) as bag:
        for topic, type_name, _, _ in messages:
            if topic not in bag.topics:
                latched = topic.endswith('mixer/probabilities')
                qos = QoSProfile(depth=1 if latched else 100, durability=(
                    DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE))
                bag.add_topic(topic, type_name, qos,
                              type_hash=(type_hashes or {}).get(type_name, ''))
        for topic, _, msg, t in messages:
            bag.write(topic, serialize(msg), t, t - 1000)
    return messages


def plain(value, template=None):
    """Plain Python data of an rclpy message (``template`` guides a rosbags object)."""
    if template is None:
        template = value
    if hasattr(template, 'get_fields_and_field_types'):
        return {name: plain(getattr(value, name), getattr(template, name))
                for name in template.get_fields_and_field_types()}
    if isinstance(value, (bytes, bytearray)):
        return list(value) if len(value) != 1 else value[0]
    if isinstance(value, (array.array, np.ndarray)):
        return [v.item() if hasattr(v, 'item') else v for v in value]
    if isinstance(value, (list, tuple)):
        tmpl = list(template) if isinstance(template, (list, tuple)) else [None] * len(value)
        return [plain(v, t if t is not None else v) for v, t in zip(value, tmpl)]
    if hasattr(value, 'item'):
        return value.item()
    return value


def read_metadata(bag) -> dict:
    return yaml.safe_load((pathlib.Path(bag) / 'metadata.yaml').read_text())[
        'rosbag2_bagfile_information']


def wait_for(predicate, timeout: float, what: str, interval: float = 0.02):
    """Poll ``predicate`` until it is truthy; fail the test with ``what`` on timeout."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    value = predicate()
    if not value:
        pytest.fail(f'timed out after {timeout} s waiting for {what}')
    return value


def metadata_count(bag) -> int:
    try:
        return int(read_metadata(bag)['message_count'])
    except (OSError, KeyError, TypeError, yaml.YAMLError):
        return -1


def start_process(argv, log_path):
    """Start a child in its own session (signals reach only it); output goes to ``log_path``."""
    log = open(log_path, 'w')
    proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, env=dict(os.environ),
                            start_new_session=True)
    proc.log_path = log_path
    proc.log_file = log
    return proc


def stop_process(proc, sig=signal.SIGINT, timeout: float = 10.0) -> int:
    """Send ``sig`` to the child (by PID) and wait for it; SIGKILL if it does not exit."""
    if proc.poll() is None:
        os.kill(proc.pid, sig)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(5)
    proc.log_file.close()
    return proc.returncode


def process_log(proc) -> str:
    if not proc.log_file.closed:
        proc.log_file.flush()
    return pathlib.Path(proc.log_path).read_text()


class Graph:
    """An rclpy context of its own with a background executor, for in-process test nodes."""

    def __init__(self):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.nodes = []
        self._stop = False
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self):
        while not self._stop and self.context.ok():
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception:  # noqa: BLE001 - shutdown races end the loop
                if self._stop or not self.context.ok():
                    break
                raise

    def node(self, name, **kwargs):
        from rclpy.node import Node
        node = Node(name, context=self.context, **kwargs)
        self.add(node)
        return node

    def add(self, node):
        self.nodes.append(node)
        self.executor.add_node(node)
        return node

    def stop_spinning(self):
        """Stop the background executor (the nodes stay): what the callbacks record stops changing."""
        self._stop = True
        self._thread.join(5)

    def close(self):
        self.stop_spinning()
        for node in self.nodes:
            self.executor.remove_node(node)
            node.destroy_node()
        self.executor.shutdown()
        self.context.try_shutdown()


@pytest.fixture
def graph(ros_domain):
    g = Graph()
    try:
        yield g
    finally:
        g.close()
