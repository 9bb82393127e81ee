"""The ``recorder`` node: subscribes to graph topics (serialized, ``raw=True``) into a bag.

Run as ``ros2 run improper_mixer recorder --ros-args -p bag:=bags/run1 \\
-p "topics:=[plant/state, mixer/probabilities]" -p "types:=[sensor_msgs/msg/JointState,
std_msgs/msg/Float64MultiArray]"`` (relative names resolve in the node's namespace), or with
``-p topics:=all`` to record every topic of the graph (except ``/rosout`` and
``/parameter_events``).

Parameters
----------
bag : str
    Output directory (default ``rosbag2_<date>-<time>`` in the working directory).
topics : str or list of str
    Topic names, or ``all``. Required.
types : list of str
    Message types, one per topic; missing ones are discovered from the graph (the topic is
    subscribed as soon as a publisher appears).
latched : list of str
    Topic suffixes subscribed ``transient_local`` so their last sample is received even when it
    was published before the recorder started (default ``[mixer/probabilities]``).
depth : int
    keep_last depth of every subscription (default 10000; 0 = keep_all).
chunk_size : int
    MCAP chunk size in bytes (default 1 MiB).
compression : str
    ``zstd`` (default), ``lz4`` or ``none``.
run_parameters : str
    YAML or JSON mapping recorded as the ``improper_mixer.run`` metadata and ``custom_data``.
sync_interval : float
    Seconds between two syncs of the bag (chunk finished, fsync, ``metadata.yaml``).

Log time is the receive time: the node clock (``/clock``) when ``use_sim_time`` is true, else
the middleware's reception timestamp; publish time is the publisher's source timestamp.
SIGINT/SIGTERM drain what the middleware already holds and close the bag cleanly.
"""
from __future__ import annotations

import datetime
import sys
import time
from typing import Dict, List, Optional

import rclpy
import yaml
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from ..ros_types import message_class
from .writer import DEFAULT_CHUNK_SIZE, BagWriter

__all__ = ['Recorder', 'main']

_IGNORED = ('/rosout', '/parameter_events')
_DRAIN_LIMIT = 10000  # messages taken per callback before the executor gets control back


class _Topic:
    """Per-topic recording state."""

    def __init__(self, name: str, type_name: Optional[str]):
        self.name = name
        self.type_name = type_name
        self.subscription = None
        self.added = False
        self.fallback_qos: Optional[QoSProfile] = None
        self.handle = None


