"""The one helper behind every ``launch/<scenario>.launch.py`` (for a full ROS 2 install).

``ros2 launch improper_mixer queues-lqf.launch.py [estimator:=score] [learning_rate:=0.03]
[episodes:=4] [runs:=10] [rollouts:=10] [iterations:=20] [seed:=0] [result_path:=/tmp/r.json]
[params_file:=my.yaml] [namespace:=/lqf] [use_sim_time:=true] [record:=true] [bag:=/tmp/bag]``
starts the graph ``improper-mixer-run queues-lqf`` starts (the same graph plan,
:mod:`improper_mixer.graph_plan`): the simulator ``plant``, one process per base controller and the
``mixer``, each a launch_ros ``Node`` with the scenario's parameters file, its namespace and node
name, and ``use_sim_time`` for all but the plant; with ``record:=true`` also the ``recorder``,
started first, with the topics of the plan (:func:`improper_mixer.run.topic_table`), and the mixer
waits for it (``wait_for_observers: 1``) so that the bag misses no tick. Unlike the orchestrator it
does not stop the graph when the mixer is done (Ctrl-C does).

Arguments left empty keep the scenario's values; given ones go into a parameters dict per node,
which launch_ros files under the node's full name (``/<ns>/<node>``) and which therefore beats
the scenario file's ``/**/<node>`` sections. ``params_file`` replaces the scenario file the graph is
planned from (its ``mixer.controllers`` name the controller nodes).

:func:`launch_plan` is plain Python (no launch imports), so the tests check it here, where launch
is not installed; :func:`generate` only turns its rows into launch actions.
"""
from __future__ import annotations

import os

__all__ = ['ARGUMENTS', 'launch_plan', 'node_specs', 'generate']

#: The launch arguments: (name, default, description). '' keeps the scenario's value.
ARGUMENTS = (
    ('params_file', '', "the scenario file to plan the graph from ('' = config/<scenario>.yaml)"),
    ('namespace', '', "the graph's namespace ('' = /<scenario_with_underscores>)"),
    ('use_sim_time', 'true', "the controllers, the mixer and the recorder run on the plant's /clock"),
    ('estimator', '', 'estimator of the mixer: response-surface, paper, two-sided, score, natural, exp3, ucb1 or '
                      'projection-free'),
    ('learning_rate', '', 'step size eta of the mixer'),
    ('episodes', '', 'episodes per update (score estimator)'),
    ('runs', '', 'GradEst #runs'),
    ('rollouts', '', 'GradEst #rollouts per run'),
    ('iterations', '0', 'updates before the mixer stops (0: run until Ctrl-C)'),
    ('seed', '', "the run's seed (plant stream, selection and learner)"),
    ('result_path', '', 'JSON result the mixer writes at the end'),
    ('record', 'false', 'record the run to an MCAP bag (the recorder executable)'),
    ('bag', '', "the bag directory when recording ('' = the recorder's rosbag2_<time>)"),
)

# The mixer's arguments and their types (what the mixer declares them as).
_MIXER_TYPED = {'estimator': str, 'learning_rate': float, 'episodes': int, 'runs': int, 'rollouts': int,
                'iterations': int, 'result_path': str}
_TRUE, _FALSE = ('true', '1', 'yes', 'on'), ('false', '0', 'no', 'off')


def _config_path(scenario: str, config_dir=None) -> str:
    if config_dir is None:
        here = os.path.dirname(os.path.abspath(__file__))
        candidates = [os.path.join(here, '..', 'config')]
        try:
            from ament_index_python.packages import get_package_share_directory
            candidates.insert(0, os.path.join(get_package_share_directory('improper_mixer'), 'config'))
        except Exception:  # noqa: BLE001 - not installed: the source tree's config/
            pass
        for c in candidates:
            if os.path.exists(os.path.join(c, f'{scenario}.yaml')):
                config_dir = c
                break
        else:
            config_dir = candidates[-1]
    return os.path.normpath(os.path.join(config_dir, f'{scenario}.yaml'))


def _flag(name, text) -> bool:
    t = str(text).strip().lower()
    if t in _TRUE:
        return True
    if t in _FALSE:
        return False
    raise ValueError(f'launch argument {name} must be true or false, got {text!r}')


