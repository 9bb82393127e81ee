"""The plant registry, the graph plan and the one --set parser; a user's plant as one module plus one file.

The user's plant (``TANK_MODULE``, written to tmp_path and put on sys.path / PYTHONPATH) is what
docs/design.md's "Adding a plant" section describes: it runs offline through the experiment
runner and, as separate processes, through ``improper-mixer-run``, with the graph's theta sequence
equal to the offline batch's bit for bit.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from improper_mixer import plants, scenarios
from improper_mixer.graph_plan import parse_set, plan_graph

TANK_MODULE = textwrap.dedent('''
    """A tank: level x in [0, 10] fed by random inflow; the action opens the outlet valve."""
    import numpy as np

    from improper_mixer.plants import GENERIC_CONTROLLER_EXECUTABLE, GENERIC_SIM_EXECUTABLE, ControllerKind, PlantSpec


    class Tank:
        state_dim, action_dim, start_noise_dim, step_noise_dim = 1, 1, 1, 1
        state_names = ('level',)

        def __init__(self, inflow=0.5, target=2.0):
            self.inflow, self.target = float(inflow), float(target)
            self.neutral_action = np.zeros(1)

        def reset(self, noise, episodes=None):
            self._x = 5.0 * np.asarray(noise, dtype=np.float64)[:, :1]
            return self._x.copy()

        def step(self, actions, noise):
            a = np.clip(np.asarray(actions, dtype=np.float64).reshape(-1, 1), 0.0, 1.0)
            reward = -np.abs(self._x[:, 0] - self.target)
            self._x = np.clip(self._x + 2.0 * self.inflow * np.asarray(noise)[:, :1] - a, 0.0, 10.0)
            return self._x.copy(), reward, np.zeros(len(self._x), dtype=bool)


    class Valve:
        def __init__(self, name, opening=None, gain=None):
            self.name, self.opening, self.gain = name, opening, gain

        def act(self, states):
            s = np.asarray(states, dtype=np.float64)
            if self.gain is None:
                return np.full((len(s), 1), float(self.opening))
            return np.clip(self.gain * (s[:, :1] - 2.0), 0.0, 1.0)


    def build_valve(name, params):
        if params.get('mode', 'fixed') == 'fixed':
            return Valve(name, opening=float(params.get('opening', 0.5)))
        return Valve(name, gain=float(params['gain']))


    VALVE = ControllerKind('valve', build_valve, GENERIC_CONTROLLER_EXECUTABLE, 'sensor_msgs/msg/JointState',
                           state_dim=lambda params: 1, defaults={'mode': 'fixed', 'opening': 0.5, 'gain': 0.0},
                           examples=lambda: [Valve('shut', opening=0.0), Valve('p', gain=0.7)])
    PLANT = PlantSpec('tank', lambda params: Tank(params.get('inflow', 0.5)), 0.1, GENERIC_SIM_EXECUTABLE,
                      'sensor_msgs/msg/JointState', (VALVE,), joint_names=lambda n: ['level'],
                      defaults={'inflow': 0.5})
''')

TANK_SCENARIO = textwrap.dedent('''
    /**:
      ros__parameters:
        seed: 3
        episode_length: 12
        plant_module: my_tank
    /**/plant:
      ros__parameters:
        plant: tank
        inflow: 0.4
    /**/mixer:
      ros__parameters:
        controllers: [half_open, proportional]
        command_type: sensor_msgs/msg/JointState
        estimator: score
        episodes: 3
        learning_rate: 0.05
        gamma: 0.9
    /**/half_open:
      ros__parameters:
        kind: valve
        opening: 0.5
    /**/proportional:
      ros__parameters:
        kind: valve
        mode: proportional
        gain: 0.8
''')


@pytest.fixture
def tank(tmp_path, monkeypatch):
    """The user's plant module and scenario file in tmp_path, importable from this process."""
    (tmp_path / 'my_tank.py').write_text(TANK_MODULE)
    path = tmp_path / 'tank.yaml'
    path.write_text(TANK_SCENARIO)
    monkeypatch.syspath_prepend(str(tmp_path))
    yield path
    plants._REGISTRY.pop('tank', None)
    sys.modules.pop('my_tank', None)


