"""Base-controller nodes: one process per controller, the node named after the controller.

Each node subscribes ``state_topic`` (default ``plant/state``, relative: the scenario's namespace),
computes ``controller.act(state[None])`` with the same numpy object the offline batch uses (so the
action is bit-identical), and publishes it on ``~/command`` with header.stamp copied from the
state it answers.

* ``linear_feedback_controller`` (kind linear_feedback): parameters ``gain_mode`` (lqr |
  lqr_plus_delta | lqr_minus_delta | given), ``gain`` (double[4], for given), ``delta``
  (symmetric | asymmetric preset), ``delta_seed``, ``delta_scale``; command
  geometry_msgs/WrenchStamped (force.x).
* ``queue_controller`` (kind queue): parameters ``policy`` (always | lqf | max_weight |
  max_egress | fixed_set), ``queue`` (always), ``set`` (fixed_set, 1-based links), ``n_links``;
  command sensor_msgs/JointState (position = 0/1 service vector).

Run as ``ros2 run improper_mixer queue_controller --ros-args -r __node:=always_q1 -p policy:=always
-p queue:=1`` or with the scenario's parameters file (``--params-file config/<scenario>.yaml``).
"""
from __future__ import annotations

import numpy as np
from rclpy.node import Node
from sensor_msgs.msg import JointState

from improper_mixer import scenarios

from .node_common import (CONTROLLER_COMMAND_TYPES, STREAM_QOS, StateCodec, command_codec, declare_defaults,
                          parameters_dict, parse_joint_state, run_node)

__all__ = ['ControllerNode', 'linear_feedback_main', 'queue_controller_main', 'CONTROLLER_DEFAULTS']

CONTROLLER_DEFAULTS = {
    'linear_feedback': {'kind': 'linear_feedback', 'gain_mode': 'lqr', 'delta': 'symmetric',
                        'state_topic': 'plant/state'},
    'queue': {'kind': 'queue', 'policy': 'always', 'queue': 1, 'n_links': 4, 'state_topic': 'plant/state'},
}


class ControllerNode(Node):
    """A base controller behind the protocol: state in, stamped command out."""

    def __init__(self, node_name: str, *, kind: str, **kwargs):
        kwargs.setdefault('allow_undeclared_parameters', True)
        kwargs.setdefault('automatically_declare_parameters_from_overrides', True)
        super().__init__(node_name, **kwargs)
        declare_defaults(self, CONTROLLER_DEFAULTS[kind])
        params = parameters_dict(self)
        if params.get('kind', kind) != kind:
            raise ValueError(f"node {self.get_name()} runs kind {kind!r} but its parameter kind is {params['kind']!r}")
        params['kind'] = kind
        self.kind = kind
        self.controller = scenarios.build_controller(self.get_name(), params)
        # The cartpole state has 4 entries; a queue controller takes whatever number of queues the
        # plant publishes (sized on the first state, re-sized if it changes).
        self.state_dim = 4 if kind == 'linear_feedback' else int(params.get('n_links', 2))
        self._resize(self.state_dim)
        self.command_type = CONTROLLER_COMMAND_TYPES[kind]
        msg_class = command_codec(self.command_type, 1).msg_class
        self.malformed = 0
        self.answered = 0
        self.pub = self.create_publisher(msg_class, '~/command', STREAM_QOS)
        self.sub = self.create_subscription(JointState, str(params['state_topic']), self._on_state, STREAM_QOS,
                                            raw=True)
        self.get_logger().info(f'{kind} controller {self.get_name()} ({self.controller!r}), state from '
                               f'{self.sub.topic_name}, commands on {self.pub.topic_name}')

    def _resize(self, state_dim: int) -> None:
        self.state_dim = int(state_dim)
        self.codec = StateCodec.for_controller_kind(self.kind, self.state_dim)
        self._state = np.zeros((1, self.state_dim))
        self.cmd = None  # built from the first action (its size names the queues)

    def _on_state(self, buf) -> None:
        # serialized in, serialized out (node_common): the stamp's 8 bytes are copied as they came
        stamp, position, velocity, _ = parse_joint_state(buf)
        if self.kind == 'queue' and len(position) != self.state_dim and len(position) > 0:
            self._resize(len(position))
        if not self.codec.decode(position, velocity, self._state):
            self.malformed += 1
            self.get_logger().warning(f'ignoring a state of the wrong size ({self.malformed} so far)',
                                      throttle_duration_sec=5.0)
            return
        action = self.controller.act(self._state)
        cmd = self.cmd
        if cmd is None:
            cmd = self.cmd = command_codec(self.command_type, int(np.shape(action)[-1]))
        self.pub.publish(cmd.pack(stamp, action[0]))
        self.answered += 1


def linear_feedback_main(args=None) -> int:
    return run_node(lambda: ControllerNode('linear_feedback', kind='linear_feedback'), args)


def queue_controller_main(args=None) -> int:
    return run_node(lambda: ControllerNode('queue_controller', kind='queue'), args)


if __name__ == '__main__':
    raise SystemExit(queue_controller_main())