def _typed(name, text, kind):
    try:
        return kind(text)
    except ValueError:
        raise ValueError(f'launch argument {name} must be {"an integer" if kind is int else "a number"}, '
                         f'got {text!r}') from None


def launch_plan(scenario: str, arguments: dict | None = None, config_dir=None) -> list:
    """The nodes a launch file starts for these launch arguments (strings, as launch gives them).

    Returns ``[{name, executable, namespace, params_file, parameters, use_sim_time}]`` in start
    order (the recorder first when recording): ``parameters`` are the overrides of the graph plan
    (:func:`improper_mixer.graph_plan.plan_graph`: shared ``seed``, the mixer's settings) plus
    ``use_sim_time``, typed as the nodes declare them. A malformed argument is a ValueError naming it.
    """
    from improper_mixer import scenarios
    from improper_mixer.graph_plan import PlannedNode, namespace_of, plan_graph
    from improper_mixer.run import topic_table

    given = {name: default for name, default, _ in ARGUMENTS}
    unknown = sorted(set(arguments or {}) - set(given))
    if unknown:
        raise ValueError(f'unknown launch arguments {unknown}; arguments: {", ".join(given)}')
    given.update({k: str(v) for k, v in (arguments or {}).items()})
    path = given['params_file'] or _config_path(scenario, config_dir)
    sc = scenarios.load_scenario(path)
    namespace = given['namespace'] or namespace_of(sc.name)
    namespace = '/' + namespace.strip('/')
    shared = {}
    if given['seed']:
        shared['seed'] = _typed('seed', given['seed'], int)
    mixer = {k: _typed(k, given[k], kind) if kind is not str else given[k]
             for k, kind in _MIXER_TYPED.items() if given[k] != ''}
    record = _flag('record', given['record'])
    sim_time = _flag('use_sim_time', given['use_sim_time'])
    if record:
        mixer['wait_for_observers'] = 1  # learning starts once the recorder hears the mixer
    plan = plan_graph(sc, namespace=namespace, shared=shared, node_params={'mixer': mixer})
    nodes = list(plan)
    if record:
        rows = topic_table(sc, plan.namespace)
        recorder = {**shared, 'topics': [t for t, _ in rows], 'types': [ty for _, ty in rows]}
        if given['bag']:
            recorder['bag'] = given['bag']
        nodes.insert(0, PlannedNode('recorder', 'recorder', 'recorder', recorder))
    out = []
    for n in nodes:
        params = dict(n.params)
        use_sim_time = n.use_sim_time and sim_time
        if n.role != 'plant':
            params['use_sim_time'] = use_sim_time
        out.append({'name': n.name, 'executable': n.executable, 'namespace': namespace.lstrip('/'),
                    'params_file': str(sc.path), 'parameters': params, 'use_sim_time': use_sim_time})
    return out


def node_specs(scenario: str, config_dir=None) -> list:
    """[{name, executable, namespace, params_file, use_sim_time}] in start order: the scenario's
    graph plan (:func:`improper_mixer.graph_plan.plan_graph`), as improper-mixer-run starts it."""
    return [{k: row[k] for k in ('name', 'executable', 'namespace', 'params_file', 'use_sim_time')}
            for row in launch_plan(scenario, config_dir=config_dir)]


def generate(scenario: str):
    """The LaunchDescription of a scenario's graph (launch arguments: :data:`ARGUMENTS`)."""
    from launch import LaunchDescription
    from launch.actions import DeclareLaunchArgument, OpaqueFunction
    from launch.substitutions import LaunchConfiguration
    from launch_ros.actions import Node

    def nodes(context):
        arguments = {name: LaunchConfiguration(name).perform(context) for name, _, _ in ARGUMENTS}
        actions = []
        for row in launch_plan(scenario, arguments):
            # a dict goes under /<ns>/<name> in the parameters file launch_ros writes: it beats the
            # scenario file's /**/<name> sections (typed values: launch_ros would re-parse strings)
            parameters = [row['params_file']] + ([row['parameters']] if row['parameters'] else [])
            actions.append(Node(package='improper_mixer', executable=row['executable'], name=row['name'],
                                namespace=row['namespace'], parameters=parameters,
                                output='screen', emulate_tty=True))
        return actions

    args = [DeclareLaunchArgument(name, default_value=default, description=text) for name, default, text in ARGUMENTS]
    return LaunchDescription(args + [OpaqueFunction(function=nodes)])