# -- the registry -------------------------------------------------------------------------------------
def test_builtin_plants_come_from_the_entry_points():
    found = plants.registered_plants()
    assert {'cartpole', 'two_queues', 'path_graph', 'chain_mdp', 'nonconcavity_mdp'} <= set(found)
    assert found['cartpole'].module == 'sim_nodes.cartpole' and found['two_queues'].module == 'sim_nodes.queues'
    kinds = plants.registered_controller_kinds()
    assert kinds['queue'] is plants.plant_spec('path_graph').controller('queue')  # one kind, two plants
    assert (kinds['linear_feedback'].executable, kinds['queue'].executable) == ('linear_feedback_controller',
                                                                               'queue_controller')


def test_entry_points_are_visible_in_the_colcon_layout():
    """The installed package's entry points (colcon --symlink-install: build/.../egg-info on PYTHONPATH)."""
    from importlib.metadata import entry_points
    names = {ep.name: ep.value for ep in entry_points(group=plants.ENTRY_POINT_GROUP)}
    assert names.get('two_queues') == 'sim_nodes.queues' and names.get('queue') == 'sim_nodes.queues'
    # a fresh process that looks up one plant imports only that plant's module
    code = ('import sys; from improper_mixer import plants; plants.plant_spec("two_queues"); '
            'print(sorted(m for m in sys.modules if m.startswith("sim_nodes.")))')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip() == "['sim_nodes.queues']"


def test_an_unbuilt_checkout_reads_the_entries_from_setup_py():
    from importlib.metadata import entry_points
    installed = sorted((ep.name, ep.value) for ep in entry_points(group=plants.ENTRY_POINT_GROUP))
    assert sorted(plants._source_tree_entries()) == installed
    env = {k: v for k, v in os.environ.items() if k != 'PYTHONPATH'}  # neither built nor sourced
    code = 'from improper_mixer import plants; print(plants.plant_spec("path_graph").module)'
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, timeout=60, env=env,
                         cwd=str(plants.__file__).rsplit('/improper_mixer/', 1)[0], check=True)
    assert out.stdout.strip() == 'sim_nodes.path_graph'


def test_improper_mixer_imports_no_plant_package():
    code = ('import sys; import improper_mixer.scenarios, improper_mixer.experiments, improper_mixer.run, '
            'improper_mixer.graph_plan, improper_mixer.plants; '
            'print([m for m in sys.modules if m.startswith("sim_nodes")])')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip() == '[]'


def test_lookup_errors_name_the_registered_ones():
    with pytest.raises(ValueError, match=r"unknown plant 'bogus'; registered plants: .*cartpole.*two_queues"):
        plants.plant_spec('bogus')
    with pytest.raises(ValueError, match=r"unknown controller kind 'pid'; registered kinds: .*linear_feedback"):
        plants.controller_kind('pid')
    with pytest.raises(ValueError, match="cannot import plant module 'no_such_module_xyz'"):
        plants.plant_spec('tank', 'no_such_module_xyz')
    with pytest.raises(ValueError, match='exports no PLANT'):
        plants.load_module('improper_mixer.policy')
    with pytest.raises(ValueError, match=r"plant 'cartpole' has no controller kind 'queue'"):
        plants.plant_spec('cartpole').controller('queue')


def test_a_second_plant_under_a_taken_name_is_refused():
    spec = plants.plant_spec('cartpole')
    clone = plants.PlantSpec('cartpole', spec.build, spec.dt, spec.executable, spec.command_type, spec.controllers)
    with pytest.raises(ValueError, match="plant 'cartpole' is registered twice"):
        plants.register(clone, 'somebody.else')
    assert plants.plant_spec('cartpole') is spec


