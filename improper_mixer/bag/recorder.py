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
    subscribed as soon as a publisher appears). A topic of known type is subscribed as soon as a
    publisher appears too, with the publishers' QoS (reliable / transient-local if all offer it),
    as ``ros2 bag record`` does, unless it is ``latched``.
latched : list of str
    Topic suffixes subscribed at once, ``transient_local``, before any publisher is known: their
    last sample is received whenever it was published (default ``[mixer/probabilities]``).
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

The sync and discovery timers run on the steady clock whatever ``use_sim_time`` says, so the
recorder subscribes before the first ``/clock`` and keeps syncing after the last one.
While it records, the bag directory is locked (see :class:`~improper_mixer.bag.writer.BagWriter`):
``improper-mixer-bag reindex`` refuses it until the recorder has exited.

Log time (and publish time) is the receive time on the node clock: ``/clock`` when
``use_sim_time`` is true, else the system time. (The middleware's source/reception timestamps are
not used: rclpy 7.1.6's EventsExecutor mishandles callbacks that take a MessageInfo, which
:func:`improper_mixer.ros_util.subscribe_with_info` works around for the mixer's inputs.)
Under a standard rclpy executor each callback also takes every further message the middleware
holds (``Subscription.handle.take_message``), which multiplies the rate the node keeps up with;
the EventsExecutor takes messages itself. SIGINT/SIGTERM drain what the middleware already
holds (the topics taking turns, so a flooded one cannot use up the drain's time) and close the
bag cleanly.
"""
from __future__ import annotations

import datetime
import signal
import sys
import threading
import time
from typing import Dict, List, Optional

import rclpy
import yaml
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.clock import Clock, ClockType
from rclpy.executors import Executor, ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

from ..ros_types import message_class
from .writer import DEFAULT_CHUNK_SIZE, BagWriter

__all__ = ['Recorder', 'main']

_IGNORED = ('/rosout', '/parameter_events')
# Messages taken per callback before the executor gets control back: enough to make the
# executor's per-callback cost negligible, few enough (tens of ms) that a flooded topic does
# not hold up the others' callbacks for long.
_DRAIN_LIMIT = 1000
DISCOVERY_PERIOD = 0.1  # s between two graph queries while topics wait for a publisher


def _take(subscription) -> Optional[bytes]:
    """The next serialized message the middleware holds for a raw subscription, or None.

    This is the call rclpy's own executors make; any failure (context already shut down,
    handle destroyed) just means there is nothing more to take.
    """
    try:
        with subscription.handle:
            taken = subscription.handle.take_message(subscription.msg_type, True)
    except Exception:  # noqa: BLE001
        return None
    return None if taken is None else taken[0]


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
        stamp = datetime.datetime.now().strftime('%Y_%m_%d-%H_%M_%S')

        def fixed(text, dynamic_typing=False):
            # read-only: a recording's settings cannot change under it (ros2 param set is refused)
            return ParameterDescriptor(description=text, read_only=True, dynamic_typing=dynamic_typing)
        self.declare_parameter('bag', f'rosbag2_{stamp}', fixed('bag directory to write'))
        self.declare_parameter('topics', None, fixed("topics to record, or ['all']", True))
        self.declare_parameter('types', Parameter.Type.STRING_ARRAY,
                               fixed('message type of each topic (same order); discovered when empty'))
        self.declare_parameter('latched', ['mixer/probabilities'], fixed('topics subscribed transient-local'))
        self.declare_parameter('depth', 10000, fixed('subscription history depth'))
        self.declare_parameter('chunk_size', DEFAULT_CHUNK_SIZE, fixed('MCAP chunk size in bytes'))
        self.declare_parameter('compression', 'zstd', fixed('MCAP chunk compression: zstd, lz4 or none'))
        self.declare_parameter('run_parameters', '', fixed("JSON of the run's parameters, kept in the bag"))
        self.declare_parameter('sync_interval', 1.0, fixed('s between syncs of the file and metadata.yaml'))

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
        # Steady time, not the node clock: under use_sim_time a ROS-time timer fires only while
        # /clock advances, so nothing would be discovered before the first /clock and nothing
        # synced after the last one (a crash then loses everything since).
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        period = max(0.05, min(0.5, self.writer.sync_interval))
        self._timer = self.create_timer(period, self._on_sync_timer, clock=self._steady)
        self._discovery_timer = self.create_timer(DISCOVERY_PERIOD, self._on_discovery_timer,
                                                  clock=self._steady)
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
    def _is_latched(self, name: str) -> bool:
        return any(name.endswith('/' + s) or name == '/' + s for s in self._latched if s)

    def _qos_for(self, topic: _Topic):
        """Requested QoS (matching the publishers) and the offers to store, if known."""
        offers = self.get_publishers_info_by_topic(topic.name)
        latched = self._is_latched(topic.name)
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
        clock = self.get_clock().handle  # Clock.now() builds a Time object: 3x the cost

        def on_message(data, topic=topic):
            if not topic.added:
                self._add_topic(topic, self.get_publishers_info_by_topic(topic.name))
            handle_one(data)
            if not isinstance(self.executor, Executor):
                return  # the EventsExecutor takes messages itself: draining would break it
            for _ in range(_DRAIN_LIMIT):
                taken = _take(topic.subscription)
                if taken is None:
                    return
                handle_one(taken)

        def handle_one(data, name=topic.name):
            with clock:
                now = clock.get_now().nanoseconds
            writer.write(name, data, now)

        topic.handle = handle_one
        topic.subscription = self.create_subscription(
            message_class(topic.type_name), topic.name, on_message, request, raw=True)
        self.get_logger().debug(f'subscribed {topic.name} [{topic.type_name}] {request.durability.name.lower()}'
                                f' ({len(offers)} publishers known)')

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
            if (topic.type_name is not None and not self._is_latched(topic.name)
                    and not self.get_publishers_info_by_topic(topic.name)):
                # subscribed once a publisher is known, with its QoS, as rosbag2 does: a reader
                # made before the offers are known is volatile and would miss what
                # transient-local writers keep for late joiners (the fleet's plans and results;
                # a recorder started into a loaded graph took over 2 s to discover their writers)
                continue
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

    def _on_discovery_timer(self) -> None:
        if self._closed:
            return
        if self._record_all or any(t.subscription is None for t in self._topics.values()):
            self._subscribe_known()

    def _on_sync_timer(self) -> None:
        if not self._closed:
            self.writer.maybe_sync()

    # --------------------------------------------------------------------- closing
    def drain(self, timeout: float = 2.0) -> int:
        """Take and write the messages the middleware already holds; returns how many.

        The topics take turns, one message each per round, until every one is empty or
        ``timeout`` seconds have passed (publishers may keep going): a flooded topic then
        cannot use up the time while the messages of the others stay untaken.
        """
        taken_total = 0
        deadline = time.monotonic() + timeout
        pending = [t for t in self._topics.values() if t.subscription]
        while pending and time.monotonic() < deadline:
            still = []
            for topic in pending:
                taken = _take(topic.subscription)
                if taken is None:
                    continue
                if not topic.added:
                    self._add_topic(topic, [])
                topic.handle(taken)
                taken_total += 1
                still.append(topic)
            pending = still
        return taken_total

    def close(self) -> None:
        """Drain the subscriptions and finish the bag (idempotent)."""
        if self._closed:
            return
        self._closed = True
        drained = self.drain()
        for topic in self._topics.values():
            if topic.type_name and not topic.added and topic.subscription:
                self._add_topic(topic, [])
        self.writer.close()
        text = (f'closed {self.writer.directory}: {self.writer.message_count} messages on '
                f'{len(self.writer.topics)} topics ({drained} taken while closing)')
        if self.context.ok():
            self.get_logger().info(text)
        else:  # after SIGINT the context is shut down and /rosout is gone
            print(f'[recorder] {text}', file=sys.stderr)

    def destroy_node(self) -> None:
        self.close()
        super().destroy_node()


def main(args=None) -> int:
    """Entry point of ``ros2 run improper_mixer recorder``.

    SIGINT and SIGTERM stop the spin loop but keep the ROS context alive (rclpy's own handlers
    would shut it down first), so that :meth:`Recorder.close` can still take what the
    middleware already received before finishing the bag.
    """
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set())
                for sig in (signal.SIGINT, signal.SIGTERM)}
    recorder = None
    executor = None
    code = 0
    try:
        recorder = Recorder()
        executor = SingleThreadedExecutor()
        executor.add_node(recorder)
        while not stop.is_set() and rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ValueError, OSError) as exc:  # bad parameter, bag busy/existing/not writable
        print(f'recorder: error: {exc}', file=sys.stderr)
        code = 2
    finally:
        if recorder is not None:
            if executor is not None:
                executor.remove_node(recorder)
            recorder.destroy_node()  # drains and closes the bag
        if executor is not None:
            executor.shutdown()
        rclpy.try_shutdown()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return code


if __name__ == '__main__':
    sys.exit(main())
