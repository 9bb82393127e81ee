"""The launch files' plain-Python part (launch/_scenario_launch.py): arguments -> the nodes started.

launch and launch_ros are not installed here (the PyPI ROS wheels), so the LaunchDescription itself
is not built; :func:`launch_plan` is everything it holds, checked against the graph plan that
improper-mixer-run starts.
"""
from __future__ import annotations

import ast
import sys

import pytest

from improper_mixer import scenarios
from improper_mixer.graph_plan import plan_graph

from conftest import ROOT

sys.path.insert(0, str(ROOT / 'launch'))
import _scenario_launch as helper  # noqa: E402

sys.path.remove(str(ROOT / 'launch'))


def _by_name(rows):
    return {r['name']: r for r in rows}


def test_defaults_start_the_graph_plan_of_improper_mixer_run():
    rows = helper.launch_plan('queues-lqf')
    plan = plan_graph(scenarios.load_scenario('queues-lqf'))
    assert [(r['name'], r['executable']) for r in rows] == [(n.name, n.executable) for n in plan]
    assert all(r['namespace'] == 'queues_lqf' and r['params_file'].endswith('config/queues-lqf.yaml') for r in rows)
    nodes = _by_name(rows)
    assert nodes['plant']['parameters'] == {} and not nodes['plant']['use_sim_time']
    assert nodes['lqf']['parameters'] == {'use_sim_time': True}
    assert nodes['mixer']['parameters'] == {'use_sim_time': True, 'iterations': 0}
    assert helper.node_specs('queues-lqf') == [{k: r[k] for k in ('name', 'executable', 'namespace', 'params_file',
                                                                  'use_sim_time')} for r in rows]


def test_estimator_settings_seed_namespace_and_sim_time_reach_the_nodes_typed():
    rows = helper.launch_plan('queues-lqf', {'estimator': 'score', 'learning_rate': '1e-4', 'episodes': '4',
                                             'runs': '3', 'rollouts': '5', 'iterations': '7', 'seed': '11',
                                             'result_path': '/tmp/r.json', 'namespace': 'mine',
                                             'use_sim_time': 'false'})
    nodes = _by_name(rows)
    assert nodes['mixer']['parameters'] == {'seed': 11, 'use_sim_time': False, 'estimator': 'score',
                                            'learning_rate': 1e-4, 'episodes': 4, 'runs': 3, 'rollouts': 5,
                                            'iterations': 7, 'result_path': '/tmp/r.json'}
    assert isinstance(nodes['mixer']['parameters']['learning_rate'], float)  # not the YAML string '1e-4'
    assert nodes['plant']['parameters'] == {'seed': 11}
    assert nodes['always_q1']['parameters'] == {'seed': 11, 'use_sim_time': False}
    assert all(r['namespace'] == 'mine' and not r['use_sim_time'] for r in rows)


def test_record_starts_the_recorder_first_with_the_plans_topics(tmp_path):
    rows = helper.launch_plan('cartpole-asymmetric', {'record': 'true', 'bag': str(tmp_path / 'bag')})
    assert [r['name'] for r in rows] == ['recorder', 'plant', 'k_opt', 'k_plus', 'mixer']
    rec = rows[0]
    assert rec['executable'] == 'recorder' and rec['use_sim_time']
    topics = dict(zip(rec['parameters']['topics'], rec['parameters']['types']))
    assert topics['/cartpole_asymmetric/plant/command'] == 'geometry_msgs/msg/WrenchStamped'
    assert {'/cartpole_asymmetric/k_opt/command', '/cartpole_asymmetric/mixer/selected', '/clock'} <= set(topics)
    assert rec['parameters']['bag'] == str(tmp_path / 'bag')
    assert _by_name(rows)['mixer']['parameters']['wait_for_observers'] == 1  # the bag misses no tick
    assert 'recorder' not in [r['name'] for r in helper.launch_plan('cartpole-asymmetric')]


def test_params_file_replaces_the_scenario_file(tmp_path):
    own = tmp_path / 'two.yaml'
    own.write_text((ROOT / 'config' / 'queues-equal.yaml').read_text())
    rows = helper.launch_plan('queues-lqf', {'params_file': str(own)})
    assert [r['name'] for r in rows] == ['plant', 'always_q1', 'always_q2', 'mixer']
    assert all(r['params_file'] == str(own) for r in rows) and rows[0]['namespace'] == 'two'


@pytest.mark.parametrize('arguments,needle', [
    ({'learning_rate': 'fast'}, 'launch argument learning_rate must be a number'),
    ({'runs': '2.5'}, 'launch argument runs must be an integer'),
    ({'record': 'maybe'}, 'launch argument record must be true or false'),
    ({'learnng_rate': '0.1'}, "unknown launch arguments ['learnng_rate']"),
])
def test_bad_arguments_are_one_line_errors(arguments, needle):
    with pytest.raises(ValueError, match='^' + needle.replace('[', r'\[').replace(']', r'\]')):
        helper.launch_plan('queues-lqf', arguments)


def test_every_launch_file_declares_the_arguments_and_uses_the_helper():
    names = [name for name, _, _ in helper.ARGUMENTS]
    assert {'estimator', 'learning_rate', 'episodes', 'runs', 'rollouts', 'params_file', 'namespace',
            'use_sim_time', 'iterations', 'seed', 'result_path', 'record'} <= set(names)
    for f in sorted((ROOT / 'launch').glob('*.launch.py')):
        if f.name == 'fleet.launch.py':  # not a scenario's: launch/_fleet_launch.py (test_fleet_launch.py)
            continue
        tree = ast.parse(f.read_text())
        calls = [n for n in ast.walk(tree) if isinstance(n, ast.Call) and getattr(n.func, 'attr', '') == 'generate']
        assert len(calls) == 1 and calls[0].args[0].value == f.name[:-len('.launch.py')], f.name
