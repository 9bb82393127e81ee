"""The mixer's parameters as a ROS user meets them, through the installed executable.

* ``-p`` after ``--params-file`` wins (rcl alone would let the file's ``/**/mixer`` section win);
* ``ros2 param set`` (the set_parameters service): a dynamic parameter is applied, a bad value is
  refused with the start-up check's reason, a read-only one is refused; every parameter is
  described (description, range);
* typos (an unknown key in the mixer's section or in ``-p``) and duplicate YAML keys stop the node
  with one error line naming the closest valid name, exit code 2;
* ``~/set_learning`` (std_srvs/SetBool) switches learning off and on, and the ``learning``
  parameter follows.
The mixer is started without a plant: it waits for the graph, which is all these checks need.
"""
from __future__ import annotations

import os
import signal
import subprocess

import pytest

rclpy = pytest.importorskip('rclpy')

from conftest import ROOT, installed_executable  # noqa: E402

SCENARIO = str(ROOT / 'config' / 'queues-lqf.yaml')


class Client:
    """A parameter client of /t/mixer on a context of its own."""

    def __init__(self, domain: int):
        from rclpy.parameter_client import AsyncParameterClient
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx, domain_id=domain)
        self.node = rclpy.create_node('param_client', context=self.ctx)
        self.params = AsyncParameterClient(self.node, '/t/mixer')
        assert self.params.wait_for_services(30), 'the mixer offers no parameter services'

    def call(self, future):
        from rclpy.executors import SingleThreadedExecutor
        ex = SingleThreadedExecutor(context=self.ctx)
        ex.add_node(self.node)
        ex.spin_until_future_complete(future, timeout_sec=20)
        ex.remove_node(self.node)
        assert future.done(), 'no answer within 20 s'
        return future.result()

    def names(self, timeout=30.0):
        """The declared parameter names, once the node has declared its own (its parameter
        services answer from the moment the node exists, before it declares anything)."""
        import time
        deadline = time.monotonic() + timeout
        while True:
            names = self.call(self.params.list_parameters()).result.names
            if 'learning_rate' in names or time.monotonic() > deadline:
                return names
            time.sleep(0.1)

    def get(self, names):
        from rclpy.parameter import parameter_value_to_python
        return [parameter_value_to_python(v) for v in self.call(self.params.get_parameters(names)).values]

    def set(self, name, value):
        from rclpy.parameter import Parameter
        res = self.call(self.params.set_parameters([Parameter(name, value=value)])).results[0]
        return res.successful, res.reason

    def close(self):
        self.node.destroy_node()
        rclpy.shutdown(context=self.ctx)


def start_mixer(domain, *ros_args):
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain))
    cmd = [installed_executable('mixer'), '--ros-args', '--params-file', SCENARIO, *ros_args, '-r', '__ns:=/t']
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)


def stop(proc) -> str:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGINT)
    out, _ = proc.communicate(timeout=30)
    return out


@pytest.fixture
def mixer(ros_domain):
    proc = start_mixer(ros_domain, '-p', 'estimator:=score', '-p', 'learning_rate:=0.03')
    client = Client(ros_domain)
    yield proc, client
    client.close()
    stop(proc)


def test_dash_p_after_the_params_file_wins(mixer):
    _, client = mixer
    # the file's /**/mixer section says estimator: paper, learning_rate: 1e-4, runs: 10
    assert client.get(['estimator', 'learning_rate', 'runs']) == ['score', 0.03, 10]


def test_param_set_applies_dynamic_parameters_and_refuses_the_rest_with_a_reason(mixer):
    proc, client = mixer
    assert client.set('learning_rate', 1e-9) == (True, '')
    assert client.get(['learning_rate']) == [1e-9]
    ok, reason = client.set('learning_rate', 'hello')
    assert not ok and "'learning_rate' must be a number" in reason
    ok, reason = client.set('learning_rate', 0.0)
    assert not ok and 'must be > 0' in reason
    assert client.get(['learning_rate']) == [1e-9]       # a refused value is not applied
    ok, reason = client.set('estimator', 'bogus')
    assert not ok and 'read-only' in reason
    assert client.set('inputs.lqf.timeout', 2) == (True, '')
    assert client.set('dwell_ticks', 3) == (True, '')
    ok, reason = client.set('dwell_ticks', 0)
    assert not ok and 'dwell_ticks' in reason
    assert client.set('learning', False) == (True, '')
    out = stop(proc)
    assert 'applied learning_rate=1e-09' in out and 'learning off' in out, out


