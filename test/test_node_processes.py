"""The simulator and controller executables as ``ros2 run`` starts them: parameters, topics, faults.

Every node here is the colcon-installed executable with ``--ros-args`` (what ``ros2 run
improper_mixer X --ros-args ...`` runs), in a domain of its own; the test process talks to it
through a real parameter client (the ``/<node>/describe_parameters``, ``get_parameters`` and
``set_parameters`` services) and real topics. Waits are event-driven with deadlines.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import threading
import time

import pytest
import yaml

rclpy = pytest.importorskip('rclpy')

from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.parameter_client import AsyncParameterClient  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import String  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402

from improper_mixer.ros_util import LATCHED_QOS, STREAM_QOS  # noqa: E402

from conftest import ROOT, installed_executable  # noqa: E402

NS = '/qt'
CONFIG = ROOT / 'config'


class Node:
    """One installed executable in its own process group, stopped by its PID."""

    def __init__(self, exe, *ros_args, domain):
        env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
                   PYTHONUNBUFFERED='1')
        self.proc = subprocess.Popen([installed_executable(exe), '--ros-args', *ros_args], env=env,
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                     stdin=subprocess.DEVNULL, start_new_session=True)
        self.output = None

    def wait(self, timeout=30.0) -> int:
        try:
            self.output, _ = self.proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            raise AssertionError(f'the node did not exit: {self.output}') from None
        return self.proc.returncode

    def stop(self) -> int:
        """SIGINT and the exit code (a clean stop is 0); kills it if it hangs."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        return self.wait(20.0)

    def kill(self):
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.output, _ = self.proc.communicate()


class Probe:
    """An rclpy node of the test process, spun on a thread of its own context."""

    def __init__(self, domain):
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx, domain_id=domain)
        self.node = rclpy.create_node('probe', namespace=NS, context=self.ctx)
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self.subs = {}
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _spin(self):
        while self.ctx.ok():
            try:
                self.ex.spin_once(timeout_sec=0.05)
            except Exception:  # noqa: BLE001 - the context went down under us
                if self.ctx.ok():
                    raise

    def wait_for(self, cond, timeout, what):
        deadline = time.monotonic() + timeout
        while not cond():
            if time.monotonic() > deadline:
                raise AssertionError(f'timed out waiting for {what() if callable(what) else what}')
            time.sleep(0.01)

    def result(self, future, timeout=15.0, what='a service answer'):
        self.wait_for(future.done, timeout, what)
        return future.result()

    def params(self, node_name):
        client = AsyncParameterClient(self.node, node_name)
        assert client.wait_for_services(timeout_sec=20.0), f'no parameter services of {node_name}'
        return client

    def listen(self, topic, cls=JointState, qos=STREAM_QOS):
        box = []
        self.subs[topic] = self.node.create_subscription(cls, topic, box.append, qos)
        return box

    def matched(self, *topics, timeout=20.0):
        """Wait until the subscriptions on ``topics`` are matched with a publisher (a volatile
        subscription misses what was published before)."""
        for topic in topics:
            self.wait_for(lambda: self.subs[topic].get_publisher_count() >= 1, timeout, f'a publisher on {topic}')

    def reset(self, service='plant/reset'):
        client = self.node.create_client(Trigger, service)
        assert client.wait_for_service(timeout_sec=20.0)
        return self.result(client.call_async(Trigger.Request()), what=f'{service}')

    def close(self):
        self.ctx.try_shutdown()
        self.thread.join(5.0)
        self.node.destroy_node()


@pytest.fixture
def probe(ros_domain):
    p = Probe(ros_domain)
    yield p
    p.close()


@pytest.fixture
def start(ros_domain):
    started = []

    def _start(exe, *ros_args):
        n = Node(exe, *ros_args, domain=ros_domain)
        started.append(n)
        return n

    yield _start
    for n in started:
        n.kill()


def _plain(v):
    """A rcl_interfaces ParameterValue as a Python value."""
    from rclpy.parameter import parameter_value_to_python
    value = parameter_value_to_python(v)
    return list(value) if hasattr(value, '__len__') and not isinstance(value, str) else value


def _error_lines(output):
    return [line for line in output.splitlines() if line.strip()]


