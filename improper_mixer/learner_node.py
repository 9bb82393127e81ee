"""The fleet's learner node: one ask/tell learner for many plant groups.

``ros2 run improper_mixer learner --ros-args -r __ns:=/queues_equal -p controllers:=[always_q1,always_q2] ...``

The node is a thin adapter of :class:`improper_mixer.fleet.FleetLearner` (see that module for the
protocol and why the theta sequence does not depend on the number of groups). Its parameters are
the learner's rows of :data:`improper_mixer.config.MIXER_PARAMETERS` (:data:`~improper_mixer.config.LEARNER_KEYS`,
with the same names, defaults and checks as the mixer's) plus
:data:`~improper_mixer.config.FLEET_LEARNER_PARAMETERS` (``group_timeout``, ``wait_for_groups``,
``wait_for_observers``).

Topics (std_msgs/String JSON unless said otherwise; names under the node, ``/<ns>/learner/...``):

* publishes ``~/theta`` (latched; after every update and once a second: the groups' heartbeat),
  ``~/plans`` (one per plan handed out, addressed to a group's mixer by its full name),
  ``~/probabilities`` (std_msgs/Float64MultiArray, latched, as the mixer's) and ``~/progress``
  (sensor_msgs/JointState ``[iteration, episode, mean_return, ticks]``, latched), ``/diagnostics``;
* subscribes ``~/group_status`` and ``~/results``.

Checkpoint (``checkpoint_path``, the mixer's format) after every update; ``resume: true`` replays the
interrupted iteration in full (plans of the old session are void: their results are ignored).
Once the ``iterations`` are made it says so on ``~/theta`` (``finished``), writes ``result_path``
and exits 0 once every group has left or gone quiet (:data:`QUIET_S`; at most :data:`LINGER_S`).
"""
from __future__ import annotations

import json
import os
import sys
import time

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import ParameterException
from rclpy.node import Node
from rclpy.task import Future
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, String

from .config import FLEET_LEARNER_PARAMETERS, LEARNER_KEYS, MIXER_PARAMETERS, MixerConfig, fleet_learner_settings
from .files import atomic_write_json
from .fleet import THETA_PERIOD_S, FleetLearner, plan_message, read_result, read_status, theta_message
from .mixer import learner_checkpoint, learner_report, restore_learner
from .mixer_parameters import declare_specs
from .ros_util import (HISTORY_QOS, LATCHED_QOS, STREAM_QOS, ThrottledLog, check_known_parameters,
                       fail, init_or_fail, probabilities_message, progress_message,
                       release_nodes, spin, with_cli_overrides)

__all__ = ['LearnerNode', 'main']

#: After finishing, exit once every group has left (they stop when they hear it has finished, and
#: say so) or none has said anything for QUIET_S (a busy group sends its status every second), or
#: after LINGER_S.
QUIET_S = 2.5
LINGER_S = 30.0
OK, WARN, ERROR = 0, 1, 2


