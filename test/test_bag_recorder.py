"""The recorder node in real graphs (isolated domains): no drops, clean stop, crash recovery."""
from __future__ import annotations

import signal
import time

import pytest

from test_bag_common import (graph, metadata_count, process_log, read_metadata,  # noqa: F401
                             start_process, stop_process, wait_for)

from improper_mixer.bag.reader import bag_info, read_messages
from improper_mixer.bag.writer import reindex


def _recorder(install_exe, bag, topics, types=None, *extra, namespace=None, log=None):
    argv = [install_exe('recorder'), '--ros-args', '-p', f'bag:={bag}',
            '-p', f"topics:=[{','.join(topics)}]", '-p', 'sync_interval:=0.2']
    if types:
        argv += ['-p', f"types:=[{','.join(types)}]"]
    if namespace:
        argv += ['-r', f'__ns:={namespace}']
    for item in extra:
        argv += ['-p', item]
    return start_process(argv, log or f'{bag}.log')


def _durable(depth):
    """Publisher QoS for the tests: transient_local, so that samples published while the
    recorder's reader has not yet matched the writer (discovery is asymmetric: the writer may
    count the subscription first) are still delivered, and counts can be asserted exactly."""
    from rclpy.qos import DurabilityPolicy, QoSProfile
    return QoSProfile(depth=depth, durability=DurabilityPolicy.TRANSIENT_LOCAL)


def _wait_matched(publishers, count=1, timeout=15.0):
    wait_for(lambda: all(p.get_subscription_count() >= count for p in publishers), timeout,
             'the recorder to subscribe')


def _rosbags_messages(bag):
    from rosbags.highlevel import AnyReader
    with AnyReader([bag]) as reader:
        return [(c.topic, t, reader.deserialize(raw, c.msgtype)) for c, t, raw in
                reader.messages()]