# -- 11.3: declared parameters, describe, set -----------------------------------------------------------
def test_parameters_are_declared_described_and_set_or_refused(probe, start):
    plant = start('queue_sim', '--params-file', str(CONFIG / 'queues-lqf.yaml'), '-r', f'__ns:={NS}',
                  '-p', 'mode:=realtime', '-p', 'rate:=20.0')
    ctrl = start('queue_controller', '--params-file', str(CONFIG / 'queues-lqf.yaml'), '-r', f'__ns:={NS}',
                 '-r', '__node:=lqf')
    pc, cc = probe.params(f'{NS}/plant'), probe.params(f'{NS}/lqf')

    names = set(probe.result(pc.list_parameters()).result.names)
    assert {'plant', 'seed', 'episode_length', 'mode', 'rate', 'dt', 'stale_ticks', 'arrival_rates',
            'schedule_episodes', 'buffer', 'exclusive', 'use_sim_time'} <= names
    described = {d.name: d for d in probe.result(pc.describe_parameters(sorted(names))).descriptors}
    for name in names - {'use_sim_time'}:
        assert described[name].description, name  # every parameter says what it is
    buffer = described['buffer']
    assert buffer.read_only and buffer.integer_range[0].from_value == 1 and 'capacity' in buffer.description
    assert not described['rate'].read_only and described['rate'].floating_point_range[0].from_value == 0.0

    # a model parameter cannot change under a running plant; an undeclared name does not exist
    answer = probe.result(pc.set_parameters([Parameter('buffer', value=7)])).results[0]
    assert not answer.successful and 'read-only' in answer.reason
    answer = probe.result(pc.set_parameters([Parameter('bogus', value=1)])).results[0]
    assert not answer.successful
    assert 'bogus' not in set(probe.result(pc.list_parameters()).result.names)
    # the realtime rate applies; a bad one or one of another type is refused with a reason
    assert probe.result(pc.set_parameters([Parameter('rate', value=40.0)])).results[0].successful
    assert _plain(probe.result(pc.get_parameters(['rate'])).values[0]) == 40.0
    for bad in (-1.0, 'fast'):
        answer = probe.result(pc.set_parameters([Parameter('rate', value=bad)])).results[0]
        assert not answer.successful and answer.reason, bad
    assert _plain(probe.result(pc.get_parameters(['rate'])).values[0]) == 40.0

    cnames = set(probe.result(cc.list_parameters()).result.names)
    assert {'kind', 'policy', 'queue', 'n_links', 'set', 'state_topic', 'command_topic', 'plant_module'} <= cnames
    assert 'seed' not in cnames  # the shared /** keys are not the controller's
    cdesc = {d.name: d for d in probe.result(cc.describe_parameters(sorted(cnames))).descriptors}
    assert all(cdesc[n].description and cdesc[n].read_only for n in cnames - {'use_sim_time'})
    answer = probe.result(cc.set_parameters([Parameter('policy', value='always')])).results[0]
    assert not answer.successful and 'read-only' in answer.reason
    assert plant.stop() == 0 and ctrl.stop() == 0
    assert 'rate set to 40.0 Hz' in plant.output
    # the controller logs what it runs by name, not as <... object at 0x...>
    assert 'LongestQueueFirst(name=' in ctrl.output and ' object at 0x' not in ctrl.output


