"""One fleet group in one process: ``fleet_group SCENARIO_FILE --ros-args ...``.

The plant, the base controllers and the mixer of one group (:func:`improper_mixer.graph_plan.plan_fleet`
with ``one_process``, ``improper-mixer-run SCENARIO --plants N --layout single``) on one executor:
no process boundary inside the group, so a group's tick costs one Python interpreter instead of
four. Every node takes its parameters from the ``--params-file`` sections of its full name, as
when it runs alone; the process's ``-r __ns:=`` puts them all in the group's namespace. The process
ends when its mixer does, with the mixer's exit code.
"""
from __future__ import annotations

import sys
import time

from rclpy.exceptions import ParameterException

from . import scenarios
from .graph_plan import plan_graph
from .ros_util import check_params_files, fail, init_or_fail, release_nodes, spin

__all__ = ['main']


def main(args=None):
    argv = list(sys.argv if args is None else args)
    ros_at = argv.index('--ros-args') if '--ros-args' in argv else len(argv)
    positional = argv[1:ros_at]
    if len(positional) != 1:
        fail('fleet_group', f'usage: fleet_group SCENARIO_FILE --ros-args ...; got {positional}')
    try:
        check_params_files(argv)
        sc = scenarios.load_scenario(positional[0])
        specs = plan_graph(sc).nodes
    except ValueError as exc:
        fail('fleet_group', str(exc))
    init_or_fail('fleet_group', argv)
    from .mixer_node import MixerNode
    from .run import build_node
    nodes = []
    try:
        for spec in specs:
            nodes.append(build_node(sc, spec, argv=argv))
    except (ValueError, ParameterException) as exc:
        for n in nodes:
            n.destroy_node()
        fail('fleet_group', f'{spec.name}: {exc}')
    mixer = next(n for n in nodes if isinstance(n, MixerNode))
    t0 = time.monotonic()
    try:
        spin(nodes, mixer.executor_kind, until=mixer.done)
    finally:
        mixer.end_run()
        mixer.get_logger().info(f'group process stopped after {time.monotonic() - t0:.1f} s, '
                                f'{mixer.mixer.ticks} ticks')
        release_nodes(nodes)
    sys.exit(mixer.exit_code)


if __name__ == '__main__':
    main()
