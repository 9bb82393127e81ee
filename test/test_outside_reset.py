"""A reset from outside (``ros2 service call <ns>/plant/reset``) and a reset storm, on the real graph.

The mixer used to wait for the reward of a command whose stamp the reset had made stale and stop
after plant_timeout (exit 3). Now it notices the plant moved without its command, drops the
interrupted episode without telling the learner, replays it and keeps learning; a storm of resets
makes it report and pause (safe commands), not die.
"""
from __future__ import annotations

import time

import pytest

rclpy = pytest.importorskip('rclpy')

from test_faults_harness import Graph, Probe, read_json  # noqa: E402


def test_outside_reset_and_reset_storm_do_not_end_the_run(ros_domain, tmp_path):
    from std_srvs.srv import Trigger
    g = Graph(tmp_path, ros_domain, 'queues-equal')
    names = g.sc.controller_names
    probe = Probe(ros_domain, g.ns, names)
    rogue = probe.node.create_client(Trigger, 'plant/reset')
    try:
        g.start_all(skip=('mixer',))
        # unbounded: the test decides when it has seen enough, then SIGINT stops the mixer cleanly
        mixer = g.start_observed(probe, estimator='score', episodes=2, learning_rate=0.01, iterations=0,
                                 plant_timeout=10.0, result_path=str(tmp_path / 'mixer_result.json'))
        probe.wait_for(lambda: len(probe.selected) > 40, 60, 'the mixer to start learning', g)
        assert rogue.wait_for_service(20)

        def moves():
            return int((probe.diag('mixer: learner') or (0, '', {}))[2].get('outside_moves', 0))
        # one call at a time, like `ros2 service call`. A reset that lands between two episodes (after
        # the last step, before the mixer's own reset) is overwritten by the mixer's reset and
        # harmless, so nothing is noticed; the next call, 4 s later (no storm: fewer than 3 in 10 s),
        # lands inside an episode (episodes are ~30 ms apart, the gap between them a few ms)
        for _ in range(5):
            rogue.call_async(Trigger.Request())
            deadline = time.monotonic() + 4.0
            while moves() < 1 and time.monotonic() < deadline:
                assert mixer.alive(), g.logs()
                time.sleep(0.05)
            if moves() >= 1:
                break
        probe.wait_for(lambda: moves() >= 1, 5, 'the mixer to notice the outside reset', g)
        assert mixer.alive()
        # a storm: a reset every 50 ms until the mixer pauses
        deadline = time.monotonic() + 60
        while not (probe.diag('mixer: learner') or (0, ''))[1].startswith('paused'):
            assert time.monotonic() < deadline, 'the mixer never paused under a reset storm'
            assert mixer.alive(), g.logs()
            rogue.call_async(Trigger.Request())
            time.sleep(0.05)
        it = probe.iteration()
        probe.wait_for(lambda: probe.iteration() >= it + 3, 60, 'learning to go on after the storm', g)
        mixer.signal(2)   # SIGINT
        rc = mixer.wait(60)
    finally:
        g.stop()
        probe.close()
    assert rc == 0, g.logs()
    result = read_json(tmp_path / 'mixer_result.json')
    assert result['iterations'] >= it + 3 and result['outside_moves'] >= 3
    assert 'reset storm' in mixer.log()


def test_second_publisher_on_a_controller_topic_is_never_forwarded(ros_domain, tmp_path):
    """A rogue publishing [0, 1] on always_q1/command, stamped like every state (always_q1 itself
    answers [1, 0]): none of always_q1's ticks forwards [0, 1], and /diagnostics says ERROR."""
    from rclpy.node import Node
    from sensor_msgs.msg import JointState

    from improper_mixer.ros_util import STREAM_QOS
    from test_faults_harness import Ticks
    g = Graph(tmp_path, ros_domain, 'queues-equal')
    names = g.sc.controller_names                 # always_q1, always_q2
    probe = Probe(ros_domain, g.ns, names)
    rogue = Node('rogue', namespace=g.ns, context=probe.ctx)
    pub = rogue.create_publisher(JointState, 'always_q1/command', STREAM_QOS)
    active = {'on': False}

    def answer(msg):
        if active['on']:
            pub.publish(JointState(header=msg.header, name=['queue_1', 'queue_2'], position=[0.0, 1.0]))
    rogue.create_subscription(JointState, 'plant/state', answer, STREAM_QOS)
    probe.add_node(rogue)
    try:
        g.start_all(skip=('mixer',))
        mixer = g.start_observed(probe, estimator='score', episodes=2, learning_rate=0.01, iterations=0,
                                 result_path=str(tmp_path / 'mixer_result.json'))
        probe.wait_for(lambda: len(probe.selected) > 40, 60, 'the mixer to start learning', g)
        active['on'] = True
        probe.wait_for(lambda: (probe.diag('mixer: always_q1') or (0,))[0] == 2, 30,
                       '/diagnostics: always_q1 ERROR', g)
        n = len(probe.selected)
        probe.wait_for(lambda: len(probe.selected) > n + 200, 60, '200 more ticks with the rogue', g)
        mixer.signal(2)   # SIGINT: a clean stop writes the result
        assert mixer.wait(60) == 0, g.logs()
    finally:
        g.stop()
        probe.close()
    assert 'another node publishes as this controller' in mixer.log()
    ticks = Ticks(probe, names)
    rogue_forwarded = [s for s, f in ticks.forwarded.items()
                       if ticks.selections.get(s, [None])[-1] == 'always_q1' and f[0][1] == (0.0, 1.0)]
    assert not rogue_forwarded, rogue_forwarded[:5]
    result = read_json(tmp_path / 'mixer_result.json')
    assert result['intruded_commands'][0] > 100