def test_recorder_keeps_up_with_the_lockstep_loop(tmp_path, graph, install_exe):
    """A plant/controller loop at full speed in namespace /lock: every message recorded."""
    from geometry_msgs.msg import WrenchStamped
    from rclpy.qos import DurabilityPolicy, QoSProfile
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension

    ticks = 2000
    q = _durable(ticks)  # writer history covers the run: losses are repaired (see report)
    plant = graph.node('plant', namespace='/lock')
    mixer = graph.node('mixer', namespace='/lock')
    latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    prob_pub = mixer.create_publisher(Float64MultiArray, 'mixer/probabilities', latched)
    probs = Float64MultiArray(data=[0.25, 0.75])
    probs.layout.dim = [MultiArrayDimension(label='lqr,pid', size=2, stride=2)]
    prob_pub.publish(probs)  # before the recorder exists: it must still get it (latched)

    state_pub = plant.create_publisher(JointState, 'plant/state', q)
    reward_pub = plant.create_publisher(JointState, 'plant/reward', q)
    clock_pub = plant.create_publisher(Clock, '/clock', q)
    cmd_pub = mixer.create_publisher(WrenchStamped, 'plant/command', q)
    sel_pub = mixer.create_publisher(JointState, 'mixer/selected', q)
    tick = [0]

    def state(k):
        msg = JointState(name=['cart', 'pole'], position=[0.01 * k, 0.0], velocity=[0.0, 0.0])
        msg.header.stamp.sec = k
        return msg

    def on_state(msg):
        sel = JointState(name=['lqr'], position=[0.0])
        sel.header.stamp = msg.header.stamp
        sel_pub.publish(sel)
        cmd = WrenchStamped()
        cmd.header.stamp = msg.header.stamp
        cmd_pub.publish(cmd)

    def on_command(msg):
        k = msg.header.stamp.sec
        reward = JointState(name=['reward', 'terminated'], position=[1.0, 0.0])
        reward.header.stamp = msg.header.stamp
        reward_pub.publish(reward)
        clock = Clock()
        clock.clock.sec = k + 1
        clock_pub.publish(clock)
        tick[0] = k + 1
        if k + 1 < ticks:
            state_pub.publish(state(k + 1))

    mixer.create_subscription(JointState, 'plant/state', on_state, q)
    plant.create_subscription(WrenchStamped, 'plant/command', on_command, q)

    bag = tmp_path / 'lock'
    names = ['plant/state', 'plant/reward', 'plant/command', 'mixer/selected',
             'mixer/probabilities', '/clock']
    types = ['sensor_msgs/msg/JointState'] * 2 + ['geometry_msgs/msg/WrenchStamped',
                                                  'sensor_msgs/msg/JointState',
                                                  'std_msgs/msg/Float64MultiArray',
                                                  'rosgraph_msgs/msg/Clock']
    proc = _recorder(install_exe, bag, names, types, "run_parameters:='{seed: 3, M: 2}'",
                     namespace='/lock')
    try:
        _wait_matched([state_pub, reward_pub, clock_pub, cmd_pub, sel_pub, prob_pub])
        _wait_matched([state_pub, cmd_pub], 2)
        start = time.monotonic()
        state_pub.publish(state(0))
        wait_for(lambda: tick[0] >= ticks, 30, 'the loop to finish')
        loop_s = time.monotonic() - start
        expected = 5 * ticks + 1
        wait_for(lambda: metadata_count(bag) == expected, 15, f'{expected} recorded messages')
    finally:
        code = stop_process(proc)
    assert code == 0, process_log(proc)
    meta = read_metadata(bag)
    assert meta['message_count'] == expected
    assert meta['custom_data'] == {'seed': '3', 'M': '2'}
    counts = {t['topic_metadata']['name']: t['message_count']
              for t in meta['topics_with_message_count']}
    assert counts == {'/lock/plant/state': ticks, '/lock/plant/reward': ticks,
                      '/lock/plant/command': ticks, '/lock/mixer/selected': ticks,
                      '/lock/mixer/probabilities': 1, '/clock': ticks}
    qos = {t['topic_metadata']['name']: t['topic_metadata']['offered_qos_profiles'][0]
           for t in meta['topics_with_message_count']}
    assert qos['/lock/mixer/probabilities']['durability'] == 'transient_local'
    assert qos['/lock/plant/state']['reliability'] == 'reliable'
    assert all(t['topic_metadata']['type_description_hash'].startswith('RIHS01_')
               for t in meta['topics_with_message_count'])
    rows = _rosbags_messages(bag)  # AnyReader also checks the type hashes
    stamps = [m.header.stamp.sec for topic, _, m in rows if topic == '/lock/plant/state']
    assert stamps == list(range(ticks))
    assert [m.clock.sec for topic, _, m in rows if topic == '/clock'] == list(range(1, ticks + 1))
    prob = [m for topic, _, m in rows if topic == '/lock/mixer/probabilities'][0]
    assert list(prob.data) == [0.25, 0.75] and prob.layout.dim[0].label == 'lqr,pid'
    times = [t for _, t, _ in rows]
    span = (max(times) - min(times)) / 1e9
    print(f'\nlockstep: {ticks} ticks in {loop_s:.2f} s, {expected} messages recorded '
          f'({(expected - 1) / loop_s:.0f} msg/s); bag span {span:.2f} s')


def test_recorder_records_a_burst_exactly(tmp_path, graph, install_exe):
    """N messages published back to back (publisher history N): exactly N recorded."""
    from sensor_msgs.msg import JointState

    n = 5000
    node = graph.node('burst')
    pub = node.create_publisher(JointState, 'plant/state', _durable(n))
    bag = tmp_path / 'burst'
    proc = _recorder(install_exe, bag, ['plant/state'], ['sensor_msgs/msg/JointState'])
    try:
        _wait_matched([pub])
        msg = JointState(name=['q1'], position=[0.0])
        start = time.monotonic()
        for i in range(n):
            msg.header.stamp.nanosec = i
            pub.publish(msg)
        publish_s = time.monotonic() - start
        wait_for(lambda: metadata_count(bag) == n, 15, f'{n} recorded messages')
    finally:
        code = stop_process(proc)
    assert code == 0, process_log(proc)
    got = [m for m in read_messages(bag)]
    assert len(got) == n == bag_info(bag).message_count
    span = (got[-1].log_time - got[0].log_time) / 1e9
    assert [r[2].header.stamp.nanosec for r in _rosbags_messages(bag)] == list(range(n))
    print(f'\nburst: {n} published in {publish_s:.3f} s, recorded at '
          f'{n / max(span, 1e-9):.0f} msg/s')


def _stream(pub, count, stop):
    from std_msgs.msg import String
    i = 0
    while not stop() and i < count:
        pub.publish(String(data=str(i)))
        i += 1
        if i % 10 == 0:
            time.sleep(0.001)


