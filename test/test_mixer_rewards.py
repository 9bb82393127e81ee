"""Rewards as users publish them, through the real graph (installed executables, own domain).

* std_msgs/Float64 rewards (unstamped) from a second process: in lockstep the reward that follows
  a forwarded command is that tick's, so the run learns exactly what the offline run learns;
* a reward topic published with another type than reward_type stops the mixer at start-up with
  one error line naming both types, exit code 2 (it used to wait 5 s and say the plant sent
  nothing).
"""
from __future__ import annotations

import pytest

rclpy = pytest.importorskip('rclpy')

from test_faults_harness import Graph, Probe, read_json  # noqa: E402
from test_run import offline_thetas  # noqa: E402

SCORE = {'estimator': 'score', 'episodes': 4, 'learning_rate': 0.001}


def float64_relay(probe):
    """A node in the test process: plant/reward (JointState) -> plant/reward_f64 (Float64, data = r)."""
    from rclpy.node import Node
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64

    from improper_mixer.ros_util import STREAM_QOS
    node = Node('reward_relay', namespace=probe.node.get_namespace(), context=probe.ctx)
    pub = node.create_publisher(Float64, 'plant/reward_f64', STREAM_QOS)
    node.sub = node.create_subscription(JointState, 'plant/reward', lambda m: pub.publish(Float64(data=m.position[0])),
                                        STREAM_QOS)
    probe.add_node(node)
    return node


def test_float64_rewards_from_another_process_learn_as_offline(ros_domain, tmp_path):
    g = Graph(tmp_path, ros_domain, 'queues-equal')
    names = g.sc.controller_names
    probe = Probe(ros_domain, g.ns, names, record=False)
    relay = float64_relay(probe)
    try:
        g.start_all(skip=('mixer',))
        # the relay hears the plant before the mixer starts (else the first reward never reaches it)
        probe.wait_for(lambda: relay.sub.get_publisher_count() >= 1, 30, 'the relay to match the plant', g)
        mixer = g.start('mixer', iterations=3, result_path=str(tmp_path / 'mixer_result.json'),
                        reward_topic='plant/reward_f64', reward_type='std_msgs/msg/Float64', **SCORE)
        rc = mixer.wait(120)
    finally:
        g.stop()
        probe.close()
    assert rc == 0, g.logs()
    result = read_json(tmp_path / 'mixer_result.json')
    expected, _ = offline_thetas('queues-equal', 3, mixer=SCORE)
    assert result['theta_history'] == expected


def test_reward_topic_of_another_type_is_a_wiring_error(ros_domain, tmp_path):
    g = Graph(tmp_path, ros_domain, 'queues-equal')
    try:
        g.start_all(skip=('mixer',))
        mixer = g.start('mixer', iterations=1, reward_type='std_msgs/msg/Float64')
        rc = mixer.wait(60)
    finally:
        g.stop()
    log = mixer.log()
    errors = [line for line in log.splitlines() if 'error' in line.lower()]
    assert rc == 2, log
    assert len(errors) == 1 and "parameter 'reward_type' is std_msgs/msg/Float64" in errors[0] \
        and 'published as sensor_msgs/msg/JointState' in errors[0], log
