"""Queueing simulator node (`ros2 run improper_mixer queue_sim`): two queues or the path graph.

The shared SimNode with plant=two_queues by default (``-p plant:=path_graph`` for the
interference network); 0.01 s of sim time per slot; command sensor_msgs/JointState
(position = the 0/1 service vector). See sim_nodes/sim_node.py for the protocol and parameters.
"""
from .sim_node import main as _main

__all__ = ['main']


def main(args=None) -> int:
    return _main(args, default_plant='two_queues')


if __name__ == '__main__':
    raise SystemExit(main())
