"""The fleet launch file's plain-Python part (launch/_fleet_launch.py): arguments -> the nodes started.

launch and launch_ros are not installed here (the PyPI ROS wheels), so :func:`launch_plan` is
checked against the graph plan improper-mixer-run --plants N starts (plan_fleet), and
:func:`generate` is run against a stand-in of the four launch classes it uses, which records what
the launch_ros ``Node`` would be given.
"""
from __future__ import annotations

import ast
import sys
import types

import pytest

from improper_mixer import run, scenarios
from improper_mixer.graph_plan import plan_fleet

from conftest import ROOT

sys.path.insert(0, str(ROOT / 'launch'))
import _fleet_launch as helper  # noqa: E402

sys.path.remove(str(ROOT / 'launch'))

_ROW_KEYS = ('name', 'executable', 'namespace', 'params_file', 'parameters', 'remappings')


def _rows_of(plan):
    return [{k: row[k] for k in _ROW_KEYS} for row in plan.launch_nodes()]


def _rows(rows):
    return [{k: row[k] for k in _ROW_KEYS} for row in rows]


def test_defaults_start_plan_fleets_learner_and_two_groups():
    rows = helper.launch_plan()
    sc = scenarios.load_scenario(rows[0]['params_file'])  # config/queues-equal.yaml, installed or not
    assert _rows(rows) == _rows_of(plan_fleet(sc, 2, node_params={'mixer': {'iterations': 0, 'resume': False}}))
    assert [r['key'] for r in rows] == ['learner'] + [f'group_{i}/{n}' for i in range(2)
                                                      for n in ('plant', 'always_q1', 'always_q2', 'mixer')]
    by_key = {r['key']: r for r in rows}
    learner = by_key['learner']
    assert learner['namespace'] == 'queues_equal' and learner['remappings'] == [] and not learner['use_sim_time']
    assert learner['parameters']['controllers'] == ['always_q1', 'always_q2']
    assert learner['parameters']['iterations'] == 0 and learner['parameters']['resume'] is False
    for i in range(2):
        mixer = by_key[f'group_{i}/mixer']
        assert mixer['namespace'] == f'queues_equal/group_{i}'
        assert mixer['parameters']['fleet_learner'] == '/queues_equal/learner'
        assert mixer['parameters']['iterations'] == 0 and mixer['use_sim_time']
        assert not by_key[f'group_{i}/plant']['use_sim_time']
        for n in ('plant', 'always_q1', 'always_q2', 'mixer'):  # every group on its own plant's clock
            assert by_key[f'group_{i}/{n}']['remappings'] == [('/clock', f'/queues_equal/group_{i}/clock')]
    assert all(r['params_file'].endswith('config/queues-equal.yaml') for r in rows)


def test_the_launch_starts_what_improper_mixer_run_plants_n_starts(tmp_path):
    out = tmp_path / 'out'
    args = run._parser().parse_args(['queues-equal', '--plants', '3', '--estimator', 'score', '--episodes', '16',
                                     '--learning-rate', '0.003', '--iterations', '5', '--seed', '7',
                                     '--episode-length', '40', '--no-bag'])
    rows = helper.launch_plan({'plants': '3', 'estimator': 'score', 'episodes': '16', 'learning_rate': '0.003',
                               'iterations': '5', 'seed': '7', 'episode_length': '40',
                               'result_path': str(out / 'mixer_result.json'),
                               'group_results': str(out / 'groups' / '{group}.json')})
    sc = scenarios.load_scenario(rows[0]['params_file'])
    orchestrated = run.build_plan(sc, args, str(out / 'mixer_result.json'), None)
    assert _rows(rows) == _rows_of(orchestrated)
    learner = rows[0]['parameters']
    assert (learner['estimator'], learner['episodes'], learner['iterations'], learner['seed'],
            learner['episode_length']) == ('score', 16, 5, 7, 40)
    assert isinstance(learner['learning_rate'], float) and learner['learning_rate'] == 0.003
    assert rows[-1]['parameters']['result_path'] == str(out / 'groups' / 'group_2.json')


def test_namespace_params_file_checkpoint_and_group_timeout(tmp_path):
    own = tmp_path / 'two.yaml'
    own.write_text((ROOT / 'config' / 'queues-equal.yaml').read_text())
    rows = helper.launch_plan({'params_file': str(own), 'namespace': 'fleet', 'plants': '1',
                               'checkpoint_path': str(tmp_path / 'ck.json'), 'resume': 'true',
                               'group_timeout': '2.5'})
    assert [r['namespace'] for r in rows] == ['fleet'] + ['fleet/group_0'] * 4
    assert all(r['params_file'] == str(own) for r in rows)
    learner, mixer = rows[0]['parameters'], rows[-1]['parameters']
    assert (learner['checkpoint_path'], learner['resume'], learner['group_timeout']) == \
        (str(tmp_path / 'ck.json'), True, 2.5)
    assert mixer['fleet_learner'] == '/fleet/learner' and mixer['checkpoint_path'] == '' and mixer['resume'] is False
    assert 'group_timeout' not in mixer