class Recorder(Node):
    """A graph node writing every message of its topics into a :class:`BagWriter`.

    Parameters
    ----------
    node_name : str
        Node name (``recorder`` in the project's graph).
    **kwargs
        Passed to :class:`rclpy.node.Node` (e.g. ``parameter_overrides``, ``namespace``).

    Raises
    ------
    ValueError
        Bad parameters (no topics, unequal ``types`` list, unknown type, bad run_parameters).
    FileExistsError
        The bag directory already holds a bag.
    """

    def __init__(self, node_name: str = 'recorder', **kwargs):
        super().__init__(node_name, **kwargs)
        dynamic = ParameterDescriptor(dynamic_typing=True)
        stamp = datetime.datetime.now().strftime('%Y_%m_%d-%H_%M_%S')
        self.declare_parameter('bag', f'rosbag2_{stamp}')
        self.declare_parameter('topics', None, dynamic)
        self.declare_parameter('types', Parameter.Type.STRING_ARRAY)
        self.declare_parameter('latched', ['mixer/probabilities'])
        self.declare_parameter('depth', 10000)
        self.declare_parameter('chunk_size', DEFAULT_CHUNK_SIZE)
        self.declare_parameter('compression', 'zstd')
        self.declare_parameter('run_parameters', '')
        self.declare_parameter('sync_interval', 1.0)

        topics = self._names('topics')
        types = self._names('types')
        if not topics:
            raise ValueError("parameter 'topics' is required: a list of topic names or 'all'")
        self._record_all = topics == ['all']
        if self._record_all:
            topics = []
        if types and len(types) != len(topics):
            raise ValueError(f"'types' must have one entry per topic: {len(topics)} topics, "
                             f'{len(types)} types')
        self._latched = [s.strip('/') for s in self._names('latched')]
        depth = int(self.get_parameter('depth').value)
        if depth < 0:
            raise ValueError(f"'depth' must be >= 0, got {depth}")
        self._depth = depth
        self._sim_time = bool(self.get_parameter('use_sim_time').value)
        run_parameters = self._run_parameters(str(self.get_parameter('run_parameters').value))

        self._topics: Dict[str, _Topic] = {}
        for i, name in enumerate(topics):
            full = self.resolve_topic_name(name)
            type_name = types[i].strip() if types and types[i].strip() else None
            if type_name is not None:
                message_class(type_name)  # fails early with the type's name
            self._topics[full] = _Topic(full, type_name)

        self.writer = BagWriter(
            str(self.get_parameter('bag').value),
            chunk_size=int(self.get_parameter('chunk_size').value),
            compression=str(self.get_parameter('compression').value),
            metadata=run_parameters,
            sync_interval=float(self.get_parameter('sync_interval').value))
        self._closed = False
        self._subscribe_known()
        period = max(0.05, min(0.5, self.writer.sync_interval))
        self._timer = self.create_timer(period, self._on_timer)
        self.get_logger().info(f'recording to {self.writer.directory}: '
                               f"{'all topics' if self._record_all else sorted(self._topics)}")

    # ------------------------------------------------------------------- parameters
    def _names(self, name: str) -> List[str]:
        try:
            value = self.get_parameter(name).value
        except rclpy.exceptions.ParameterUninitializedException:
            return []
        if value is None:
            return []
        if isinstance(value, str):
            value = value.split(',')
        return [str(v).strip() for v in value if str(v).strip()]

    @staticmethod
    def _run_parameters(text: str) -> Dict[str, object]:
        if not text.strip():
            return {}
        try:
            value = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise ValueError(f"'run_parameters' is not YAML/JSON: {exc}") from None
        if not isinstance(value, dict):
            raise ValueError(f"'run_parameters' must be a mapping, got {type(value).__name__}")
        return value

    # ----------------------------------------------------------------- subscriptions
    def _qos_for(self, topic: _Topic):
        """Requested QoS (matching the publishers) and the offers to store, if known."""
        offers = self.get_publishers_info_by_topic(topic.name)
        latched = any(topic.name.endswith('/' + s) or topic.name == '/' + s
                      for s in self._latched if s)
        if offers:
            reliable = all(o.qos_profile.reliability == ReliabilityPolicy.RELIABLE
                           for o in offers)
            transient = all(o.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL
                            for o in offers)
        else:
            reliable, transient = True, latched
        history = dict(history=HistoryPolicy.KEEP_ALL) if self._depth == 0 else dict(
            history=HistoryPolicy.KEEP_LAST, depth=self._depth)
        request = QoSProfile(
            reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
            durability=(DurabilityPolicy.TRANSIENT_LOCAL if transient
                        else DurabilityPolicy.VOLATILE), **history)
        # What the bag stores when no publisher is known yet: the project's design QoS.
        fallback = QoSProfile(depth=1 if transient else 100, reliability=request.reliability,
                              durability=request.durability)
        return request, offers, fallback

    def _add_topic(self, topic: _Topic, offers) -> None:
        hashes = [str(o.topic_type_hash) for o in offers]
        type_hash = next((h for h in hashes if h.startswith('RIHS01_')), '')
        qos = [o.qos_profile for o in offers] or topic.fallback_qos
        self.writer.add_topic(topic.name, topic.type_name, qos, type_hash=type_hash)
        topic.added = True

    def _subscribe(self, topic: _Topic) -> None:
        request, offers, topic.fallback_qos = self._qos_for(topic)
        if offers:
            self._add_topic(topic, offers)
        writer = self.writer
        use_sim_time = self._sim_time
        clock = self.get_clock()

        def on_message(data, info, topic=topic):
            if not topic.added:
                self._add_topic(topic, self.get_publishers_info_by_topic(topic.name))
            handle_one(data, info)
            sub = topic.subscription
            try:
                with sub.handle:
                    for _ in range(_DRAIN_LIMIT):
                        taken = sub.handle.take_message(sub.msg_type, True)
                        if taken is None:
                            break
                        handle_one(*taken)
            except Exception:  # noqa: BLE001 - draining is an optimisation only
                pass

        def handle_one(data, info, name=topic.name):
            if use_sim_time:
                log_time = clock.now().nanoseconds
            else:
                log_time = info.get('received_timestamp') or time.time_ns()
            writer.write(name, data, log_time, info.get('source_timestamp') or log_time,
                         info.get('publication_sequence_number') or 0)

        topic.handle = handle_one
        topic.subscription = self.create_subscription(
            message_class(topic.type_name), topic.name, on_message, request, raw=True)
        self.get_logger().debug(f'subscribed {topic.name} [{topic.type_name}]')

    def _subscribe_known(self) -> None:
        pending = [t for t in self._topics.values() if t.subscription is None]
        graph = None
        if self._record_all or any(t.type_name is None for t in pending):
            graph = dict(self.get_topic_names_and_types())
        if self._record_all:
            for name, types in graph.items():
                if name not in self._topics and name not in _IGNORED and types:
                    self._topics[name] = _Topic(name, types[0])
                    pending.append(self._topics[name])
        for topic in pending:
            if topic.type_name is None:
                types = graph.get(topic.name) if graph else None
                if not types:
                    continue
                if len(types) > 1:
                    self.get_logger().warn(f'{topic.name} has several types {types}; '
                                           f'recording {types[0]}')
                topic.type_name = types[0]
            try:
                self._subscribe(topic)
            except ValueError as exc:  # e.g. a type whose package is not installed
                self.get_logger().error(f'cannot record {topic.name}: {exc}')
                topic.subscription = False

    def _on_timer(self) -> None:
        if self._closed:
            return
        if self._record_all or any(t.subscription is None for t in self._topics.values()):
            self._subscribe_known()
        self.writer.maybe_sync()

    # --------------------------------------------------------------------- closing
    def drain(self) -> int:
        """Take and write every message the middleware already holds; returns the number."""
        taken_total = 0
        for topic in self._topics.values():
            sub = topic.subscription
            if not sub:
                continue
            try:
                with sub.handle:
                    while True:
                        taken = sub.handle.take_message(sub.msg_type, True)
                        if taken is None:
                            break
                        if not topic.added:
                            self._add_topic(topic, [])
                        topic.handle(*taken)
                        taken_total += 1
            except Exception:  # noqa: BLE001 - best effort at shutdown
                continue
        return taken_total

    def close(self) -> None:
        """Drain the subscriptions and finish the bag (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self.drain()
        for topic in self._topics.values():
            if topic.type_name and not topic.added and topic.subscription:
                self._add_topic(topic, [])
        self.writer.close()
        text = (f'closed {self.writer.directory}: {self.writer.message_count} messages on '
                f'{len(self.writer.topics)} topics')
        if self.context.ok():
            self.get_logger().info(text)
        else:  # after SIGINT the context is shut down and /rosout is gone
            print(f'[recorder] {text}', file=sys.stderr)

    def destroy_node(self) -> None:
        self.close()
        super().destroy_node()


def main(args=None) -> int:
    """Entry point of ``ros2 run improper_mixer recorder``."""
    rclpy.init(args=args)
    recorder = None
    code = 0
    try:
        recorder = Recorder()
        rclpy.spin(recorder)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ValueError, FileExistsError, NotADirectoryError) as exc:
        print(f'recorder: error: {exc}', file=sys.stderr)
        code = 2
    finally:
        if recorder is not None:
            recorder.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == '__main__':
    sys.exit(main())