def test_every_parameter_is_described(mixer):
    _, client = mixer
    names = client.names()
    described = client.call(client.params.describe_parameters(names)).descriptors
    ours = [d for d in described if d.name not in ('use_sim_time', 'start_type_description_service')
            and not d.name.startswith('qos_overrides')]
    assert len(ours) > 30
    assert all(d.description for d in ours), [d.name for d in ours if not d.description]
    by_name = {d.name: d for d in ours}
    assert by_name['learning_rate'].floating_point_range and not by_name['learning_rate'].read_only
    assert by_name['episode_length'].integer_range and by_name['episode_length'].read_only
    assert by_name['gamma'].floating_point_range[0].to_value == 1.0


def test_set_learning_service_switches_learning_and_the_parameter_follows(mixer):
    from std_srvs.srv import SetBool
    _, client = mixer
    cli = client.node.create_client(SetBool, '/t/mixer/set_learning')
    assert cli.wait_for_service(20)
    res = client.call(cli.call_async(SetBool.Request(data=False)))
    assert res.success and 'learning off' in res.message
    assert client.get(['learning']) == [False]
    res = client.call(cli.call_async(SetBool.Request(data=True)))
    assert res.success and 'learning on' in res.message and client.get(['learning']) == [True]


@pytest.mark.parametrize('args,needle', [
    (['-p', 'learnng_rate:=0.1'], "unknown parameter 'learnng_rate' for node mixer (from -p learnng_rate); "
                                  "did you mean 'learning_rate'?"),
    (['-p', 'gama:=0.5'], "did you mean 'gamma'?"),
])
def test_typos_stop_the_node_with_the_closest_name(ros_domain, args, needle):
    proc = start_mixer(ros_domain, *args)
    proc.wait(30)
    out = proc.communicate()[0]
    assert proc.returncode == 2 and needle in out, out
    assert len([line for line in out.splitlines() if 'error' in line.lower()]) == 1, out


def test_typo_and_duplicate_key_in_a_params_file(ros_domain, tmp_path):
    typo = tmp_path / 'typo.yaml'
    typo.write_text('/**/mixer:\n  ros__parameters:\n    episods: 4\n')
    dup = tmp_path / 'dup.yaml'
    dup.write_text('/**/mixer:\n  ros__parameters:\n    gamma: 0.9\n    gamma: 0.5\n')
    for path, needle in ((typo, "unknown parameter 'episods'"), (dup, "duplicate key 'gamma'")):
        proc = start_mixer(ros_domain, '--params-file', str(path))
        proc.wait(30)
        out = proc.communicate()[0]
        assert proc.returncode == 2 and needle in out, out
    assert 'line 4' in out   # the duplicate's error names its line


def test_a_parameter_dump_after_param_set_starts_the_mixer_again(ros_domain, tmp_path):
    """What `ros2 param dump` writes (every parameter's current value) starts the mixer, also after
    a `param set`; it used to write values the mixer had accepted but could not start with."""
    import yaml
    proc = start_mixer(ros_domain)
    client = Client(ros_domain)
    try:
        assert client.set('learning_rate', 1e-9) == (True, '')
        assert not client.set('learning_rate', 'hello')[0]
        values = {}
        for name in client.names():   # one by one: the service answers nothing for a list holding an unset one
            got = client.get([name])
            if got:
                values[name] = got[0]
    finally:
        client.close()
        stop(proc)
    values = {k: (list(v) if isinstance(v, (list, tuple)) else v) for k, v in values.items()
              if v is not None and not k.startswith('qos_overrides')}
    assert values['learning_rate'] == 1e-9
    dump = tmp_path / 'dump.yaml'
    dump.write_text(yaml.safe_dump({'/t/mixer': {'ros__parameters': values}}))
    env = dict(os.environ, ROS_DOMAIN_ID=str(ros_domain))
    again = subprocess.Popen([installed_executable('mixer'), '--ros-args', '--params-file', str(dump), '-r', '__ns:=/t'],
                             env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                             start_new_session=True)
    client = Client(ros_domain)
    try:
        assert 'learning_rate' in client.names()   # configured from the dump
        assert client.get(['learning_rate', 'controllers']) == [1e-9, ['always_q1', 'always_q2', 'lqf']]
    finally:
        client.close()
        out = stop(again)
    assert again.returncode == 0 and 'error' not in out.lower(), out