def test_scenario_builders_go_through_the_registry():
    sc = scenarios.load_scenario('path-graph')
    assert sc.plant_spec.name == 'path_graph' and sc.plant_spec.dt == 0.01
    assert type(sc.build_plant()).__name__ == 'PathGraph'
    assert [type(c).__name__ for c in sc.build_controllers()] == ['MaxWeight', 'MaxEgressRate', 'FixedSet',
                                                                  'FixedSet', 'FixedSet']
    with pytest.raises(ValueError, match=r"^plant.plant: unknown plant 'nope'"):
        scenarios.build_plant({'plant': 'nope'})
    with pytest.raises(ValueError, match=r"^k1.kind: unknown controller kind None"):
        scenarios.build_controller('k1', {})
    with pytest.raises(ValueError, match=r'k1.policy must be one of always, lqf'):
        scenarios.build_controller('k1', {'kind': 'queue', 'policy': 'sometimes'})


# -- --set and the graph plan -------------------------------------------------------------------------
def test_parse_set_is_strict():
    assert parse_set(['plant.reward=alive', 'k_plus.delta_seed=26', 'mixer.gamma=0.99', 'mixer.x=',
                      'all.seed=[1, 2]']) == {
        'plant': {'reward': 'alive'}, 'k_plus': {'delta_seed': 26}, 'mixer': {'gamma': 0.99, 'x': ''},
        'all': {'seed': [1, 2]}}
    for bad in ('nodot=1', 'plant.x', '.x=1', 'plant.=1'):
        with pytest.raises(ValueError, match='node.param=value'):
            parse_set([bad])
    with pytest.raises(ValueError, match='not valid YAML'):
        parse_set(['mixer.x=[1, 2'])
    with pytest.raises(ValueError, match=r"unknown nodes \['nobody'\]; nodes: plant, mixer"):
        parse_set(['nobody.x=1'], nodes=['plant', 'mixer'])


def test_experiment_and_run_share_the_parser():
    from improper_mixer import experiments, run
    assert experiments.parse_set is parse_set and run.parse_set is parse_set
    with pytest.raises(ValueError, match=r"no node 'nobody' in scenario queues-equal; nodes: plant, mixer, always_q1"):
        experiments.Experiment('queues-equal', params=parse_set(['nobody.x=1']))
    exp = experiments.Experiment('queues-equal', params=parse_set(['all.buffer=7', 'plant.buffer=9']))
    assert exp.plant.buffer == 9 and exp.scenario.controllers[0][1]['buffer'] == 7  # a node's own value wins


def test_graph_plan_of_a_scenario():
    sc = scenarios.load_scenario('cartpole-symmetric')
    plan = plan_graph(sc, shared={'seed': 4}, node_params={'mixer': {'iterations': 3}},
                      sets={'all': {'episode_length': 50}, 'plant': {'force_mag': 5}})
    assert plan.namespace == '/cartpole_symmetric'
    assert [(n.name, n.executable, n.role, n.kind) for n in plan] == [
        ('plant', 'cartpole_sim', 'plant', 'cartpole'),
        ('k_minus', 'linear_feedback_controller', 'controller', 'linear_feedback'),
        ('k_plus', 'linear_feedback_controller', 'controller', 'linear_feedback'),
        ('mixer', 'mixer', 'mixer', None)]
    assert [n.use_sim_time for n in plan] == [False, True, True, True]
    assert plan.node('plant').params == {'seed': 4, 'episode_length': 50, 'force_mag': 5.0}  # coerced to float
    assert plan.node('mixer').params == {'seed': 4, 'use_sim_time': True, 'iterations': 3, 'episode_length': 50}
    assert plan.ros_args(plan.node('k_plus'), 'o.yaml') == [
        '--ros-args', '--params-file', str(sc.path), '--params-file', 'o.yaml', '-r', '__ns:=/cartpole_symmetric',
        '-r', '__node:=k_plus']
    import yaml
    doc = yaml.safe_load(plan.overrides_yaml())
    assert doc['/cartpole_symmetric/plant']['ros__parameters']['force_mag'] == 5.0
    assert 'use_sim_time' not in doc['/cartpole_symmetric/plant']['ros__parameters']
    launch = plan.launch_nodes()
    assert launch[0] == {'name': 'plant', 'executable': 'cartpole_sim', 'namespace': 'cartpole_symmetric',
                         'params_file': str(sc.path), 'use_sim_time': False}


