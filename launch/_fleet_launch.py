"""The helper behind ``launch/fleet.launch.py`` (for a full ROS 2 install): one learner, N plant groups.

``ros2 launch improper_mixer fleet.launch.py scenario:=queues-equal plants:=4 [estimator:=score]
[learning_rate:=0.003] [episodes:=16] [runs:=10] [rollouts:=10] [episode_length:=30] [iterations:=20]
[seed:=0] [result_path:=/tmp/r.json] [group_results:=/tmp/groups/{group}.json]
[checkpoint_path:=/tmp/ck.json] [resume:=true] [group_timeout:=5.0] [params_file:=my.yaml]
[namespace:=/fleet]``
starts the graph ``improper-mixer-run SCENARIO --plants N`` starts (the same graph plan,
:func:`improper_mixer.graph_plan.plan_fleet`): the ``learner`` node in ``/<ns>`` and, for each group
i, the simulator ``plant``, one process per base controller and the group's ``mixer`` in
``/<ns>/group_<i>``, each group's ``/clock`` remapped to ``/<ns>/group_<i>/clock`` (every group runs
on its own plant's sim time). Each node is a launch_ros ``Node`` with the scenario's parameters file,
its namespace, node name, remappings and a parameters dict of the plan's overrides, which launch_ros
files under the node's full name (``/<ns>/group_<i>/<node>``) and which therefore beats the scenario
file's ``/**/<node>`` sections (as the orchestrator's overrides file does).

To put groups on other machines, launch this file on each with the same ``ROS_DOMAIN_ID`` and
discovery settings; the groups find the learner by its name ``/<ns>/learner`` (see the README,
"Many plants at once"). Unlike the orchestrator, the launch does not stop the graph when the learner
is done (Ctrl-C does); the groups then keep mixing with the last theta.

Arguments left empty keep the scenario's values. :func:`launch_plan` is plain Python (no launch
imports), so the tests check it where launch is not installed; :func:`generate` only turns its rows
into launch actions.
"""
from __future__ import annotations

import importlib.util
import os

__all__ = ['ARGUMENTS', 'launch_plan', 'generate']

_here = os.path.dirname(os.path.abspath(__file__))
_spec = importlib.util.spec_from_file_location('_scenario_launch', os.path.join(_here, '_scenario_launch.py'))
_scenario_launch = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_scenario_launch)

#: The launch arguments: (name, default, description). '' keeps the scenario's value.
ARGUMENTS = (
    ('scenario', 'queues-equal', 'the scenario (config/<scenario>.yaml) every group plays'),
    ('plants', '2', 'N plant groups (plant, controllers, mixer each), learning one mixture through one learner'),
    ('params_file', '', "the scenario file to plan the graph from ('' = config/<scenario>.yaml)"),
    ('namespace', '', "the fleet's namespace ('' = /<scenario_with_underscores>); group i is in <ns>/group_<i>"),
    ('estimator', '', 'gradient estimator of the learner: paper, two-sided or score'),
    ('learning_rate', '', 'step size eta of the learner'),
    ('episodes', '', 'episodes per update (score estimator)'),
    ('runs', '', 'GradEst #runs'),
    ('rollouts', '', 'GradEst #rollouts per run'),
    ('episode_length', '', 'ticks per episode (every plant, mixer and the learner)'),
    ('iterations', '0', 'updates before the learner stops (0: run until Ctrl-C)'),
    ('seed', '', "the run's seed (every node: plant streams, selection and learner)"),
    ('result_path', '', "JSON result the learner writes at the end ('' = none)"),
    ('group_results', '', "each group mixer's JSON result, a path with {group} ('' = none)"),
    ('checkpoint_path', '', "the learner's checkpoint after every update ('' = none)"),
    ('resume', 'false', 'the learner resumes from checkpoint_path'),
    ('group_timeout', '', "s without a group's status after which its plan goes to another group"),
)

# The learner's (and the group mixers') arguments and their types, as the nodes declare them.
_LEARNER_TYPED = {'estimator': str, 'learning_rate': float, 'episodes': int, 'runs': int, 'rollouts': int,
                  'iterations': int, 'result_path': str, 'checkpoint_path': str}