class LearnerNode(Node):
    """Parameters, topics and timers of the fleet learner; the logic is :attr:`fleet`."""

    def __init__(self, argv=None, **kwargs):
        argv = list(sys.argv if argv is None else argv)
        kwargs = with_cli_overrides(kwargs, argv, 'learner')
        super().__init__('learner', **kwargs)
        try:
            self._configure(argv)
        except BaseException:
            self.destroy_node()
            raise

    def _configure(self, argv):
        own = [spec for spec in MIXER_PARAMETERS if spec.name in LEARNER_KEYS] + list(FLEET_LEARNER_PARAMETERS)
        values = declare_specs(self, own, read_only=True)
        self.group_timeout, wait_for_groups, self.wait_for_observers = fleet_learner_settings(values)
        check_known_parameters(self, argv, allow_shared=True)
        self.cfg = cfg = MixerConfig.from_params(values)
        self.names = list(cfg.controllers)
        learner = cfg.learner.build(len(self.names))
        self.episodes = self.ticks = 0
        if cfg.resume and os.path.exists(cfg.checkpoint_path):
            try:
                with open(cfg.checkpoint_path) as f:
                    self.episodes, self.ticks = restore_learner(learner, json.load(f), self.names)
            except (OSError, ValueError) as exc:
                raise ValueError(f'cannot resume from checkpoint {cfg.checkpoint_path}: {exc}') from None
            self.get_logger().info(f'resumed from {cfg.checkpoint_path} at update {learner.iteration}')
        session = int.from_bytes(os.urandom(6), 'big')
        self.fleet = FleetLearner(learner, session, cfg.iterations, self.group_timeout, wait_for_groups)
        self.settings = {'controllers': self.names, 'episode_length': cfg.episode_length, 'gamma': cfg.learner.gamma,
                         'seed': cfg.learner.seed, 'dwell_ticks': cfg.dwell_ticks, 'estimator': cfg.learner.estimator}
        self.exit_code = 0
        self.done = Future()
        self._finished_at = None
        self._log = ThrottledLog(self.get_logger())
        self._groups_seen = set()
        self._last_group_message = time.monotonic()

        self.pub_theta = self.create_publisher(String, '~/theta', LATCHED_QOS)
        self.pub_plans = self.create_publisher(String, '~/plans', HISTORY_QOS)   # a late recorder too
        self.pub_probs = self.create_publisher(Float64MultiArray, '~/probabilities', LATCHED_QOS)
        self.pub_progress = self.create_publisher(JointState, '~/progress', LATCHED_QOS)
        self.pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.create_subscription(String, '~/group_status', self._on_status, STREAM_QOS)
        self.create_subscription(String, '~/results', self._on_result, STREAM_QOS)
        self.create_timer(THETA_PERIOD_S, self._on_timer, clock=Clock(clock_type=ClockType.STEADY_TIME))
        self._publish_theta()
        self._publish_probabilities()
        self.get_logger().info(
            f'fleet learner for {len(self.names)} controllers {self.names}: {cfg.learner.estimator} estimator, '
            f'{self.fleet.learner.episodes_per_update} episodes per update, '
            f'iterations={cfg.iterations or "unbounded"}, session {session:x}; waiting for groups on '
            f'{self.pub_plans.topic_name}')
        if self.fleet.finished:
            self._finish()

    # -- messages in ------------------------------------------------------------------------------
    def _on_status(self, msg):
        self._last_group_message = time.monotonic()
        try:
            d = read_status(msg.data)
        except ValueError as exc:
            self._log('warn', f'ignoring a malformed group status: {exc}', 5.0, 'bad status')
            return
        if self.pub_plans.get_subscription_count() < 1 + self.wait_for_observers:
            return  # a recorder must hear the plans too; the group asks again within a second
        if d['group'] not in self._groups_seen:
            self._groups_seen.add(d['group'])
            self._log('info', f'group {d["group"]} joined ({len(self._groups_seen)} so far)')
        if d.get('leaving'):
            self._groups_seen.discard(d['group'])
            if self._finished_at is None:
                self._log('info', f'group {d["group"]} left' + (
                    f': its plan {self.fleet.holding[d["group"]]} goes to another group'
                    if d['group'] in self.fleet.holding else ''))
        self._send(self.fleet.on_status(d['group'], d['idle'], d.get('done'), time.monotonic_ns(),
                                        bool(d.get('paused', False)), bool(d.get('leaving', False))))
        if self._finished_at is not None and not self.fleet.live_groups() and not self.done.done():
            self.done.set_result(True)  # the last group has left

    def _on_result(self, msg):
        self._last_group_message = time.monotonic()
        if self.done.done():
            return
        try:
            res = read_result(msg.data, len(self.names), self.cfg.episode_length)
        except ValueError as exc:
            self._log('warn', f'ignoring a malformed episode result: {exc}', 5.0, 'bad result')
            return
        try:
            accepted, record, plans, why = self.fleet.on_result(res, time.monotonic_ns())
        except ValueError as exc:  # a refused (non-finite) update: theta kept
            self._log('error', f'the learner refused the update ({exc}); theta kept; stopping')
            self.exit_code = 3
            self._write_result()
            self.done.set_result(False)
            return
        if not accepted:
            self._log('info', f'ignored the result of {res.group} for plan {res.ident[1:]}: {why}', 1.0, 'ignored')
        else:
            self.episodes += 1
            self.ticks += res.ticks
        if record is not None:
            self._updated(record)
        self._send(plans)

    def _updated(self, record):
        cfg = self.cfg
        if cfg.checkpoint_path:  # first: a logged update is a saved one
            atomic_write_json(cfg.checkpoint_path,
                              learner_checkpoint(self.fleet.learner, self.names, self.episodes, self.ticks))
        probs = self.fleet.learner.probabilities
        self._log('info', f'update {record.iteration}: probabilities {[round(float(p), 3) for p in probs]} '
                          f'mean return {record.mean_return:.3f} ({len(self.fleet.live_groups())} groups)')
        self._publish_theta()
        self._publish_probabilities()
        self.pub_progress.publish(progress_message(self.get_clock().now().to_msg(), record.iteration, self.episodes,
                                                   record.mean_return, self.ticks))
        if self.fleet.finished:
            self._finish()

    # -- messages out -----------------------------------------------------------------------------
    def _send(self, plans):
        for plan in plans:
            self.pub_plans.publish(String(data=plan_message(plan)))

    def _publish_theta(self):
        self.pub_theta.publish(String(data=theta_message(self.fleet.session, self.fleet.learner, self.settings,
                                                         self.fleet.finished)))

    def _publish_probabilities(self):
        self.pub_probs.publish(probabilities_message(self.names, self.fleet.learner.probabilities))

    def _on_timer(self):
        now = time.monotonic_ns()
        for group, index, why in self.fleet.on_timer(now):
            if why == 'silent':
                self._groups_seen.discard(group)
                self._log('warn', f'group {group} sent nothing for {self.group_timeout} s'
                                  + (f': its plan {index} goes to another group' if index is not None else ''))
            else:
                self._log('warn', f'group {group} has been paused (locked or stalled) for {self.group_timeout} s: '
                                  f'its plan {index} goes to another group')
        self._send(self.fleet.assign_idle())
        self._publish_theta()
        self._publish_diagnostics()
        if self._finished_at is not None and not self.done.done():
            # the groups stop when they hear it has finished; a recorder may listen on: not counted
            quiet = time.monotonic() - self._last_group_message > QUIET_S
            if quiet or not self.fleet.live_groups() or time.monotonic() - self._finished_at > LINGER_S:
                self.done.set_result(True)

    def _finish(self):
        if self._finished_at is None:
            self._finished_at = time.monotonic()
            self._write_result()
            self._publish_theta()
            self._log('info', f'finished {self.fleet.learner.iteration} updates: probabilities '
                              f'{[round(float(p), 4) for p in self.fleet.learner.probabilities]}')

    def _publish_diagnostics(self):
        arr = DiagnosticArray()
        arr.header.stamp = self.get_clock().now().to_msg()
        counts = self.fleet.counts()
        level = OK if counts['groups'] else WARN
        message = ('finished' if self._finished_at is not None else
                   f"{counts['groups']} groups, {counts['in']}/{counts['plans']} episodes of update "
                   f'{self.fleet.learner.iteration + 1} in' if counts['groups'] else 'no group is live')
        values = [KeyValue(key=k, value=str(v)) for k, v in counts.items()]
        values += [KeyValue(key='iteration', value=str(self.fleet.learner.iteration)),
                   KeyValue(key='theta', value=json.dumps([round(float(x), 6) for x in self.fleet.learner.theta])),
                   KeyValue(key='live_groups', value=','.join(self.fleet.live_groups()))]
        arr.status = [DiagnosticStatus(level=bytes([level]), name='fleet learner', message=message,
                                       hardware_id=self.get_fully_qualified_name(), values=values)]
        self.pub_diag.publish(arr)

    def result(self) -> dict:
        return {
            'controllers': self.names, **learner_report(self.fleet.learner),
            'episodes': self.episodes, 'ticks': self.ticks,
            'seed': self.cfg.learner.seed, 'estimator': self.cfg.learner.estimator,
            'fleet': {**self.fleet.counts(), 'groups_seen': sorted(self._groups_seen)},
            'exit_code': self.exit_code,
        }

    def _write_result(self):
        if self.cfg.result_path:
            atomic_write_json(self.cfg.result_path, self.result())


def main(args=None):
    init_or_fail('learner', sys.argv if args is None else args)
    try:
        node = LearnerNode(argv=sys.argv if args is None else args)
    except (ValueError, ParameterException) as exc:
        fail('learner', str(exc))
    t0 = time.monotonic()
    try:
        spin([node], 'events', until=node.done)
    finally:
        if node._finished_at is None and node.exit_code == 0:
            node._write_result()  # interrupted: keep what was learned
        node.get_logger().info(f'learner stopped after {time.monotonic() - t0:.1f} s, '
                               f'{node.fleet.learner.iteration} updates, {node.episodes} episodes')
        release_nodes([node])   # the final theta reaches a slow recorder
    sys.exit(node.exit_code)


if __name__ == '__main__':
    main()