# -- 11.4: -p after --params-file wins --------------------------------------------------------------------
def test_dash_p_after_the_params_file_wins(probe, start):
    plant = start('queue_sim', '--params-file', str(CONFIG / 'queues-lqf.yaml'), '-r', f'__ns:={NS}',
                  '-p', 'buffer:=7', '-p', 'arrival_rates:=[0.2, 0.3]', '-p', 'episode_length:=12')
    ctrl = start('queue_controller', '--params-file', str(CONFIG / 'queues-lqf.yaml'), '-r', f'__ns:={NS}',
                 '-r', '__node:=always_q1', '-p', 'queue:=2', '-p', 'state_topic:=probe/state')
    got = probe.result(probe.params(f'{NS}/plant').get_parameters(['buffer', 'arrival_rates', 'episode_length']))
    assert [_plain(v) for v in got.values] == [7, [0.2, 0.3], 12]
    got = probe.result(probe.params(f'{NS}/always_q1').get_parameters(['queue', 'policy']))
    assert [_plain(v) for v in got.values] == [2, 'always']
    # and the controller acts on it: always_q1 now serves queue 2 (states from the probe, on a topic
    # of their own: a second publisher on plant/state would make the plant refuse to run)
    commands = probe.listen('always_q1/command')
    pub = probe.node.create_publisher(JointState, 'probe/state', STREAM_QOS)
    probe.wait_for(lambda: pub.get_subscription_count() >= 1, 20, 'the controller on plant/state')
    probe.wait_for(lambda: probe.node.count_publishers(f'{NS}/always_q1/command') >= 1, 20, 'its command topic')
    msg = JointState(name=['queue_1', 'queue_2'], position=[3.0, 4.0])
    msg.header.stamp.sec = 1
    probe.wait_for(lambda: commands or pub.publish(msg) or time.sleep(0.1), 20, 'a command')
    assert list(commands[0].position) == [0.0, 1.0]
    assert plant.stop() == 0 and ctrl.stop() == 0


# -- 11.5: typos -------------------------------------------------------------------------------------------
@pytest.mark.parametrize('exe,args,needle', [
    ('queue_sim', ['-p', 'bufer:=3'], "unknown parameter 'bufer' for node plant (from -p bufer); did you mean 'buffer'?"),
    ('queue_controller', ['-r', '__node:=lqf', '-p', 'polcy:=lqf'],
     "unknown parameter 'polcy' for node lqf (from -p polcy); did you mean 'policy'?"),
    ('queue_sim', ['-p', 'buffer:=0'], "parameter 'buffer' must lie in [1, "),
    ('queue_sim', ['-p', 'buffer:=many'], "parameter 'buffer' must be an integer, got 'many'"),
    ('queue_sim', ['-p', 'plant:=tank'], 'parameter plant must be one of'),
    ('linear_feedback_controller', ['-r', '__node:=k_opt', '-p', 'gain_mod:=lqr'], "did you mean 'gain_mode'?"),
])
def test_bad_parameters_are_one_line_and_exit_2(start, exe, args, needle):
    node = start(exe, '--params-file', str(CONFIG / 'queues-lqf.yaml'), '-r', f'__ns:={NS}', *args)
    assert node.wait() == 2, node.output
    lines = _error_lines(node.output)
    assert len(lines) == 1 and needle in lines[0] and lines[0].split('] error: ')[0].startswith('['), node.output


def test_a_typo_in_the_nodes_own_section_is_refused_but_shared_keys_are_not(start, tmp_path, probe):
    bad = tmp_path / 'bad.yaml'
    bad.write_text(yaml.safe_dump({'/**': {'ros__parameters': {'seed': 1, 'episode_length': 9, 'gama': 0.9}},
                                   '/**/plant': {'ros__parameters': {'plant': 'two_queues', 'bufer': 3}}}))
    node = start('queue_sim', '--params-file', str(bad), '-r', f'__ns:={NS}')
    assert node.wait() == 2
    assert _error_lines(node.output) == [f"[plant] error: unknown parameter 'bufer' for node plant (from {bad} "
                                         "[/**/plant]); did you mean 'buffer'?"]
    # the shared section's keys reach every node; one that does not use them (gama, seed) starts
    ctrl = start('queue_controller', '--params-file', str(bad), '--params-file', str(CONFIG / 'queues-lqf.yaml'),
                 '-r', f'__ns:={NS}', '-r', '__node:=lqf')
    probe.wait_for(lambda: probe.node.count_subscribers(f'{NS}/plant/state') >= 1, 20, 'the controller up')
    assert ctrl.stop() == 0, ctrl.output


# -- 11.7: topics relative to the namespace ------------------------------------------------------------------
def test_a_renamed_plant_still_serves_plant_topics_in_its_namespace(probe, start):
    plant = start('queue_sim', '--params-file', str(CONFIG / 'queues-lqf.yaml'), '-r', f'__ns:={NS}',
                  '-r', '__node:=sim')
    states = probe.listen('plant/state')
    admissible = probe.listen('plant/admissible', String, LATCHED_QOS)
    probe.matched('plant/state', 'plant/admissible')
    answer = probe.reset('plant/reset')
    assert answer.success and answer.message == 'episode=0 stamp_ns=10000000'
    probe.wait_for(lambda: states and admissible, 20, 'the state and plant/admissible')
    assert list(states[0].position) == [0.0, 0.0]
    assert plant.stop() == 0, plant.output
    # renamed, the file's /**/plant section does not apply to it: said, not silent
    assert "this node is named 'sim'" in plant.output