@pytest.mark.parametrize('arguments,needle', [
    ({'plants': 'two'}, 'launch argument plants must be an integer'),
    ({'plants': '0'}, 'launch argument plants must be a positive integer'),
    ({'episodes': '2.5'}, 'launch argument episodes must be an integer'),
    ({'learning_rate': 'fast'}, 'launch argument learning_rate must be a number'),
    ({'resume': 'maybe'}, 'launch argument resume must be true or false'),
    ({'group_timeout': '0'}, 'launch argument group_timeout must be > 0'),
    ({'group_results': '/tmp/g.json'}, 'launch argument group_results must hold {group}'),
    ({'plant': '2'}, "unknown launch arguments ['plant']"),
])
def test_bad_arguments_are_one_line_errors(arguments, needle):
    with pytest.raises(ValueError) as info:
        helper.launch_plan(arguments)
    assert str(info.value).startswith(needle) and '\n' not in str(info.value)


def _stand_in_launch(monkeypatch):
    """The launch classes generate() uses, recording their arguments (launch is not installed here)."""
    class Recorded:
        def __init__(self, *args, **kwargs):
            self.args, self.kwargs = args, kwargs

    class LaunchConfiguration:
        def __init__(self, name):
            self.name = name

        def perform(self, context):
            return context[self.name]

    mods = {name: types.ModuleType(name) for name in
            ('launch', 'launch.actions', 'launch.substitutions', 'launch_ros', 'launch_ros.actions')}
    mods['launch'].LaunchDescription = type('LaunchDescription', (Recorded,), {})
    mods['launch.actions'].DeclareLaunchArgument = type('DeclareLaunchArgument', (Recorded,), {})
    mods['launch.actions'].OpaqueFunction = type('OpaqueFunction', (Recorded,), {})
    mods['launch.substitutions'].LaunchConfiguration = LaunchConfiguration
    mods['launch_ros.actions'].Node = type('Node', (Recorded,), {})
    for name, mod in mods.items():
        monkeypatch.setitem(sys.modules, name, mod)


def test_generate_gives_each_planned_node_its_namespace_name_parameters_and_remappings(monkeypatch):
    _stand_in_launch(monkeypatch)
    description = helper.generate()
    *declared, opaque = description.args[0]
    assert [(d.args[0], d.kwargs['default_value']) for d in declared] == [(n, v) for n, v, _ in helper.ARGUMENTS]
    context = {name: default for name, default, _ in helper.ARGUMENTS}
    context.update(plants='3', estimator='score', seed='5')
    nodes = opaque.kwargs['function'](context)
    rows = helper.launch_plan({'plants': '3', 'estimator': 'score', 'seed': '5'})
    assert len(nodes) == len(rows) == 1 + 3 * 4
    for node, row in zip(nodes, rows):
        kw = node.kwargs
        assert (kw['package'], kw['executable'], kw['name'], kw['namespace']) == \
            ('improper_mixer', row['executable'], row['name'], row['namespace'])
        assert kw['parameters'] == [row['params_file'], row['parameters']]
        assert kw['remappings'] == row['remappings'] and all(isinstance(r, tuple) for r in kw['remappings'])
    assert nodes[-1].kwargs['remappings'] == [('/clock', '/queues_equal/group_2/clock')]
    assert nodes[0].kwargs['parameters'][1]['estimator'] == 'score' and nodes[0].kwargs['parameters'][1]['seed'] == 5


def test_fleet_launch_file_uses_the_fleet_helper_and_is_installed():
    tree = ast.parse((ROOT / 'launch' / 'fleet.launch.py').read_text())
    calls = [n for n in ast.walk(tree) if isinstance(n, ast.Call) and getattr(n.func, 'attr', '') == 'generate']
    assert len(calls) == 1 and not calls[0].args
    assert "'_fleet_launch.py'" in (ROOT / 'launch' / 'fleet.launch.py').read_text()
    assert "glob('launch/*.py')" in (ROOT / 'setup.py').read_text()  # installs fleet.launch.py and its helper
    assert {'scenario', 'plants', 'estimator', 'iterations', 'seed', 'result_path'} <= \
        {name for name, _, _ in helper.ARGUMENTS}