def test_sigint_mid_stream_gives_a_consistent_bag(tmp_path, graph, install_exe):
    import threading

    from std_msgs.msg import String

    n = 20000
    node = graph.node('talker')
    pub = node.create_publisher(String, 'chatter', _durable(n))
    bag = tmp_path / 'sigint'
    proc = _recorder(install_exe, bag, ['chatter'], ['std_msgs/msg/String'])
    stop = threading.Event()
    thread = threading.Thread(target=_stream, args=(pub, n, stop.is_set))
    try:
        _wait_matched([pub])
        thread.start()
        wait_for(lambda: metadata_count(bag) >= 500, 15, '500 recorded messages')
        code = stop_process(proc, signal.SIGINT)
    finally:
        stop.set()
        thread.join(10)
        stop_process(proc)
    assert code == 0, process_log(proc)
    meta = read_metadata(bag)
    rows = _rosbags_messages(bag)
    assert meta['message_count'] == len(rows) >= 500
    assert meta['topics_with_message_count'][0]['message_count'] == len(rows)
    times = [t for _, t, _ in rows]
    assert meta['starting_time']['nanoseconds_since_epoch'] == min(times)
    assert meta['duration']['nanoseconds'] == max(times) - min(times)
    assert [m.data for _, _, m in rows] == [str(i) for i in range(len(rows))]  # no gap
    assert bag_info(bag, from_files=True).finished


def test_sigkill_then_reindex_recovers_the_recording(tmp_path, graph, install_exe):
    from rosbags.highlevel import AnyReader, AnyReaderError
    from std_msgs.msg import String

    n = 1000
    node = graph.node('talker')
    pub = node.create_publisher(String, 'chatter', _durable(n))
    bag = tmp_path / 'killed'
    proc = _recorder(install_exe, bag, ['chatter'], ['std_msgs/msg/String'],
                     "run_parameters:='{\"seed\": 11}'")
    try:
        _wait_matched([pub])
        for i in range(n):
            pub.publish(String(data=str(i)))
        wait_for(lambda: metadata_count(bag) == n, 15, 'a sync covering every message')
    finally:
        code = stop_process(proc, signal.SIGKILL)
    assert code == -signal.SIGKILL
    with pytest.raises(AnyReaderError):
        with AnyReader([bag]):
            pass
    doc = reindex(bag)
    assert doc['message_count'] == n and doc['custom_data'] == {'seed': '11'}
    rows = _rosbags_messages(bag)
    assert [m.data for _, _, m in rows] == [str(i) for i in range(n)]
    qos = doc['topics_with_message_count'][0]['topic_metadata']['offered_qos_profiles']
    assert qos[0]['reliability'] == 'reliable'


def test_recorder_discovers_types_and_all_topics(tmp_path, graph, install_exe):
    from std_msgs.msg import Float64, String

    node = graph.node('talker')
    chatter = node.create_publisher(String, 'chatter', _durable(100))
    level = node.create_publisher(Float64, 'level', _durable(100))
    wait_for(lambda: '/level' in dict(node.get_topic_names_and_types()), 10, 'discovery')
    bag_all = tmp_path / 'all'
    bag_some = tmp_path / 'some'
    rec_all = _recorder(install_exe, bag_all, ['all'])
    rec_some = _recorder(install_exe, bag_some, ['chatter'])  # type from the graph
    try:
        _wait_matched([chatter], 2)
        _wait_matched([level], 1)
        for i in range(50):
            chatter.publish(String(data=f'c{i}'))
            level.publish(Float64(data=float(i)))
        wait_for(lambda: metadata_count(bag_all) == 100 and metadata_count(bag_some) == 50,
                 15, 'both recorders')
    finally:
        codes = stop_process(rec_all), stop_process(rec_some)
    assert codes == (0, 0), process_log(rec_all) + process_log(rec_some)
    topics = {t.name: (t.type, t.message_count) for t in bag_info(bag_all).topics}
    assert topics == {'/chatter': ('std_msgs/msg/String', 50),
                      '/level': ('std_msgs/msg/Float64', 50)}
    assert [m.data for _, _, m in _rosbags_messages(bag_some)] == [f'c{i}' for i in range(50)]


