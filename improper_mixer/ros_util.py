"""Small rclpy helpers shared by the project's nodes (the only place executors are chosen)."""
from __future__ import annotations

import sys

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.task import Future
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

__all__ = ['make_executor', 'spin', 'stamp_ns', 'set_stamp', 'STREAM_QOS', 'LATCHED_QOS']

# Lockstep traffic: reliable, deep enough that a burst is never dropped by a slow subscriber.
STREAM_QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                        history=HistoryPolicy.KEEP_LAST, durability=DurabilityPolicy.VOLATILE)
# Latched: late joiners (ros2 topic echo, the recorder) get the last value.
LATCHED_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         history=HistoryPolicy.KEEP_LAST, durability=DurabilityPolicy.TRANSIENT_LOCAL)


def make_executor(kind: str = 'events'):
    """``events`` (rclpy.experimental.EventsExecutor, measured ~10x faster here) or ``single``."""
    if kind == 'events':
        from rclpy.experimental import EventsExecutor
        return EventsExecutor()
    if kind == 'single':
        return SingleThreadedExecutor()
    raise ValueError(f"executor must be 'events' or 'single', got {kind!r}")


def spin(nodes, executor: str = 'events', until=None) -> None:
    """Spin nodes until shutdown (SIGINT/SIGTERM) or until the future ``until`` completes."""
    ex = make_executor(executor)
    for n in nodes:
        ex.add_node(n)
    # A spin_once loop, not ex.spin() / spin_until_future_complete(): with rclpy 7.1.6 the
    # EventsExecutor's blocking spins busy-wait (a core while idle) and never see the context's
    # shutdown, so SIGINT/SIGTERM could not stop the node; spin_once(timeout) behaves.
    try:
        while ex.context.ok() and (until is None or not until.done()):
            ex.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        ex.shutdown()


def stamp_ns(stamp) -> int:
    """builtin_interfaces/Time as integer nanoseconds (exact, unlike float seconds)."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def set_stamp(stamp, ns: int) -> None:
    stamp.sec, stamp.nanosec = divmod(int(ns), 1_000_000_000)


def fail(node_name: str, message: str, code: int = 2):
    """Print a configuration error the way a user sees it, and exit non-zero."""
    print(f'[{node_name}] error: {message}', file=sys.stderr, flush=True)
    if rclpy.ok():
        rclpy.try_shutdown()
    sys.exit(code)