# -- 12.2: an impossible command never kills the plant ---------------------------------------------------------
def test_an_inadmissible_command_is_rejected_counted_and_the_plant_survives(probe, start):
    plant = start('queue_sim', '--params-file', str(CONFIG / 'queues-lqf.yaml'), '-r', f'__ns:={NS}')
    states, rewards = probe.listen('plant/state'), probe.listen('plant/reward')
    cmd = probe.node.create_publisher(JointState, 'plant/command', STREAM_QOS)
    probe.matched('plant/state', 'plant/reward')
    assert probe.reset().success
    probe.wait_for(lambda: states and cmd.get_subscription_count() >= 1, 20, 'the first state')
    for t, service in enumerate(([1.0, 1.0], [1.0, 0.0], [2.0, 0.0], [0.0, 1.0])):
        m = JointState(name=['queue_1', 'queue_2'], position=service)
        m.header.stamp = states[-1].header.stamp  # stamped like the state: the plant's tick
        cmd.publish(m)
        probe.wait_for(lambda: len(states) == t + 2 and len(rewards) == t + 1, 20, f'step {t}')
    # the admissible commands, latched: a late subscriber gets them
    admissible = probe.listen('plant/admissible', String, LATCHED_QOS)
    probe.wait_for(lambda: admissible, 20, 'plant/admissible')
    desc = json.loads(admissible[0].data)
    assert desc == {'plant': 'two_queues', 'command_type': 'sensor_msgs/msg/JointState', 'encoding': 'position',
                    'action_dim': 2, 'neutral': [0.0, 0.0], 'lower': [0.0, 0.0], 'upper': [1.0, 1.0],
                    'values': [0.0, 1.0], 'at_most_one': [[0, 1]]}
    assert plant.proc.poll() is None  # alive
    assert plant.stop() == 0
    assert 'inadmissible_commands=2' in plant.output and 'steps=4' in plant.output, plant.output
    assert 'rejected an inadmissible command [1.0, 1.0] (entries [0, 1] are non-zero together' in plant.output
    assert 'Traceback' not in plant.output


# -- 12.1: a second plant on the topics is refused ----------------------------------------------------------------
def test_a_second_plant_on_the_topics_refuses_to_start(probe, start):
    first = start('queue_sim', '--params-file', str(CONFIG / 'queues-lqf.yaml'), '-r', f'__ns:={NS}')
    states = probe.listen('plant/state')
    probe.matched('plant/state')
    assert probe.reset().success  # the first plant is running: past its start-up check
    probe.wait_for(lambda: states, 20, 'the first plant')
    second = start('queue_sim', '--params-file', str(CONFIG / 'queues-equal.yaml'), '-r', f'__ns:={NS}',
                   '-r', '__node:=plant2')
    rc = second.wait()
    assert rc == 2, second.output
    lines = [line for line in _error_lines(second.output) if 'error' in line]
    assert len(lines) == 1 and f'another publisher on {NS}/plant/state ({NS}/plant)' in lines[0], second.output
    assert 'Traceback' not in second.output
    # the running plant goes on: it answers its resets and publishes
    n = len(states)
    assert probe.reset().message.startswith('episode=1 ')
    probe.wait_for(lambda: len(states) > n, 20, 'the first plant after the refusal')
    assert first.stop() == 0


def test_two_plants_started_together_both_refuse(start):
    a = start('queue_sim', '--params-file', str(CONFIG / 'queues-lqf.yaml'), '-r', f'__ns:={NS}')
    b = start('queue_sim', '--params-file', str(CONFIG / 'queues-lqf.yaml'), '-r', f'__ns:={NS}',
              '-r', '__node:=plant_b')
    assert a.wait() == 2 and b.wait() == 2, (a.output, b.output)
    assert f'({NS}/plant_b)' in a.output and f'({NS}/plant)' in b.output