def test_recorder_uses_sim_time_in_process(tmp_path, graph):
    """Recorder as a class in an executor: with use_sim_time the log time is /clock's."""
    from rclpy.parameter import Parameter
    from rosgraph_msgs.msg import Clock
    from std_msgs.msg import String

    from improper_mixer.bag.recorder import Recorder

    bag = tmp_path / 'sim'
    recorder = Recorder(context=graph.context, parameter_overrides=[
        Parameter('bag', value=str(bag)), Parameter('topics', value=['chatter']),
        Parameter('types', value=['std_msgs/msg/String']),
        Parameter('use_sim_time', value=True)])
    graph.add(recorder)
    node = graph.node('sim')
    clock_pub = node.create_publisher(Clock, '/clock', 10)
    pub = node.create_publisher(String, 'chatter', _durable(10))
    _wait_matched([clock_pub, pub])
    clock = Clock()
    clock.clock.sec = 42
    clock_pub.publish(clock)
    wait_for(lambda: recorder.get_clock().now().nanoseconds == 42 * 10 ** 9, 10, 'sim time')
    pub.publish(String(data='at 42 s'))
    wait_for(lambda: recorder.writer.message_count == 1, 10, 'the message')
    graph.executor.remove_node(recorder)
    graph.nodes.remove(recorder)
    recorder.destroy_node()  # closes the bag
    (msg,) = list(read_messages(bag))
    assert msg.log_time == 42 * 10 ** 9 and msg.topic == '/chatter'
    assert read_metadata(bag)['starting_time']['nanoseconds_since_epoch'] == 42 * 10 ** 9


def test_recorder_syncs_after_the_clock_stops(tmp_path, graph, install_exe):
    """use_sim_time, one /clock, then a burst: every message is synced (steady sync timer),
    so a SIGKILL afterwards loses nothing."""
    from rosgraph_msgs.msg import Clock
    from std_msgs.msg import String

    n = 50
    node = graph.node('talker')
    clock_pub = node.create_publisher(Clock, '/clock', _durable(1))
    pub = node.create_publisher(String, 'chatter', _durable(n))
    bag = tmp_path / 'stopped_clock'
    proc = _recorder(install_exe, bag, ['chatter'], ['std_msgs/msg/String'],
                     'use_sim_time:=true')
    try:
        _wait_matched([pub])
        clock = Clock()
        clock.clock.sec = 5
        clock_pub.publish(clock)  # the last /clock: sim time stands still from here
        for i in range(n):
            pub.publish(String(data=str(i)))
        wait_for(lambda: metadata_count(bag) == n, 15, f'a sync covering all {n} messages')
    finally:
        code = stop_process(proc, signal.SIGKILL)
    assert code == -signal.SIGKILL
    assert reindex(bag)['message_count'] == n
    assert [m.data for _, _, m in _rosbags_messages(bag)] == [str(i) for i in range(n)]


def test_recorder_discovers_before_the_first_clock(tmp_path, graph, install_exe):
    """use_sim_time and no /clock at all: the recorder still discovers the type of a topic,
    subscribes and syncs (its timers do not wait for sim time)."""
    from std_msgs.msg import String

    n = 20
    node = graph.node('talker')
    pub = node.create_publisher(String, 'chatter', _durable(n))
    for i in range(n):  # published before the recorder exists: transient_local delivers them
        pub.publish(String(data=str(i)))
    bag = tmp_path / 'no_clock'
    proc = _recorder(install_exe, bag, ['chatter'], None, 'use_sim_time:=true')
    try:
        _wait_matched([pub])
        wait_for(lambda: metadata_count(bag) == n, 15, f'all {n} messages synced')
    finally:
        code = stop_process(proc)
    assert code == 0, process_log(proc)
    assert [m.data for _, _, m in _rosbags_messages(bag)] == [str(i) for i in range(n)]
    assert {m.log_time for m in read_messages(bag)} == {0}  # sim time before any /clock


