"""The ``replay`` node: republish a bag's messages with their recorded timing.

``ros2 run improper_mixer replay BAG [--rate R | --as-fast-as-possible] [--topics T ...] [--loop]``

Each recorded message is published as recorded (the serialized bytes, ``Publisher.publish``
accepts ``bytes``) on its topic, with its type and a QoS derived from the recorded offers:
reliability and durability as offered, depth as offered but at least ``--depth`` so that fast
replay drops nothing.
Message ``k`` is sent ``(t_k - t_0) / R`` seconds after the start (``t`` = log time); ``--rate 0``
or ``--as-fast-as-possible`` removes the waiting. ``/clock`` (rosgraph_msgs/msg/Clock) carries the
bag time: before every message whose time advanced it, and at ``--clock-rate`` Hz while waiting,
so ``use_sim_time`` nodes follow the bag. A recorded ``/clock`` topic is not replayed unless
named in ``--topics`` (then no clock is generated). ``BAG`` is a bag directory or a bare
``.mcap``; ``--topics`` takes full names or suffixes (``mixer/probabilities``).
"""
from __future__ import annotations

import argparse
import sys
import time
from typing import Dict, List, Optional, Sequence

import rclpy
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.utilities import remove_ros_args
from rosgraph_msgs.msg import Clock

from ..ros_types import message_class
from .reader import TopicInfo, bag_info, match_topics, read_messages

__all__ = ['Replay', 'build_parser', 'replay_qos', 'main']

CLOCK_TOPIC = '/clock'
MATCH_SETTLE_S = 0.3   # see Replay.wait_for_subscribers


def replay_qos(topic: TopicInfo, min_depth: int = 1000) -> QoSProfile:
    """Publisher QoS for a recorded topic: the offered reliability and durability.

    The depth is the recorded one but at least ``min_depth``, also for latched
    (transient_local) topics: fast replay then loses nothing, at the price that a subscriber
    joining late receives up to ``depth`` past samples of a latched topic instead of one.
    """
    offers = topic.offered_qos_profiles or []
    best_effort = any(str(o.get('reliability', '')).lower() == 'best_effort' for o in offers)
    transient = bool(offers) and all(
        str(o.get('durability', '')).lower() == 'transient_local' for o in offers)
    depths = [int(o.get('depth', 0) or 0) for o in offers
              if str(o.get('history', '')).lower() == 'keep_last']
    depth = max(depths) if depths and min(depths) > 0 else 0
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=max(depth, int(min_depth), 1),
        reliability=ReliabilityPolicy.BEST_EFFORT if best_effort else ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if transient else DurabilityPolicy.VOLATILE)


