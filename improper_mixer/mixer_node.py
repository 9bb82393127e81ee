"""The mixer node: the ROS 2 adapter of :class:`improper_mixer.mixer.Mixer`.

``ros2 run improper_mixer mixer --ros-args --params-file config/queues-lqf.yaml``

It declares the parameters (:data:`improper_mixer.config.MIXER_PARAMETERS`, each with its
description), turns messages into the mixer's events and executes its effects. Every protocol
decision (which controller, when to forward, mask, reset, lock, stall, give up) is the pure
:class:`~improper_mixer.mixer.Mixer`'s; see its module docstring for the protocol and the faults.

Messages are handled serialized: every input is subscribed with ``raw=True`` and a command is
forwarded as the very bytes its controller sent. For the demo plants' command types the stamp and
every float are read straight from the bytes (:data:`improper_mixer.cdr.NUMBER_READERS`); any other
``command_type`` is deserialised to validate it. Deserialising and serialising every message was
most of the mixer's time per tick.

The node waits for the graph before it starts: every input has a publisher (of ``command_type``:
another type is a wiring error, exit code 2), the reset service is up (and the plant's keyed
``plant/reset_episode``, given up to 2 s more: a plant without one is reset by ``plant/reset``)
and, in lockstep, the state topic and the output are matched and so is every publisher the graph
lists on each input, on two polls 0.2 s apart.

A fleet group (``fleet_learner`` set) plays the plans of a learner node instead of its own
learner's (:mod:`improper_mixer.fleet_link`).
"""
from __future__ import annotations

import json
import math
import os
import sys
import time
from functools import partial

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.srv import SetParameters
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import ParameterException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.serialization import deserialize_message
from rclpy.task import Future
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, Float64MultiArray, String
from std_srvs.srv import SetBool, Trigger

from .cdr import NUMBER_READERS, STAMP, JointStatePacker, parse_joint_state, parse_wrench_force_x, stamp_reader
from .config import MixerConfig
from .fleet_link import FleetLink
from .files import atomic_write_json
from .mixer import WATCHDOG_S, Mixer, Phase, command_values
from .mixer_parameters import MixerParameters
from .ros_types import message_class, type_name
from .ros_util import (LATCHED_QOS, STREAM_QOS, ThrottledLog, check_known_parameters, fail,
                       init_or_fail, probabilities_message, progress_message, release_nodes, set_stamp, spin,
                       stamp_ns, subscribe_with_info, with_cli_overrides)

# The action row a command carries, by plant/admissible's ``encoding``, read from the bytes.
ACTION_ROWS = {'position': lambda buf: parse_joint_state(buf)[1],
               'wrench.force.x': lambda buf: [parse_wrench_force_x(buf)[1]]}
_GRAPH_POLL_S = 0.2     # the graph is ready when two polls this far apart find it ready
_WAITING_LOG_S = 5.0
# A fresh participant discovers only live ones (a killed process announces nothing), so another
# writer on the output seen this soon after the start is a second live mixer, and this is the new one.
_NEWCOMER_S = 8.0
# How long, once the plain reset service is found, the mixer waits for the plant's keyed reset.
_KEYED_RESET_WAIT_S = 2.0


