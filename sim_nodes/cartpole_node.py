"""Cartpole simulator node (`ros2 run improper_mixer cartpole_sim`): the shared SimNode with plant=cartpole.

Node name ``plant``; tau = 0.02 s of sim time per tick; command geometry_msgs/WrenchStamped
(force.x in N). See sim_nodes/sim_node.py for the protocol and parameters.
"""
from .sim_node import main as _main

__all__ = ['main']


def main(args=None) -> int:
    return _main(args, default_plant='cartpole')


if __name__ == '__main__':
    raise SystemExit(main())
