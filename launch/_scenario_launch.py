"""The one helper behind every ``launch/<scenario>.launch.py`` (for a full ROS 2 install).

``ros2 launch improper_mixer queues-lqf.launch.py [iterations:=20] [seed:=0] [result_path:=...]``
starts the same graph as ``improper-mixer-run queues-lqf --no-bag`` (the same graph plan,
:mod:`improper_mixer.graph_plan`): the simulator ``plant``, one process per base controller and
the ``mixer``, each a launch_ros ``Node`` with the scenario's parameters file, namespace
``/<scenario_with_underscores>`` and node name, and ``use_sim_time: true`` for all but the plant. Unlike the orchestrator it neither records a bag
nor stops the graph when the mixer is done (Ctrl-C does).

:func:`node_specs` is plain Python (no launch imports) so tests can check it here, where launch
is not installed.
"""
from __future__ import annotations

import os

__all__ = ['node_specs', 'generate']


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


def node_specs(scenario: str, config_dir=None) -> list:
    """[{name, executable, namespace, params_file, use_sim_time}] in start order: the scenario's
    graph plan (:func:`improper_mixer.graph_plan.plan_graph`), as improper-mixer-run starts it."""
    from improper_mixer import scenarios
    from improper_mixer.graph_plan import plan_graph
    return plan_graph(scenarios.load_scenario(_config_path(scenario, config_dir))).launch_nodes()


def generate(scenario: str):
    """The LaunchDescription of a scenario's graph."""
    from launch import LaunchDescription
    from launch.actions import DeclareLaunchArgument
    from launch.substitutions import LaunchConfiguration
    from launch_ros.actions import Node

    args = [DeclareLaunchArgument('iterations', default_value='0',
                                  description='updates before the mixer stops (0: run until Ctrl-C)'),
            DeclareLaunchArgument('seed', default_value='0', description="the run's seed (plant and mixer)"),
            DeclareLaunchArgument('result_path', default_value='', description='JSON result of the mixer')]
    nodes = []
    for spec in node_specs(scenario):
        # a dict for a node with a full name goes under /<ns>/<name>: it beats /**/<name> of the file
        overrides = {'use_sim_time': spec['use_sim_time'], 'seed': LaunchConfiguration('seed')}
        if spec['name'] == 'mixer':
            overrides.update(iterations=LaunchConfiguration('iterations'),
                             result_path=LaunchConfiguration('result_path'))
        nodes.append(Node(package='improper_mixer', executable=spec['executable'], name=spec['name'],
                          namespace=spec['namespace'], parameters=[spec['params_file'], overrides],
                          output='screen', emulate_tty=True))
    return LaunchDescription(args + nodes)