def test_graph_plan_refuses_a_mixer_of_another_command_type(tank, tmp_path):
    bad = tmp_path / 'bad.yaml'
    bad.write_text(TANK_SCENARIO.replace('command_type: sensor_msgs/msg/JointState',
                                         'command_type: geometry_msgs/msg/WrenchStamped'))
    with pytest.raises(ValueError, match="mixer.command_type is geometry_msgs/msg/WrenchStamped, but plant 'tank' "
                                         'takes sensor_msgs/msg/JointState'):
        plan_graph(scenarios.load_scenario(bad))


def test_the_harness_starts_what_the_run_plans(tmp_path):
    from test_faults_harness import Graph
    g = Graph(tmp_path, 5, 'queues-equal', shared={'episode_length': 40})
    cmd = g.command('always_q2', {'queue': 2})
    assert cmd[0].endswith('/queue_controller') and cmd[-1] == '__node:=always_q2'
    import yaml
    doc = yaml.safe_load(open(cmd[cmd.index('--params-file', 3) + 1]).read())
    assert doc == {'/queues_equal/always_q2': {'ros__parameters': {'episode_length': 40, 'use_sim_time': True,
                                                                     'queue': 2}}}
    assert g.executable('plant').endswith('/queue_sim')


# -- a user's plant: one module plus one scenario file ------------------------------------------------
def test_user_plant_runs_offline_through_the_experiment_runner(tank, tmp_path):
    from improper_mixer import experiments
    r = experiments.run_experiment(str(tank), trials=2, iterations=3, out=tmp_path / 'out', plots=False,
                                   progress=False, eval_episodes=30, grid_points=5)
    assert r['experiment'] == 'tank' and r['controllers'] == ['half_open', 'proportional']
    assert r['env_steps'] == 2 * 3 * 3 * 12  # trials x iterations x episodes x lt (never terminates)
    assert r['settings']['estimator'] == 'score' and r['settings']['learning_rate'] == 0.05
    assert set(r['values']) >= {'half_open', 'proportional', 'learned'} and len(r['value_grid']['p1']) == 5
    assert r['support'] and (tmp_path / 'out' / 'result.json').exists()
    # its spec's sizes and its controllers pass the same-float contract too
    from test_controller_contract import contract_violations
    spec = plants.plant_spec('tank')
    for c in spec.controllers[0].examples():
        assert not contract_violations(c, spec.states(np.random.default_rng(1), 1000))
    # and the CLI takes the file as NAME
    assert experiments.main([str(tank), '--iterations', '1', '--trials', '1', '--no-plots', '--quiet',
                             '--eval-episodes', '10', '--out', str(tmp_path / 'cli')]) == 0


def test_user_plant_runs_through_the_graph_bit_for_bit(tank, tmp_path, ros_domain, install_exe):
    """Separate processes (generic plant_sim and controller executables), theta == offline."""
    from improper_mixer.rollout import OfflineRunner
    iterations = 2
    env = dict(os.environ, PYTHONPATH=f'{tank.parent}{os.pathsep}{os.environ.get("PYTHONPATH", "")}')
    out = tmp_path / 'run'
    proc = subprocess.run([install_exe('improper-mixer-run'), str(tank), '--iterations', str(iterations), '--no-bag',
                           '--out', str(out), '--timeout', '100', '--no-evaluate'],
                          capture_output=True, text=True, timeout=130, env=env)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    result = json.loads((out / 'result.json').read_text())
    assert result['settings']['exit_codes'] == {'plant': 0, 'half_open': 0, 'proportional': 0, 'mixer': 0}
    sc = scenarios.load_scenario(tank)
    m = sc.mixer
    learner = scenarios.learner_from_params(len(sc.controllers), m)
    runner = OfflineRunner(sc.build_plant(), sc.build_controllers(), int(m['episode_length']), float(m['gamma']),
                           seed=int(m['seed']), dwell_ticks=int(m['dwell_ticks']))
    thetas = [learner.theta.tolist()]
    for _ in range(iterations):
        runner.iterate([learner])
        thetas.append(learner.theta.tolist())
    assert result['theta_history'] == thetas
    assert result['env_steps'] == runner.env_steps