class Replay(Node):
    """Publishers for the replayed topics of one bag, and the playback loop.

    Parameters
    ----------
    bag : str or path
        Bag directory or ``.mcap`` file.
    topics : list of str, optional
        Names or suffixes to replay (default: every recorded topic).
    clock : bool
        Publish ``/clock`` from the bag's times (off when ``/clock`` itself is replayed).
    depth : int
        Minimum publisher depth (see :func:`replay_qos`).

    Raises
    ------
    FileNotFoundError, ValueError
        Missing bag, a damaged one (not MCAP, a chunk failing its CRC or decompression),
        unknown topic, or a type that is not installed.
    """

    def __init__(self, bag, *, topics: Optional[Sequence[str]] = None, clock: bool = True,
                 depth: int = 1000, node_name: str = 'replay', **kwargs):
        info = bag_info(bag, from_files=True, verify=True)
        if info.problems:  # found before anything is published, not by a decoder mid-replay
            raise ValueError(f'bag {bag} is damaged, not replaying it: {info.problems[0]}')
        recorded = [t.name for t in info.topics]
        if topics:
            names = match_topics(recorded, topics)
        else:
            names = [t for t in recorded if not (clock and t == CLOCK_TOPIC)]
        super().__init__(node_name, **kwargs)
        self.bag = bag
        self.topics = [t for t in info.topics if t.name in names]
        self.clock = clock and CLOCK_TOPIC not in names
        self._pubs: Dict[str, object] = {}
        for topic in self.topics:
            self._pubs[topic.name] = self.create_publisher(
                message_class(topic.type), topic.name, replay_qos(topic, depth))
        self._clock_pub = self.create_publisher(Clock, CLOCK_TOPIC, 100) if self.clock else None
        self.published = 0

    def wait_for_subscribers(self, timeout: float) -> bool:
        """Wait until every publisher has a matched subscription (at most ``timeout`` s), and has
        kept it for ``MATCH_SETTLE_S``.

        A publisher counts a subscription as matched once it has discovered the reader; the reader
        may not have discovered the publisher yet, and drops what comes before (volatile topics:
        the first messages, the first ``/clock``, were lost that way). The settle covers that half."""
        deadline = time.monotonic() + timeout
        pubs = list(self._pubs.values()) + ([self._clock_pub] if self._clock_pub else [])
        matched_since = None
        while time.monotonic() < deadline and self.context.ok():
            if all(p.get_subscription_count() > 0 for p in pubs):
                if matched_since is None:
                    matched_since = time.monotonic()
                if time.monotonic() - matched_since >= MATCH_SETTLE_S:
                    return True
            else:
                matched_since = None
            time.sleep(0.01)
        return all(p.get_subscription_count() > 0 for p in pubs)

    def _publish_clock(self, stamp_ns: int) -> None:
        msg = Clock()
        msg.clock.sec, msg.clock.nanosec = divmod(int(stamp_ns), 1_000_000_000)
        self._clock_pub.publish(msg)

    def play(self, rate: float = 1.0, loop: bool = False, clock_rate: float = 40.0) -> int:
        """Publish the bag once (or forever with ``loop``); returns the messages published."""
        names = list(self._pubs)
        while self.context.ok():
            wall0 = time.monotonic()
            bag0 = None
            last_clock = None
            for msg in read_messages(self.bag, names):
                if not self.context.ok():
                    break
                if bag0 is None:
                    bag0 = msg.log_time
                if rate > 0:
                    target = wall0 + (msg.log_time - bag0) / 1e9 / rate
                    while self.context.ok():
                        now = time.monotonic()
                        if now >= target:
                            break
                        step = target - now
                        if self.clock and clock_rate > 0:
                            step = min(step, 1.0 / clock_rate)
                        time.sleep(step)
                        if self.clock and clock_rate > 0 and time.monotonic() < target:
                            stamp = bag0 + int((time.monotonic() - wall0) * rate * 1e9)
                            if last_clock is None or stamp > last_clock:
                                self._publish_clock(stamp)
                                last_clock = stamp
                if self.clock and (last_clock is None or msg.log_time > last_clock):
                    self._publish_clock(msg.log_time)
                    last_clock = msg.log_time
                self._pubs[msg.topic].publish(msg.data)
                self.published += 1
            if not loop or bag0 is None:
                break
        return self.published

    def wait_for_acks(self, timeout: float = 5.0) -> bool:
        """Wait until reliable subscribers acknowledged everything (before exiting)."""
        pubs = list(self._pubs.values()) + ([self._clock_pub] if self._clock_pub else [])
        deadline = time.monotonic() + timeout
        done = True
        for pub in pubs:
            left = max(0.0, deadline - time.monotonic())
            done = pub.wait_for_all_acked(Duration(seconds=left)) and done
        return done


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog='replay', description='Republish a recorded bag (MCAP, rosbag2 layout).')
    parser.add_argument('bag', help='bag directory or .mcap file')
    parser.add_argument('--rate', type=float, default=1.0,
                        help='playback rate factor (0 = as fast as possible)')
    parser.add_argument('--as-fast-as-possible', action='store_true',
                        help='do not wait between messages (same as --rate 0)')
    parser.add_argument('--topics', nargs='+', metavar='TOPIC',
                        help='topics to replay: full names or suffixes (default: all)')
    parser.add_argument('--loop', action='store_true', help='replay again and again')
    parser.add_argument('--no-clock', action='store_true', help='do not publish /clock')
    parser.add_argument('--clock-rate', type=float, default=40.0,
                        help='/clock rate while waiting for the next message (Hz)')
    parser.add_argument('--depth', type=int, default=1000,
                        help='minimum publisher depth (history kept for reliable delivery)')
    parser.add_argument('--wait-for-subscribers', type=float, default=0.0, metavar='SECONDS',
                        help='first wait (at most SECONDS) until every topic has a subscriber')
    parser.add_argument('--delay', type=float, default=0.0, metavar='SECONDS',
                        help='sleep before playing')
    return parser


def main(args: Optional[List[str]] = None) -> int:
    """Entry point of ``ros2 run improper_mixer replay`` (``args`` is argv-like)."""
    argv = list(sys.argv if args is None else args)
    opts = build_parser().parse_args(remove_ros_args(argv)[1:])
    if opts.rate < 0:
        print('replay: error: --rate must be >= 0', file=sys.stderr)
        return 2
    rate = 0.0 if opts.as_fast_as_possible else opts.rate
    rclpy.init(args=argv)
    node = None
    code = 0
    try:
        node = Replay(opts.bag, topics=opts.topics, clock=not opts.no_clock, depth=opts.depth)
        if opts.wait_for_subscribers > 0 and not node.wait_for_subscribers(
                opts.wait_for_subscribers):
            node.get_logger().warn('not every topic has a subscriber; replaying anyway')
        if opts.delay > 0:
            time.sleep(opts.delay)
        count = node.play(rate=rate, loop=opts.loop, clock_rate=opts.clock_rate)
        if node.context.ok():
            node.wait_for_acks()
            node.get_logger().info(f'replayed {count} messages from {opts.bag}')
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (FileNotFoundError, ValueError) as exc:
        print(f'replay: error: {exc}', file=sys.stderr)
        code = 2
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == '__main__':
    sys.exit(main())