def test_a_second_plant_stops_the_run_and_a_second_mixer_refuses(ros_domain, tmp_path):
    """A second publisher of plant/state (another plant in this domain and namespace) ends the run
    with exit code 2 naming both; a second mixer started by hand in the same namespace refuses."""
    from rclpy.node import Node
    from sensor_msgs.msg import JointState

    from improper_mixer.mixer_node import _NEWCOMER_S
    from improper_mixer.ros_util import STREAM_QOS
    g = Graph(tmp_path, ros_domain, 'queues-equal')
    names = g.sc.controller_names
    probe = Probe(ros_domain, g.ns, names, record=False)
    try:
        g.start_all(skip=('mixer',))
        mixer = g.start_observed(probe, estimator='score', episodes=2, learning_rate=0.01, iterations=0)
        probe.wait_for(lambda: probe.iteration() >= 1, 60, 'an update', g)
        # the first mixer is past its newcomer window (mixer_node._NEWCOMER_S), so the second is the new
        # one: its first log line ('mixing ...', written when it was configured) is that old
        def configured_at():
            line = next(x for x in mixer.log().splitlines() if ']: mixing ' in x)
            return float(line.split('] [', 1)[1].split(']', 1)[0])
        probe.wait_for(lambda: time.time() - configured_at() > _NEWCOMER_S + 1.0, 60,
                       'the first mixer to be past its newcomer window', g)
        second = g.start('mixer', iterations=0)   # by hand, same name and namespace: it refuses
        rc2 = second.wait(60)
        assert mixer.alive()   # the first one goes on
        rogue = Node('plant_b', namespace=g.ns, context=probe.ctx)
        rogue.keep = rogue.create_publisher(JointState, 'plant/state', STREAM_QOS)
        probe.add_node(rogue)
        rc = mixer.wait(30)
    finally:
        g.stop()
        probe.close()
    assert rc == 2, mixer.log()
    assert '2 plants publish on /queues_equal/plant/state' in mixer.log()
    assert rc2 == 2 and 'publish on /queues_equal/plant' in second.log(), second.log()


def test_inadmissible_commands_are_rejected_by_the_mixer_and_never_reach_the_plant(ros_domain, tmp_path):
    """A third controller (a process of the test) answers every state, stamped right, with the
    service vector [1, 1], which the two-queue plant cannot serve. The mixer knows the plant's
    admissible commands (plant/admissible) and rejects it like NaN: never forwarded, counted, the
    tick redrawn; the plant never sees one and keeps running."""
    from rclpy.node import Node
    from sensor_msgs.msg import JointState

    from improper_mixer.ros_util import STREAM_QOS
    from test_faults_harness import Ticks
    g = Graph(tmp_path, ros_domain, 'queues-equal')
    names = [*g.sc.controller_names, 'both']
    probe = Probe(ros_domain, g.ns, names)
    both = Node('both', namespace=g.ns, context=probe.ctx)
    pub = both.create_publisher(JointState, 'both/command', STREAM_QOS)
    hears = both.create_subscription(JointState, 'plant/state', lambda m: pub.publish(
        JointState(header=m.header, name=['queue_1', 'queue_2'], position=[1.0, 1.0])), STREAM_QOS)
    probe.add_node(both)
    try:
        g.start_all(skip=('mixer',))
        # like the controller nodes, which the graph starts once they are up: it must hear the
        # first state, or it misses ticks of a short run (240 ticks, well under a second)
        probe.wait_for(lambda: hears.get_publisher_count() >= 1, 30, "the test's controller to match the plant", g)
        mixer = g.start('mixer', controllers=names, estimator='score', episodes=2, learning_rate=0.01,
                        iterations=4, result_path=str(tmp_path / 'mixer_result.json'))
        assert mixer.wait(120) == 0, g.logs()
        time.sleep(0.3)
        assert g['plant'].alive()
    finally:
        g.stop()
        probe.close()
    result = read_json(tmp_path / 'mixer_result.json')
    assert result['iterations'] == 4 and result['rejected_commands'][2] >= result['ticks']
    assert result['selection_counts'][2] == 0
    ticks = Ticks(probe, names)
    assert ticks.forwarded and not [s for s, f in ticks.forwarded.items() if f[0][1] == (1.0, 1.0)]
    assert 'inadmissible for the plant' in mixer.log()
    assert 'inadmissible_commands=0,' in g['plant'].log()   # the plant never saw one