def test_a_flood_on_one_topic_does_not_starve_the_others_at_stop(tmp_path, graph):
    """At stop the recorder takes what the middleware holds: a flood backlog on the first topic
    (more than the drain's time budget) must not leave the messages of the next topic untaken
    (that is how a flood of wrong-stamp commands cost plant/command ticks at the end of a run)."""
    from rclpy.duration import Duration
    from rclpy.parameter import Parameter
    from std_msgs.msg import String

    from improper_mixer.bag.recorder import Recorder

    flood_n, steady_n = 4000, 40
    bag = tmp_path / 'flood'
    # the publishers first: the recorder subscribes a topic once it knows a publisher (with its
    # QoS), and this one is never spun, so it subscribes at construction or never
    node = graph.node('talker', namespace='/ns')
    flood = node.create_publisher(String, 'flood', _durable(flood_n))
    steady = node.create_publisher(String, 'plant/command', _durable(steady_n))
    recorder = Recorder(context=graph.context, namespace='/ns', parameter_overrides=[
        Parameter('bag', value=str(bag)), Parameter('topics', value=['flood', 'plant/command']),
        Parameter('types', value=['std_msgs/msg/String'] * 2), Parameter('depth', value=flood_n)])
    try:
        _wait_matched([flood, steady])
        msg = String(data='x' * 16)
        for i in range(flood_n):  # the recorder does not spin: all of it waits in its readers
            flood.publish(msg)
            if i % 100 == 0:
                steady.publish(String(data=str(i // 100)))
        assert flood.wait_for_all_acked(Duration(seconds=60))
        assert steady.wait_for_all_acked(Duration(seconds=60))
        start = time.monotonic()
        recorder.drain(timeout=0.05)  # less than the flood needs: the budget must be shared
        drain_s = time.monotonic() - start
        taken = {name: t['message_count'] for name, t in recorder.writer.topics.items()}
    finally:
        recorder.destroy_node()  # drains the rest and closes the bag
    assert taken.get('/ns/plant/command', 0) == steady_n, taken
    counts = {t.name: t.message_count for t in bag_info(bag, from_files=True).topics}
    assert counts['/ns/plant/command'] == steady_n, counts
    assert [m.data for t, _, m in _rosbags_messages(bag) if t == '/ns/plant/command'] == \
        [str(i) for i in range(steady_n)]
    assert counts['/ns/flood'] == flood_n  # the rest at close, within its budget
    print(f'\nflood at stop: {taken["/ns/flood"]} of {flood_n} flood messages and all '
          f'{steady_n} plant/command taken in a {drain_s:.2f} s drain')


@pytest.mark.parametrize('params,needle', [
    ([], "'topics' is required"),
    (['topics:=[a,b]', 'types:=[std_msgs/msg/String]'], 'one entry per topic'),
    (['topics:=[a]', 'types:=[nope_msgs/msg/X]'], 'nope_msgs/msg/X'),
    (['topics:=[a]', "run_parameters:='[1, 2]'"], 'mapping'),
])
def test_recorder_rejects_bad_parameters(tmp_path, ros_domain, install_exe, params, needle):
    import subprocess
    argv = [install_exe('recorder'), '--ros-args', '-p', f'bag:={tmp_path / "b"}']
    for p in params:
        argv += ['-p', p]
    out = subprocess.run(argv, capture_output=True, text=True, timeout=20)
    assert out.returncode == 2 and needle in out.stderr, out.stderr


def test_recorder_under_the_events_executor(tmp_path, ros_domain):
    """improper-mixer-run's single-process layout spins the Recorder with the EventsExecutor."""
    import rclpy
    from rclpy.experimental import EventsExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from std_msgs.msg import String

    from improper_mixer.bag.recorder import Recorder

    n = 1000
    context = rclpy.Context()
    rclpy.init(context=context)
    executor = EventsExecutor(context=context)
    recorder = Recorder(context=context, namespace='/ev', parameter_overrides=[
        Parameter('bag', value=str(tmp_path / 'ev')), Parameter('topics', value=['chatter']),
        Parameter('types', value=['std_msgs/msg/String'])])
    talker = Node('talker', namespace='/ev', context=context)
    pub = talker.create_publisher(String, 'chatter', _durable(n))
    try:
        executor.add_node(recorder)
        executor.add_node(talker)
        deadline = time.monotonic() + 10
        while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        for i in range(n):
            pub.publish(String(data=str(i)))
            if i % 100 == 0:
                executor.spin_once(timeout_sec=0)
        deadline = time.monotonic() + 10
        while recorder.writer.message_count < n and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
    finally:
        executor.shutdown()
        recorder.destroy_node()
        talker.destroy_node()
        context.try_shutdown()
    assert [m.data for _, _, m in _rosbags_messages(tmp_path / 'ev')] == \
        [str(i) for i in range(n)]
