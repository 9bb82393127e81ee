"""The mixer with command types improper_mixer.cdr has no reader for (its generic path).

The demo plants' command types (JointState, WrenchStamped) are validated on numbers read from the
bytes; any other type is deserialised for validation. Either way the bytes a controller sent are
what is forwarded. Here, in one process on a private domain, with stand-in plant and controllers:

* lockstep with ``geometry_msgs/msg/TwistStamped`` (stamped, generic): every forwarded command is
  the selected controller's command for that stamp, bit for bit, and a rogue controller's
  commands (NaN in angular.z, or linear.x beyond ``command_limit``) are never forwarded but
  counted, each of its ticks redrawn to a good controller;
* realtime with ``geometry_msgs/msg/Twist`` (unstamped): every forwarded command is one a good
  controller sent, never the rogue's.
"""
from __future__ import annotations

import math
import time

import pytest

rclpy = pytest.importorskip('rclpy')

from geometry_msgs.msg import Twist, TwistStamped  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.serialization import deserialize_message  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402

from improper_mixer.mixer_node import MixerNode  # noqa: E402
from improper_mixer.ros_util import STREAM_QOS, set_stamp, stamp_ns  # noqa: E402
from test_bag_common import graph, wait_for  # noqa: E402,F401 - graph is a fixture

NAMES = ['good_a', 'good_b', 'rogue']
T = 5          # ticks per episode
EPISODES = 2   # per update (score estimator)
ITERATIONS = 3
LIMIT = 100.0


def mixer_params(**extra):
    p = {'controllers': NAMES, 'reset_service': '', 'estimator': 'score', 'episodes': EPISODES,
         'episode_length': T, 'iterations': ITERATIONS, 'learning_rate': 0.01, 'command_limit': LIMIT}
    p.update(extra)
    return [Parameter(k, value=v) for k, v in p.items()]


def command_of(name: str, k: int, cls):
    """Controller ``name``'s k-th command: good ones distinct per k, the rogue's always invalid."""
    msg = cls()
    twist = msg.twist if cls is TwistStamped else msg
    if name == 'rogue':
        if k % 2:
            twist.angular.z = math.nan
        else:
            twist.linear.x = 10 * LIMIT
    else:
        twist.linear.x = float(k % 50) + (0.25 if name == 'good_a' else 0.5)  # within the limit
        twist.angular.z = -1.0
    return msg


def run_until_done(g, mixer, timeout=60.0):
    """Let the graph fixture's background executor run until the mixer finished and the last
    messages in flight arrived, then stop it: the records the checks read no longer change."""
    wait_for(lambda: mixer.done.done(), timeout, 'the mixer to finish')
    time.sleep(0.1)
    g.stop_spinning()


def test_lockstep_generic_stamped_type_forwards_the_selected_command(graph):
    g = graph
    mixer = g.add(MixerNode(namespace='/generic', context=g.context, parameter_overrides=mixer_params(
        command_type='geometry_msgs/msg/TwistStamped')))
    plant = g.node('plant', namespace='/generic')
    sent = {n: {} for n in NAMES}             # stamp -> the command each controller sent
    selected, forwarded = {}, {}              # stamp -> last selected index / forwarded commands
    state_pub = plant.create_publisher(JointState, 'plant/state', STREAM_QOS)
    reward_pub = plant.create_publisher(JointState, 'plant/reward', STREAM_QOS)
    clock = {'stamp': 1_000_000, 'ticks': 0}

    def publish_state():
        msg = JointState(name=['x'], position=[float(clock['ticks'])])
        set_stamp(msg.header.stamp, clock['stamp'])
        state_pub.publish(msg)

    def on_command(buf):
        msg = deserialize_message(buf, TwistStamped)
        s = stamp_ns(msg.header.stamp)
        forwarded.setdefault(s, []).append(bytes(buf))
        if s != clock['stamp']:
            return
        reward = JointState(name=['reward', 'terminated'], position=[-msg.twist.linear.x, 0.0])
        set_stamp(reward.header.stamp, s)
        reward_pub.publish(reward)
        clock['stamp'] += 1_000_000
        clock['ticks'] += 1
        publish_state()

    plant.create_subscription(TwistStamped, 'plant/command', on_command, STREAM_QOS, raw=True)
    plant.create_timer(0.05, publish_state)  # until the mixer answers (it ignores repeats)
    probe = g.node('probe', namespace='/generic')
    probe.create_subscription(JointState, 'mixer/selected',
                              lambda m: selected.__setitem__(stamp_ns(m.header.stamp), int(m.position[0])),
                              STREAM_QOS)
    for name in NAMES:
        ctl = g.node(name, namespace='/generic')
        pub = ctl.create_publisher(TwistStamped, f'{name}/command', STREAM_QOS)

        def on_state(m, name=name, pub=pub):
            s = stamp_ns(m.header.stamp)
            cmd = command_of(name, int(m.position[0]), TwistStamped)
            cmd.header.stamp = m.header.stamp
            sent[name][s] = cmd
            pub.publish(cmd)
        ctl.create_subscription(JointState, 'plant/state', on_state, STREAM_QOS)
    run_until_done(g, mixer)
    result = mixer.result()
    assert result['iterations'] == ITERATIONS and result['exit_code'] == 0
    assert result['ticks'] == ITERATIONS * EPISODES * T
    assert result['selection_counts'][2] == 0 and result['rejected_commands'][2] > 0
    assert len(forwarded) == result['ticks']
    for s, cmds in forwarded.items():
        assert len(cmds) == 1, f'tick {s} forwarded {len(cmds)} times'
        name = NAMES[selected[s]]
        assert name != 'rogue'
        got = deserialize_message(cmds[0], TwistStamped)
        assert got == sent[name][s], f'tick {s}: not {name}\'s command'


def test_realtime_generic_unstamped_type_forwards_only_valid_commands(graph):
    g = graph
    mixer = g.add(MixerNode(namespace='/generic', context=g.context, parameter_overrides=mixer_params(
        command_type='geometry_msgs/msg/Twist', mode='realtime', rate=100.0)))
    plant = g.node('plant', namespace='/generic')
    forwarded = []
    plant.create_subscription(Twist, 'plant/command', lambda buf: forwarded.append(deserialize_message(buf, Twist)),
                              STREAM_QOS, raw=True)
    reward_pub = plant.create_publisher(JointState, 'plant/reward', STREAM_QOS)
    plant.create_timer(0.01, lambda: reward_pub.publish(JointState(name=['reward', 'terminated'],
                                                                   position=[-1.0, 0.0])))
    good = set()
    for name in NAMES:
        ctl = g.node(name, namespace='/generic')
        pub = ctl.create_publisher(Twist, f'{name}/command', STREAM_QOS)
        count = {'k': 0}

        def tick(name=name, pub=pub, count=count):
            cmd = command_of(name, count['k'], Twist)
            count['k'] += 1
            if name != 'rogue':
                good.add(cmd.linear.x)
            pub.publish(cmd)
        ctl.create_timer(0.004, tick)
    run_until_done(g, mixer)
    result = mixer.result()
    assert result['iterations'] == ITERATIONS and result['exit_code'] == 0
    assert result['selection_counts'][2] == 0 and result['rejected_commands'][2] > 0
    assert sum(result['selection_counts']) > 0
    real = [c for c in forwarded if c != Twist()]  # not the safe command (sent before any command came)
    assert real
    for c in real:
        assert c.linear.x in good and c.angular.z == -1.0 and not math.isnan(c.angular.z)