def launch_plan(arguments: dict | None = None, config_dir=None) -> list:
    """The nodes the fleet launch file starts for these launch arguments (strings, as launch gives them).

    Returns ``[{key, name, executable, namespace, params_file, parameters, remappings, use_sim_time}]``
    in start order (the learner, then group 0's plant, controllers and mixer, group 1's, ...): the
    rows of :meth:`improper_mixer.graph_plan.GraphPlan.launch_nodes` of
    :func:`improper_mixer.graph_plan.plan_fleet` with the given settings, typed as the nodes declare
    them. A malformed argument is a ValueError naming it.
    """
    from improper_mixer import scenarios
    from improper_mixer.graph_plan import namespace_of, plan_fleet

    given = {name: default for name, default, _ in ARGUMENTS}
    unknown = sorted(set(arguments or {}) - set(given))
    if unknown:
        raise ValueError(f'unknown launch arguments {unknown}; arguments: {", ".join(given)}')
    given.update({k: str(v) for k, v in (arguments or {}).items()})
    typed = _scenario_launch._typed
    plants = typed('plants', given['plants'], int)
    if plants < 1:
        raise ValueError(f'launch argument plants must be a positive integer, got {given["plants"]!r}')
    if given['group_results'] and '{group}' not in given['group_results']:
        raise ValueError(f'launch argument group_results must hold {{group}} (one file per group), '
                         f'got {given["group_results"]!r}')
    path = given['params_file'] or _scenario_launch._config_path(given['scenario'], config_dir)
    sc = scenarios.load_scenario(path)
    namespace = '/' + (given['namespace'] or namespace_of(sc.name)).strip('/')
    shared = {}
    for key in ('seed', 'episode_length'):
        if given[key]:
            shared[key] = typed(key, given[key], int)
    learner = {k: typed(k, given[k], kind) if kind is not str else given[k]
               for k, kind in _LEARNER_TYPED.items() if given[k] != ''}
    learner['resume'] = _scenario_launch._flag('resume', given['resume'])
    sets = {}
    if given['group_timeout']:
        timeout = typed('group_timeout', given['group_timeout'], float)
        if not timeout > 0:
            raise ValueError(f'launch argument group_timeout must be > 0, got {given["group_timeout"]!r}')
        sets['learner'] = {'group_timeout': timeout}
    plan = plan_fleet(sc, plants, namespace=namespace, shared=shared, node_params={'mixer': learner}, sets=sets,
                      group_results=given['group_results'] or None)
    rows = plan.launch_nodes()
    for row, node in zip(rows, plan.nodes):
        row['key'] = node.key
        # what the node is started with: the learner keeps wall time (no /clock is its own)
        row['use_sim_time'] = bool(row['parameters'].get('use_sim_time', False))
    return rows


def generate():
    """The LaunchDescription of a fleet (launch arguments: :data:`ARGUMENTS`)."""
    from launch import LaunchDescription
    from launch.actions import DeclareLaunchArgument, OpaqueFunction
    from launch.substitutions import LaunchConfiguration
    from launch_ros.actions import Node

    def nodes(context):
        arguments = {name: LaunchConfiguration(name).perform(context) for name, _, _ in ARGUMENTS}
        actions = []
        for row in launch_plan(arguments):
            # the dict goes under /<ns>/<name> in the parameters file launch_ros writes: it beats the
            # scenario file's /**/<name> sections (typed values: launch_ros would re-parse strings)
            parameters = [row['params_file']] + ([row['parameters']] if row['parameters'] else [])
            actions.append(Node(package='improper_mixer', executable=row['executable'], name=row['name'],
                                namespace=row['namespace'], parameters=parameters,
                                remappings=[tuple(r) for r in row['remappings']],
                                output='screen', emulate_tty=True))
        return actions

    args = [DeclareLaunchArgument(name, default_value=default, description=text) for name, default, text in ARGUMENTS]
    return LaunchDescription(args + [OpaqueFunction(function=nodes)])