class MixerNode(MixerParameters, Node):
    """Parameters, topics and services of the mixer; the logic is :attr:`mixer`."""

    def __init__(self, argv=None, **kwargs):
        """``argv``: the process's arguments; their ``-p`` values beat every parameters file."""
        argv = list(sys.argv if argv is None else argv)
        kwargs = with_cli_overrides(kwargs, argv, 'mixer')
        super().__init__('mixer', **kwargs)
        try:
            self._configure(argv)
        except BaseException:
            # A node that cannot run releases its DDS entities here, in order, rather than in the
            # interpreter's teardown (see ros_util.fail).
            self.destroy_node()
            raise

    def _configure(self, argv):
        self._values = self._declare_parameters()
        check_known_parameters(self, argv)
        self.cfg = cfg = MixerConfig.from_params(self._values)
        self.names = list(cfg.controllers)
        self.command_cls = _typed('command_type', cfg.command_type)
        self.stamped = hasattr(self.command_cls(), 'header')
        if cfg.lockstep and not self.stamped:
            raise ValueError(f"parameter 'mode' is lockstep but command_type {cfg.command_type} has no "
                             "header to match ticks by stamp; use mode: realtime")
        state_cls = _typed('state_type', cfg.state_type)
        self._command_numbers = NUMBER_READERS.get(type_name(self.command_cls), self._deserialized_numbers)
        self._state_stamp = stamp_reader(state_cls)
        self.done = Future()
        self._warned_unkeyed = False
        self._keyed_wait_t0 = None
        self._admissible_wait_t0 = None
        self._admissible_warned = False
        self._log = ThrottledLog(self.get_logger())
        self._resolved_names = {}
        if cfg.fleet_learner:  # a fleet group: the learner node plans, this mixer plays
            self.fleet = FleetLink(self, cfg)
            learner = self.fleet.client
        else:
            self.fleet = None
            learner = cfg.learner.build(len(self.names))
        self.mixer = Mixer(cfg, learner, self, time.monotonic_ns, lambda: self.get_clock().now().nanoseconds)
        if cfg.resume:
            self._load_checkpoint()

        self.pub_cmd = self.create_publisher(self.command_cls, cfg.output_topic, STREAM_QOS)
        self.pub_selected = self.create_publisher(JointState, '~/selected', STREAM_QOS)
        self.pub_probs = self.create_publisher(Float64MultiArray, '~/probabilities', LATCHED_QOS)
        self.pub_progress = self.create_publisher(JointState, '~/progress', LATCHED_QOS)
        self.pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        # ~/selected of controller i: name=[its name], position=[i], packed with the tick's stamp
        self._selected_packers = [JointStatePacker([n], 1) for n in self.names]
        mixer = self.mixer
        self.sub_state = self.create_subscription(
            state_cls, cfg.state_topic, lambda buf: mixer.on_state(self._state_stamp(buf)), STREAM_QOS, raw=True)
        if cfg.reward_type == 'sensor_msgs/msg/JointState':  # [reward, terminated], stamped: from the bytes
            self.sub_reward = self.create_subscription(JointState, cfg.reward_topic, self._on_reward, STREAM_QOS,
                                                       raw=True)
        else:  # std_msgs Float64 / Float32: unstamped
            self.sub_reward = self.create_subscription(message_class(cfg.reward_type), cfg.reward_topic,
                                                       lambda msg: mixer.on_reward(None, float(msg.data), False),
                                                       STREAM_QOS)
        if cfg.terminated_topic:
            self.create_subscription(Bool, cfg.terminated_topic, lambda msg: mixer.on_terminated(msg.data), STREAM_QOS)
        self._input_subs = [
            subscribe_with_info(self, self.command_cls, inp.topic, partial(self._on_command, i), STREAM_QOS, raw=True)
            for i, inp in enumerate(cfg.inputs)]
        if cfg.lock_topic:
            self.create_subscription(Bool, cfg.lock_topic, lambda msg: mixer.on_lock(msg.data), 10)
        self._admissible = None
        self._admissible_heard = False
        self.sub_admissible = (self.create_subscription(String, cfg.admissible_topic, self._on_admissible, LATCHED_QOS)
                               if cfg.admissible_topic else None)
        self.reset_client = self.create_client(Trigger, cfg.reset_service) if cfg.reset_service else None
        self.reset_episode_client = (self.create_client(SetParameters, cfg.reset_episode_service)
                                     if cfg.reset_episode_service else None)
        if self.fleet is not None:
            self.fleet.connect(mixer)

        self.create_service(SetBool, '~/set_learning', self._on_set_learning)
        self._describe_parameters()
        self.add_on_set_parameters_callback(self._on_set_parameters)
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._graph_polls = self._ready_polls = 0
        self._t_start = time.monotonic()
        self.create_timer(WATCHDOG_S, self._watchdog, clock=steady)
        self.create_timer(1.0, self._diagnostics_timer, clock=steady)
        if not cfg.lockstep:
            self.create_timer(1.0 / cfg.rate, mixer.on_realtime_tick)
        self.publish_probabilities(mixer.learner.probabilities)
        self.get_logger().info(
            f'mixing {len(self.names)} controllers {self.names} in {cfg.mode} mode with the {cfg.learner.estimator} '
            f'estimator (episode_length={cfg.episode_length}, gamma={cfg.learner.gamma}, seed={cfg.learner.seed}, '
            f'iterations={cfg.iterations or "unbounded"})'
            + (f'; a fleet group of the learner {cfg.fleet_learner}' if cfg.fleet_learner else ''))

    def _on_set_learning(self, request, response):
        if self.mixer.done:
            response.success, response.message = False, f'the run is over ({self.mixer.phase.value})'
            return response
        response.message = self.mixer.set_learning(request.data)
        response.success = True
        # keep the parameter in step with the service (the callback sees no change and accepts)
        self._values['learning'] = bool(request.data)
        self.cfg = MixerConfig.from_params(self._values)
        self.set_parameters([Parameter('learning', value=bool(request.data))])
        return response

    # -- inputs: messages -> events --------------------------------------------------------------
    def _on_command(self, i, buf, info):
        stamp, numbers = self._command_numbers(buf)
        problem = ''
        if self._admissible is not None:
            row = tuple(self._action_row(buf))
            problem = self._admissible_rows.get(row)
            if problem is None:  # a few distinct rows in practice (service vectors): checked once each
                problem = self._command_problem(self._admissible, row)
                if len(self._admissible_rows) < 4096:
                    self._admissible_rows[row] = problem
        # matched publishers now: rclpy's message info names no publisher, so with a second one on
        # the topic only the writer's sequence numbers tell one writer from two (exclusive_inputs)
        self.mixer.on_command(i, stamp, numbers, buf, self._input_subs[i].get_publisher_count(), problem,
                              info.get('publication_sequence_number'))

    def _on_admissible(self, msg):
        """The plant's admissible commands (latched JSON, see improper_mixer.plants.admissible_commands)."""
        from .plants import command_problem
        self._admissible_heard = True
        try:
            desc = json.loads(msg.data)
            if desc.get('command_type', self.cfg.command_type) != self.cfg.command_type:
                raise ValueError(f"it is for {desc.get('command_type')}, the mixer forwards {self.cfg.command_type}")
            encoding = desc.get('encoding')
            if encoding not in ACTION_ROWS:
                raise ValueError(f'no reader for the encoding {encoding!r}')
            command_problem(desc, desc['neutral'])  # a description that cannot check a row is refused here
        except (ValueError, KeyError, TypeError) as exc:
            self.get_logger().warning(f'ignoring the plant\'s admissible commands on {self.cfg.admissible_topic}: {exc}')
            return
        if not any(desc.get(k) for k in ('lower', 'upper', 'values', 'at_most_one')):
            self.get_logger().info('the plant admits every finite command: nothing more to check')
            return   # finiteness is numbers_are_valid's (the cartpole clips its force itself)
        self._admissible, self._action_row, self._command_problem = desc, ACTION_ROWS[encoding], command_problem
        self._admissible_rows = {}
        self.get_logger().info(f'checking commands against the plant\'s admissible commands ({msg.data})')

    def _on_reward(self, buf):
        stamp, position, _, _ = parse_joint_state(buf)
        sec, nanosec = STAMP.unpack(stamp)
        # an empty position is a malformed reward: the mixer drops the episode as for a NaN
        self.mixer.on_reward(sec * 1_000_000_000 + nanosec, float(position[0]) if position else math.nan,
                             len(position) > 1 and position[1] > 0.5)

    def _deserialized_numbers(self, buf):
        """(stamp ns, numbers) of a command of a type cdr has no reader for, through rclpy."""
        msg = deserialize_message(buf, self.command_cls)
        return (stamp_ns(msg.header.stamp) if self.stamped else 0), command_values(msg)

    def _on_reset(self, request, future):
        try:
            resp = future.result()
        except Exception as exc:  # noqa: BLE001 - report any transport failure
            self.mixer.on_reset_done(request, None, str(exc))
            return
        self.mixer.on_reset_done(request, bool(resp.success), resp.message)

    def _watchdog(self):
        if self.mixer.phase is not Phase.WAITING:
            self.mixer.on_timer()
            return
        self._graph_polls += 1
        if self._graph_polls % round(_GRAPH_POLL_S / WATCHDOG_S) == 0:
            self._ready_polls = self._ready_polls + 1 if self._graph_ready() else 0
        if self._ready_polls >= 2:  # ready on two polls in a row: discovery has settled
            self.mixer.start()
        elif self._graph_polls % round(_WAITING_LOG_S / WATCHDOG_S) == 0 and self.mixer.phase is Phase.WAITING:
            self.get_logger().info(f'waiting for {", ".join(self._missing)}')

    def _graph_ready(self) -> bool:
        """Every input has a publisher of ``command_type``, the reset service is up and (lockstep)
        the plant's ends of the loop are matched; a publisher of another type on an input is a
        wiring error (exit code 2)."""
        missing = []
        cfg = self.cfg
        wiring = [(f'the topic {{}} of input {inp.name!r}', inp.topic, 'command_type', cfg.command_type, True)
                  for inp in cfg.inputs]
        wiring += [('the state topic {}', cfg.state_topic, 'state_type', cfg.state_type, False),
                   ('the reward topic {}', cfg.reward_topic, 'reward_type', cfg.reward_type, False)]
        for what, name, key, want, required in wiring:
            topic = self.resolve_topic_name(name)
            infos = self.get_publishers_info_by_topic(topic)
            for info in infos:
                if info.topic_type != want:
                    who = f"{info.node_namespace.rstrip('/')}/{info.node_name}"
                    self.mixer.fail(f'parameter {key!r} is {want}, but {what.format(topic)} is published as '
                                    f'{info.topic_type} by {who}', code=2)
                    return False
            if not infos and required:
                missing.append(f'a publisher on {topic}')
        conflict = self._loop_conflict()
        if conflict:
            self.mixer.fail(conflict, code=2)
            return False
        if self.reset_client is not None and not self.reset_client.service_is_ready():
            missing.append(f'the service {self.resolve_service_name(self.reset_client.srv_name)}')
        elif self.reset_episode_client is not None and not self.reset_episode_client.service_is_ready():
            # a plant offers both resets together: give discovery a moment to find the keyed one,
            # or the first episodes would use the reset count (a plant without it: plain resets)
            if self._keyed_wait_t0 is None:
                self._keyed_wait_t0 = time.monotonic()
            if time.monotonic() - self._keyed_wait_t0 < _KEYED_RESET_WAIT_S:
                missing.append(f'the service {self.resolve_service_name(self.reset_episode_client.srv_name)}')
        if (self.sub_admissible is not None and not self._admissible_heard
                and self.sub_admissible.get_publisher_count()):
            # the plant publishes its admissible commands (latched): the first commands must be
            # checked against them, so give the latched sample a moment to arrive
            if self._admissible_wait_t0 is None:
                self._admissible_wait_t0 = time.monotonic()
            if time.monotonic() - self._admissible_wait_t0 < _KEYED_RESET_WAIT_S:
                missing.append(f'the plant\'s admissible commands on {self.sub_admissible.topic_name}')
            elif not self._admissible_warned:
                self._admissible_warned = True
                self.get_logger().warning(
                    f'{self.sub_admissible.topic_name} has a publisher but sent nothing in {_KEYED_RESET_WAIT_S} s '
                    '(is it latched: transient_local, reliable?): commands are not checked against it until it does')
        if self.cfg.lockstep:
            # otherwise the first state or command can be lost to discovery and the loop never starts
            for inp, sub in zip(cfg.inputs, self._input_subs):
                # the graph lists the controller's publisher before this subscription has matched it:
                # its first commands would be lost and it would miss the first ticks. Every listed
                # one: with two (a second node on the topic) and only the other matched, that
                # one's commands would pass for the controller's (one publisher, nothing to check)
                listed = len(self.get_publishers_info_by_topic(sub.topic_name))
                if sub.get_publisher_count() < listed:
                    missing.append(f'a match with every publisher on {sub.topic_name} (input {inp.name!r}: '
                                   f'{sub.get_publisher_count()} of {listed})')
            if not self.sub_state.get_publisher_count():
                missing.append(f'a publisher on {self.sub_state.topic_name}')
            if not self.sub_reward.get_publisher_count():  # a first reward lost to discovery is a lost tick
                missing.append(f'a publisher on {self.sub_reward.topic_name}')
            if not self.pub_cmd.get_subscription_count():
                missing.append(f'a subscriber on {self.pub_cmd.topic_name}')
        if self.fleet is not None and self.fleet.pub_result.get_subscription_count() < 1 + self.cfg.wait_for_observers:
            # the learner (and a recorder) must hear this group's first episode
            missing.append(f'the learner {self.cfg.fleet_learner} (a subscriber on {self.fleet.pub_result.topic_name})')
        if self.pub_selected.get_subscription_count() < self.cfg.wait_for_observers:
            missing.append(f'{self.cfg.wait_for_observers} subscriber(s) on {self.pub_selected.topic_name}')
        self._missing = missing
        return not missing

    def _loop_conflict(self) -> str:
        """'' when one node publishes the state and no other node than this one the output;
        otherwise what is wrong (a second plant or mixer, or a second graph in this domain and
        namespace: the run would learn from both)."""
        # counted by writer, not by name: a second mixer started by hand has this one's name
        for topic, what, ours in ((self.sub_state.topic_name, 'plants', 0),
                                  (self.pub_cmd.topic_name, 'writers (a second mixer?)', 1)):
            infos = self.get_publishers_info_by_topic(topic)
            if len(infos) - ours > (1 if ours == 0 else 0):
                nodes = sorted(f"{i.node_namespace.rstrip('/')}/{i.node_name}" for i in infos)
                return (f'{len(infos)} {what} publish on {topic}: {nodes}; a mixer learns from one plant: '
                        'start each graph in its own ROS_DOMAIN_ID or namespace')
        return ''

    # -- effects ---------------------------------------------------------------------------------
    def forward(self, payload):
        self.pub_cmd.publish(payload)

    def send_safe(self, stamp_ns):
        msg = self.command_cls()
        if self.stamped:
            set_stamp(msg.header.stamp, stamp_ns)
        self.pub_cmd.publish(msg)

    def resend(self, payload, stamp_ns):
        if payload is None:
            self.send_safe(stamp_ns)
        else:
            self.pub_cmd.publish(payload)

    def call_reset(self, request, episode=None):
        keyed = self.reset_episode_client
        if episode is not None and keyed is not None and keyed.service_is_ready():
            req = SetParameters.Request(parameters=[Parameter('episode', value=int(episode)).to_parameter_msg()])
            keyed.call_async(req).add_done_callback(partial(self._on_reset_episode, request))
            return
        if episode is not None and self.fleet is not None and not self._warned_unkeyed:
            self._warned_unkeyed = True
            self.log('warn', f'the plant offers no {self.cfg.reset_episode_service}: its noise follows its own reset '
                             'count, so this group\'s episodes do not reproduce the offline run')
        self.reset_client.call_async(Trigger.Request()).add_done_callback(partial(self._on_reset, request))

    def _on_reset_episode(self, request, future):
        try:
            result = future.result().results[0]
        except Exception as exc:  # noqa: BLE001 - report any transport failure (or an empty answer)
            self.mixer.on_reset_done(request, None, str(exc) or type(exc).__name__)
            return
        self.mixer.on_reset_done(request, bool(result.successful), result.reason)

    def publish_selected(self, index, stamp_ns):
        sec, nanosec = divmod(stamp_ns, 1_000_000_000)
        self.pub_selected.publish(self._selected_packers[index].pack(sec, nanosec, (float(index),)))

    def publish_probabilities(self, probabilities):
        self.pub_probs.publish(probabilities_message(self.names, probabilities))

    def publish_progress(self, iteration, episodes, mean_return, ticks):
        self.pub_progress.publish(progress_message(self.get_clock().now().to_msg(), iteration, episodes, mean_return,
                                                   ticks))

    def _diagnostics_timer(self):
        if not self.mixer.done and self.mixer.phase is not Phase.WAITING:
            conflict = self._loop_conflict()
            # states from two plants: stop learning. Another writer on the output seen in our first
            # seconds: we are the newcomer (discovery can lag the start), so we refuse; seen later,
            # the newcomer refuses and this one reports it.
            if ' plants publish ' in conflict or (conflict and time.monotonic() - self._t_start < _NEWCOMER_S):
                self.mixer.fail(conflict, code=2)
            elif conflict:
                self.log('error', conflict, 10.0, 'conflict')
        self.publish_diagnostics()

    def publish_diagnostics(self):
        arr = DiagnosticArray()
        arr.header.stamp = self.get_clock().now().to_msg()
        for name, level, message, hardware_id, values in self.mixer.diagnostics():
            arr.status.append(DiagnosticStatus(
                level=bytes([level]), name=name, message=message,
                hardware_id=self._resolved(hardware_id) if hardware_id is not None else self.get_fully_qualified_name(),
                values=[KeyValue(key=k, value=v) for k, v in values]))
        self.pub_diag.publish(arr)

    def _resolved(self, topic):
        if topic not in self._resolved_names:
            self._resolved_names[topic] = self.resolve_topic_name(topic)
        return self._resolved_names[topic]

    def save_checkpoint(self, state):
        atomic_write_json(self.cfg.checkpoint_path, state)

    def write_result(self, result=None):
        if self.cfg.result_path:
            atomic_write_json(self.cfg.result_path, result if result is not None else self.mixer.result())

    def log(self, level, text, throttle_s=0.0, key=None):
        self._log(level, text, throttle_s, key)

    def foreign_types(self):
        cfg = self.cfg
        found = []
        for name, want in ((cfg.state_topic, cfg.state_type), (cfg.reward_topic, cfg.reward_type)):
            topic = self.resolve_topic_name(name)
            found += [f'{topic} is published as {i.topic_type}, not {want}'
                      for i in self.get_publishers_info_by_topic(topic) if i.topic_type != want]
        return '; '.join(found)

    def finished(self, ok):
        if self.fleet is not None and self.mixer.phase is not Phase.WAITING:
            self.fleet.leave()
        if not self.done.done():
            self.done.set_result(ok)

    # -- what run.py and main() read -------------------------------------------------------------
    @property
    def exit_code(self) -> int:
        return self.mixer.exit_code

    @property
    def executor_kind(self) -> str:
        return self.cfg.executor

    def result(self) -> dict:
        return self.mixer.result()

    def end_run(self) -> None:
        """The process stops (SIGINT, or its mixer is done): keep what was learned, and a fleet group
        says it leaves (its plan goes to another group now, not after group_timeout)."""
        if not self.mixer.done:
            self.write_result()  # interrupted
            if self.fleet is not None and self.mixer.phase is not Phase.WAITING:
                self.fleet.leave()

    def _load_checkpoint(self):
        path = self.cfg.checkpoint_path
        if not os.path.exists(path):
            self.get_logger().info(f'resume: no checkpoint at {path} yet, starting afresh')
            return
        try:
            with open(path) as f:
                self.mixer.restore(json.load(f))
        except (OSError, ValueError) as exc:
            raise ValueError(f'cannot resume from checkpoint {path}: {exc}') from None
        self.get_logger().info(f'resumed from {path} at update {self.mixer.learner.iteration}')


def _typed(key, name):
    try:
        return message_class(name)
    except ValueError as exc:
        raise ValueError(f'parameter {key!r}: {exc}') from None


def main(args=None):
    init_or_fail('mixer', sys.argv if args is None else args)
    try:
        node = MixerNode(argv=sys.argv if args is None else args)
    except (ValueError, ParameterException) as exc:
        fail('mixer', str(exc))
    t0 = time.monotonic()
    try:
        spin([node], node.executor_kind, until=node.done)
    finally:
        node.end_run()
        node.get_logger().info(f'mixer stopped after {time.monotonic() - t0:.1f} s, {node.mixer.ticks} ticks')
        release_nodes([node])   # a slow recorder still gets the last ticks
    sys.exit(node.exit_code)


if __name__ == '__main__':
    main()
