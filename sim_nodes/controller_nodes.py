"""Base-controller nodes: one process per controller, the node named after the controller.

The kinds and how each builds its controller are the plants' registry entries
(:class:`improper_mixer.plants.ControllerKind`); this node is the same for all of them. Each node
subscribes ``state_topic`` (default ``plant/state``, relative: the scenario's namespace),
computes ``controller.act(state[None])`` with the same numpy object the offline batch uses (so the
action is bit-identical), and publishes it on ``command_topic`` (default ``~/command``: the
``<controller>/command`` the mixer's inputs default to) with header.stamp copied from the state
it answers.

Every parameter is declared with a description (the kind's registry entry: ``defaults`` and
``parameters``) and is read-only while the node runs (a changed controller would make the learned
weights meaningless); a key set for this node that it does not declare is refused with the
closest name (keys of the scenario's shared ``/**`` section are not); a ``-p`` beats the
parameters files.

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

from improper_mixer import plants
from improper_mixer.ros_util import check_node_parameters, with_cli_overrides

from .node_common import (STREAM_QOS, ParameterEntry, StateCodec, command_codec, declare_entries, entries_from_spec,
                          parse_joint_state, run_node)

__all__ = ['ControllerNode', 'linear_feedback_main', 'queue_controller_main', 'main']


class ControllerNode(Node):
    """A base controller behind the protocol: state in, stamped command out."""

    def __init__(self, node_name: str, *, kind: str | None = None, argv=None, **kwargs):
        """``kind``: the controller kind (None: the node's parameter ``kind``, the generic
        executable); ``argv``: the process's arguments (their ``-p`` values beat every parameters
        file; unknown keys for this node are refused)."""
        argv = list(argv or [])
        kwargs = with_cli_overrides(kwargs, argv, node_name)
        super().__init__(node_name, **kwargs)
        try:
            self._configure(kind, argv)
        except BaseException:
            self.destroy_node()  # a node that cannot run lets go of DDS now (ros_util.fail)
            raise

    def _configure(self, kind, argv):
        generic = [ParameterEntry('kind', kind or '', 'the registered controller kind (improper_mixer.plants)'),
                   ParameterEntry('plant_module', '', "module that registers the kind, imported first; '' = none")]
        params = declare_entries(self, generic)
        if kind is None:  # the generic executable: the kind is the node's parameter
            if not params.get('kind'):
                raise ValueError(f'node {self.get_name()} needs the parameter kind (a registered controller kind)')
            kind = str(params['kind'])
        elif params['kind'] != kind:
            raise ValueError(f"node {self.get_name()} runs kind {kind!r} but its parameter kind is {params['kind']!r}")
        self.spec = plants.controller_kind(kind, params.get('plant_module') or None)
        topics = [ParameterEntry('state_topic', 'plant/state', "the plant's state (relative: the namespace's)"),
                  ParameterEntry('command_topic', '~/command', "where this controller's commands go (default "
                                 '<node name>/command, what the mixer reads for a controller of this name)')]
        own = entries_from_spec({k: v for k, v in self.spec.defaults.items() if k not in ('kind', 'state_topic')},
                                self.spec.parameters, f'controller kind {kind}')
        params.update(declare_entries(self, topics))
        params.update(declare_entries(self, own))
        check_node_parameters(self, argv)
        self.kind = kind
        self.controller = self.spec.build(self.get_name(), params)
        # The state size the kind expects; a resizable kind (the queues) takes whatever number of
        # entries the plant publishes (sized on the first state, re-sized if it changes).
        self.state_dim = int(self.spec.state_dim(params))
        self._resize(self.state_dim)
        self.command_type = self.spec.command_type
        msg_class = command_codec(self.command_type, 1).msg_class
        self.malformed = 0
        self.answered = 0
        self.pub = self.create_publisher(msg_class, str(params['command_topic']), STREAM_QOS)
        self.sub = self.create_subscription(JointState, str(params['state_topic']), self._on_state, STREAM_QOS,
                                            raw=True)
        self.get_logger().info(f'{kind} controller {self.get_name()} ({self.controller!r}), state from '
                               f'{self.sub.topic_name}, commands on {self.pub.topic_name}')

    def _resize(self, state_dim: int) -> None:
        self.state_dim = int(state_dim)
        self.codec = StateCodec.for_controller(self.spec, self.state_dim)
        self._state = np.zeros((1, self.state_dim))
        self.cmd = None  # built from the first action (its size names the queues)

    def _on_state(self, buf) -> None:
        # serialized in, serialized out (node_common): the stamp's 8 bytes are copied as they came
        stamp, position, velocity, _ = parse_joint_state(buf)
        if self.spec.resizable and len(position) != self.state_dim and len(position) > 0:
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
    return run_node(lambda argv: ControllerNode('linear_feedback', kind='linear_feedback', argv=argv), args,
                    'linear_feedback')


def queue_controller_main(args=None) -> int:
    return run_node(lambda argv: ControllerNode('queue_controller', kind='queue', argv=argv), args, 'queue_controller')


def main(args=None) -> int:
    """``ros2 run improper_mixer controller``: any registered kind, named by the parameter ``kind``."""
    return run_node(lambda argv: ControllerNode('controller', argv=argv), args, 'controller')


if __name__ == '__main__':
    raise SystemExit(main())
