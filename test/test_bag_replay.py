"""replay: recorded messages come back on their topics, in order, with /clock."""
from __future__ import annotations

import subprocess

import pytest

from test_bag_common import (BASE_NS, graph, process_log, start_process,  # noqa: F401
                             stop_process, wait_for)

from improper_mixer.bag.reader import TopicInfo, read_messages
from improper_mixer.bag.replay import replay_qos
from improper_mixer.bag.writer import BagWriter, serialize


def _make_bag(directory, n=200, spacing_ns=1_000_000):
    """Three topics interleaved, one of them latched; returns [(topic, bytes, log_time)]."""
    from rclpy.qos import DurabilityPolicy, QoSProfile
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray, String

    rows = []
    with BagWriter(directory) as bag:
        bag.add_topic('/run/plant/state', 'sensor_msgs/msg/JointState', QoSProfile(depth=100))
        bag.add_topic('/run/mixer/probabilities', 'std_msgs/msg/Float64MultiArray',
                      QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL))
        bag.add_topic('/chatter', 'std_msgs/msg/String', QoSProfile(depth=10))
        for i in range(n):
            t = BASE_NS + i * spacing_ns
            if i % 20 == 0:
                topic, msg = '/run/mixer/probabilities', Float64MultiArray(data=[i / n, 1 - i / n])
            elif i % 2:
                msg = JointState(name=['q'], position=[float(i)])
                msg.header.stamp.nanosec = i
                topic = '/run/plant/state'
            else:
                topic, msg = '/chatter', String(data=f'm{i}')
            data = serialize(msg)
            bag.write(topic, data, t)
            rows.append((topic, data, t))
    return rows


def _listener(graph, topics, received):
    from rclpy.qos import QoSProfile
    from rosgraph_msgs.msg import Clock

    from improper_mixer.ros_types import message_class
    node = graph.node('listener')
    for topic, type_name in topics:
        node.create_subscription(message_class(type_name), topic,
                                 lambda data, topic=topic: received.append((topic, data)),
                                 QoSProfile(depth=5000), raw=True)
    node.create_subscription(Clock, '/clock', lambda m: received.append(
        ('/clock', m.clock.sec * 10 ** 9 + m.clock.nanosec)), QoSProfile(depth=5000))
    return node


TOPICS = [('/run/plant/state', 'sensor_msgs/msg/JointState'),
          ('/run/mixer/probabilities', 'std_msgs/msg/Float64MultiArray'),
          ('/chatter', 'std_msgs/msg/String')]


def test_replay_publishes_the_same_messages_in_order(tmp_path, graph, install_exe):
    rows = _make_bag(tmp_path / 'bag')
    received = []
    _listener(graph, TOPICS, received)
    proc = start_process([install_exe('replay'), str(tmp_path / 'bag'), '--rate', '0',
                          '--wait-for-subscribers', '10'], tmp_path / 'replay.log')
    try:
        wait_for(lambda: sum(1 for r in received if r[0] != '/clock') == len(rows), 20,
                 'every replayed message')
        code = proc.wait(20)
    finally:
        stop_process(proc)
    assert code == 0, process_log(proc)
    for topic, _ in TOPICS:  # per topic: identical bytes, identical order
        assert [d for t, d in received if t == topic] == [d for t, d, _ in rows if t == topic]
    clocks = [d for t, d in received if t == '/clock']
    times = [t for _, _, t in rows]
    assert clocks == sorted(clocks) and set(clocks) <= set(times)
    assert clocks[0] == times[0] and clocks[-1] == times[-1]
    assert f'replayed {len(rows)} messages' in process_log(proc)


def test_replay_bare_mcap_topic_suffixes_rate_and_loop(tmp_path, graph, install_exe):
    rows = _make_bag(tmp_path / 'bag', n=100, spacing_ns=2_000_000)  # 0.2 s of bag time
    wanted = [r for r in rows if r[0] != '/chatter']
    received = []
    _listener(graph, TOPICS, received)
    proc = start_process([install_exe('replay'), str(tmp_path / 'bag' / 'bag_0.mcap'),
                          '--topics', 'mixer/probabilities', 'plant/state', '--rate', '2',
                          '--loop', '--wait-for-subscribers', '10'], tmp_path / 'replay.log')
    try:
        wait_for(lambda: sum(1 for r in received if r[0] != '/clock') >= 2 * len(wanted), 20,
                 'two loops of the selected topics')
    finally:
        code = stop_process(proc)
    assert code == 0, process_log(proc)
    got = [r for r in received if r[0] != '/clock']
    assert {t for t, _ in got} == {'/run/plant/state', '/run/mixer/probabilities'}
    state = [d for t, d, _ in wanted if t == '/run/plant/state']
    assert [d for t, d in got if t == '/run/plant/state'][:2 * len(state)] == state * 2
    assert any(t == '/clock' for t, _ in received)


def test_replay_errors(tmp_path, ros_domain, install_exe):
    _make_bag(tmp_path / 'bag', n=10)
    exe = install_exe('replay')
    cases = [([str(tmp_path / 'missing')], 'does not exist'),
             ([str(tmp_path / 'bag'), '--topics', 'nope'], "topic 'nope' is not in the bag"),
             ([str(tmp_path / 'bag'), '--rate', '-1'], '--rate must be >= 0')]
    for args, needle in cases:
        out = subprocess.run([exe] + args, capture_output=True, text=True, timeout=20)
        assert out.returncode == 2 and needle in out.stderr, out.stderr
    assert '/run/plant/state' in subprocess.run(
        [exe, str(tmp_path / 'bag'), '--topics', 'nope'], capture_output=True, text=True,
        timeout=20).stderr


def test_replay_qos_follows_the_recorded_offers():
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy
    latched = TopicInfo('/p', 'std_msgs/msg/String', 1, offered_qos_profiles=[
        {'history': 'unknown', 'depth': 0, 'reliability': 'reliable',
         'durability': 'transient_local'}])
    qos = replay_qos(latched, min_depth=1)
    assert qos.durability == DurabilityPolicy.TRANSIENT_LOCAL and qos.depth == 1
    assert replay_qos(latched).depth == 1000
    volatile = TopicInfo('/s', 'std_msgs/msg/String', 1, offered_qos_profiles=[
        {'history': 'keep_last', 'depth': 100, 'reliability': 'best_effort',
         'durability': 'volatile'}])
    qos = replay_qos(volatile, min_depth=500)
    assert qos.reliability == ReliabilityPolicy.BEST_EFFORT and qos.depth == 500
    assert replay_qos(TopicInfo('/n', 'std_msgs/msg/String', 0)).reliability == \
        ReliabilityPolicy.RELIABLE


def test_read_messages_is_in_log_time_order(tmp_path):
    rows = _make_bag(tmp_path / 'bag', n=50)
    assert [(m.topic, m.data, m.log_time) for m in read_messages(tmp_path / 'bag')] == rows
    with pytest.raises(FileNotFoundError):
        list(read_messages(tmp_path / 'nothing'))
