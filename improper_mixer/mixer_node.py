"""The mixer node: samples one base controller per tick and forwards its command to the plant.

``ros2 run improper_mixer mixer --ros-args --params-file config/queues-lqf.yaml``

Each tick the mixer draws controller m ~ softmax(theta) (or the perturbed theta the learner asked
for), forwards controller m's command *for this tick* to ``output_topic`` and accumulates the
episode's discounted return from ``reward_topic``; at the end of an episode it tells the learner
and calls the plant's reset service. The learning is the same :mod:`improper_mixer.learners`
object the offline runs drive, and the per-tick logic is :class:`~improper_mixer.mixer_core.EpisodePlayer`,
so a lockstep run through the graph reproduces the offline run number for number.

Modes
    ``lockstep``: the plant steps once per forwarded command; commands are matched to the tick by
    ``header.stamp`` (equal to the stamp of the state they answer), never a stale one.
    ``realtime``: a timer at ``rate`` Hz on the node clock forwards the selected controller's
    latest command if it is younger than the controller's timeout (any message type, stamped
    or not).

Messages
    Every input (state, reward, each controller's command) is subscribed serialized
    (``raw=True``), and a command is forwarded as the very bytes its controller sent
    (``Publisher.publish(bytes)``): the plant and a recorder get exactly the controller's message.
    For the demo plants' command types (``sensor_msgs/msg/JointState``,
    ``geometry_msgs/msg/WrenchStamped``) the stamp and every float are read straight from the bytes
    (:data:`improper_mixer.cdr.NUMBER_READERS`); any other ``command_type`` is deserialised to
    validate it (:func:`~improper_mixer.mixer_core.command_values`). Both give the same numbers in
    the same order, so the same commands are rejected with the same reason. The state's stamp is
    read from the bytes for any type whose header is its first field, the reward is parsed as a
    JointState, and ``~/selected`` is packed from a fixed layout per controller. Deserialising
    four messages and serialising two per tick was most of the mixer's time per tick.

Faults (fail safe, say what happened, lose no learning)
    Dead or stale controller. In lockstep a controller's ``timeout`` is wall time (the steady
    clock, not sim time) from the moment the mixer received the tick's state: if the selected
    controller's command for that stamp has not come by then, the controller is masked (counted in
    ``missed_ticks``, ERROR in /diagnostics) and the tick is redrawn among the controllers still
    live, with softmax renormalised over them (the redraw rescales the tick's uniform to its CDF
    interval, so it follows the renormalised distribution exactly and draws nothing from the
    stream). The deadline is not restarted by a redraw. Later ticks draw among the live ones only;
    the learner is told which controllers were available at every tick (the score estimator uses
    the renormalised probabilities). A masked controller is live again with its next valid command
    (a restarted process answers the next state). A controller is only found dead when it is
    selected. In ``realtime`` mode the timeout is the age of its latest command on the node clock
    (sim time under ``use_sim_time``).
    Bad commands. A command with a NaN/inf value or one beyond ``command_limit`` (every float in
    the message, inside arrays of messages too) is never forwarded: it is counted (``rejected`` in
    /diagnostics, ``rejected_commands`` in the result), the controller is WARN while its latest
    command is bad, and the tick is redrawn among the others as above (the controller itself is
    not masked: it is drawn again on later ticks).
    No controller live. Then the mixer sends the safe command (a default-constructed
    ``command_type``: zero force, or an empty service vector), stamped with the plant's newest
    state, never a stale controller command, and learning pauses (phase ``stalled``, ERROR): in
    lockstep the newest state gets the safe command at most every 20 ms, so the plant idles. The
    first valid command replays the interrupted episode from its start (same plan).
    Lock. ``lock_topic`` (std_msgs/Bool) true, or silent for longer than ``lock_timeout`` when that
    is > 0 (dead-man, locked from the start until the first message), takes effect as the message
    arrives: only safe commands (paced as above), learning paused; on unlock the interrupted
    episode is replayed.
    Plant. No state or reward for ``plant_timeout`` s while the mixer waits for one stops the node
    with an error and exit code 3, forwarding nothing more. A reset that fails or does not answer
    within ``reset_timeout`` is retried ``reset_retries`` times, then the same. A reset answered
    whose state never comes (lost to discovery at start-up) counts as a failed attempt; a forwarded
    command without its reward after RESEND_S is published again (the plant ignores repeats).
    Configuration. A bad parameter, an unreadable parameters file, or an input topic published
    with another type than ``command_type`` stops the node with one error line naming the
    parameter and what is allowed, exit code 2, before anything is sent. The node starts learning
    when every input has a publisher, the reset service is up and (lockstep) the state topic and the
    output are matched, on two polls 0.2 s apart.
    Crash. The learner state is checkpointed atomically after every update (``checkpoint_path``;
    the file is always complete JSON); ``resume: true`` continues from it, losing at most the
    interrupted iteration.
"""
from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from functools import partial

import numpy as np
import rclpy
import yaml
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import (InvalidParameterTypeException, ParameterException,
                               ParameterUninitializedException)
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.serialization import deserialize_message
from rclpy.task import Future
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, Float64MultiArray, MultiArrayDimension
from std_srvs.srv import Trigger

from .cdr import NUMBER_READERS, STAMP, JointStatePacker, parse_joint_state, stamp_reader
from .mixer_core import EpisodePlayer, MixerConfig, command_values, numbers_are_valid
from .ros_types import message_class, type_name
from .ros_util import LATCHED_QOS, STREAM_QOS, fail, set_stamp, spin, stamp_ns
from .scenarios import MIXER_DEFAULTS, learner_from_params

# Lockstep: a forwarded command whose reward has not come after this long is published again
# (idempotent: the plant steps only on a command for its current state, and ignores a repeat).
# Covers a command lost to discovery at start-up, when the plant's reader had not yet matched the
# mixer's writer (a recorder or probe on the topic makes the writer look matched already).
RESEND_S = 1.0

EXTRA_DEFAULTS = {'command_limit': 0.0, 'lock_topic': '', 'lock_timeout': 0.0, 'plant_timeout': 5.0,
                  'executor': 'events', 'wait_for_observers': 0}


def atomic_write_json(path: str, data) -> None:
    """Write JSON so that a crash at any moment leaves either the old or the new file."""
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=directory, prefix='.tmp-', suffix='.json')
    try:
        with os.fdopen(fd, 'w') as f:
            json.dump(data, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        dfd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


class MixerNode(Node):
    """See the module docstring; parameters are :data:`improper_mixer.scenarios.MIXER_DEFAULTS`."""

    def __init__(self, **kwargs):
        super().__init__('mixer', **kwargs)
        try:
            self._configure()
        except BaseException:
            # A node that cannot run releases its DDS entities here, in order, rather than in the
            # interpreter's teardown (see ros_util.fail).
            self.destroy_node()
            raise

    def _configure(self):
        """Read and check the parameters, then create the publishers, subscriptions and timers."""
        self.cfg = MixerConfig.from_params(self._declare_parameters())
        cfg = self.cfg
        self.names = cfg.controllers
        self.m = len(self.names)
        self.command_cls = _typed('command_type', cfg.command_type)
        self.stamped = hasattr(self.command_cls(), 'header')
        if cfg.mode == 'lockstep' and not self.stamped:
            raise ValueError(f"parameter 'mode' is lockstep but command_type {cfg.command_type} has no "
                             "header to match ticks by stamp; use mode: realtime")
        state_cls = _typed('state_type', cfg.state_type)
        # Every input is subscribed serialized (raw) and a command is forwarded as the bytes it came
        # in: a command of a type whose layout improper_mixer.cdr knows (the demo plants' types) is
        # validated on the numbers read from its bytes, any other type is deserialised for that.
        self._command_numbers = NUMBER_READERS.get(type_name(self.command_cls), self._deserialized_numbers)
        self._state_stamp = stamp_reader(state_cls)
        self.lockstep = cfg.mode == 'lockstep'
        self.learner = learner_from_params(self.m, cfg.learner_params())
        self.player = EpisodePlayer(self.m, cfg.episode_length, cfg.gamma, cfg.seed, cfg.dwell_ticks)
        self.steady = Clock(clock_type=ClockType.STEADY_TIME)

        # bookkeeping for results, diagnostics and checkpoints
        self.ticks = 0
        self.episodes = 0
        self.theta_history = [self.learner.theta.tolist()]
        self.probability_history = [self.learner.probabilities.tolist()]
        self.mean_returns = []
        # per-controller counters (Python ints: a numpy element update costs more than a tick's logic)
        self.selection_counts = [0] * self.m
        self.rejected = [0] * self.m
        self.missed = [0] * self.m
        self.received = [0] * self.m
        self.last_rx = [None] * self.m      # steady ns of the last valid command
        self.last_rx_node = [None] * self.m  # node-clock ns (realtime freshness)
        self.latest = [None] * self.m       # (stamp_ns, serialized command or None if rejected)
        self.reject_reason = [''] * self.m  # why its latest command was rejected ('' if it was not)
        self.dead = [False] * self.m        # masked: missed a tick's deadline
        self.safe_commands = 0
        self.exit_code = 0
        self.done = Future()
        if cfg.resume:
            self._load_checkpoint()

        # publishers
        self.pub_cmd = self.create_publisher(self.command_cls, cfg.output_topic, STREAM_QOS)
        self.pub_selected = self.create_publisher(JointState, '~/selected', STREAM_QOS)
        self.pub_probs = self.create_publisher(Float64MultiArray, '~/probabilities', LATCHED_QOS)
        self.pub_progress = self.create_publisher(JointState, '~/progress', LATCHED_QOS)
        self.pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        # ~/selected of controller i: name=[its name], position=[i], packed with the tick's stamp
        self._selected_packers = [JointStatePacker([n], 1) for n in self.names]

        # subscriptions (serialized: see above; the reward is a JointState, parsed from its bytes)
        self.sub_state = self.create_subscription(state_cls, cfg.state_topic, self._on_state, STREAM_QOS, raw=True)
        self.create_subscription(JointState, cfg.reward_topic, self._on_reward, STREAM_QOS, raw=True)
        for i, inp in enumerate(cfg.inputs):
            self.create_subscription(self.command_cls, inp.topic, partial(self._on_command, i), STREAM_QOS, raw=True)
        self.locked = False
        self.last_lock_rx = None
        if cfg.lock_topic:
            self.create_subscription(Bool, cfg.lock_topic, self._on_lock, 10)
        self.reset_client = self.create_client(Trigger, cfg.reset_service) if cfg.reset_service else None

        # state machine: waiting -> resetting -> running -> ... -> finished
        self.phase = 'waiting'
        self.plan = None
        self.start_stamp = -1
        self.tick_stamp = -1
        self.selected = -1
        self.forwarded = False
        self.awaiting_reward = False
        self.pending_state = None
        self.tick_t0 = 0
        self.reset_attempts = 0
        self.reset_future = None
        self.reset_t0 = 0
        self.last_plant_rx = None
        self.last_state_stamp = -1
        self.answered_stamp = -1   # the newest state stamp a command (forwarded or safe) was sent for
        self.sent_cmd = None       # the command of this tick, its steady send time and resend count
        self.sent_t0 = 0
        self.resends = 0
        self.reset_failure = ''
        self._graph_polls = 0
        self._ready_polls = 0
        self.reward_acc = 0.0
        self.reward_term = False
        self.create_timer(0.02, self._watchdog, clock=self.steady)
        self.create_timer(1.0, self._publish_diagnostics, clock=self.steady)
        if cfg.mode == 'realtime':
            self.create_timer(1.0 / cfg.rate, self._realtime_tick)
        self._publish_probabilities()
        self.get_logger().info(
            f'mixing {self.m} controllers {self.names} in {cfg.mode} mode with the {cfg.estimator} '
            f'estimator (episode_length={cfg.episode_length}, gamma={cfg.gamma}, seed={cfg.seed}, '
            f'iterations={cfg.iterations or "unbounded"})')

    # -- parameters ----------------------------------------------------------------------------
    def _declare_parameters(self) -> dict:
        values = {}
        for key, default in {**MIXER_DEFAULTS, **EXTRA_DEFAULTS}.items():
            if key == 'controllers':
                try:
                    self.declare_parameter(key, Parameter.Type.STRING_ARRAY)
                    values[key] = list(self.get_parameter(key).value or [])
                except ParameterUninitializedException:
                    values[key] = []
                except InvalidParameterTypeException as exc:
                    raise ValueError("parameter 'controllers' must be a list of controller names (strings): "
                                     f'{exc}') from None
                continue
            values[key] = self._declare(key, default)
        declared = set()
        for n in values['controllers']:
            if n in declared or not n:  # MixerConfig names the duplicate / empty entry
                continue
            declared.add(n)
            values[f'inputs.{n}.topic'] = self._declare(f'inputs.{n}.topic', f'{n}/command')
            values[f'inputs.{n}.timeout'] = self._declare(f'inputs.{n}.timeout', 0.5)
        self.executor_kind = values.pop('executor')
        self.wait_for_observers = int(values.pop('wait_for_observers'))
        return values

    def _declare(self, key, default):
        """Declare one parameter. A double also takes an integer (``timeout: 1``), as the sim
        nodes do; anything else of the wrong type is refused naming the parameter."""
        if isinstance(default, float):
            value = self.declare_parameter(key, default, ParameterDescriptor(dynamic_typing=True)).value
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f'parameter {key!r} must be a number, got {value!r}')
            return float(value)
        try:
            return self.declare_parameter(key, default).value
        except InvalidParameterTypeException as exc:
            raise ValueError(f'parameter {key!r} has the wrong type: {exc}') from None

    # -- graph wiring checks ---------------------------------------------------------------------
    def _graph_ready(self) -> bool:
        """All inputs have a publisher of the configured type and the reset service is up.

        A publisher of another type on an input topic is a wiring error: the node stops with exit
        code 2 (as for a bad parameter) before sending anything."""
        missing = []
        for inp in self.cfg.inputs:
            topic = self.resolve_topic_name(inp.topic)
            infos = self.get_publishers_info_by_topic(topic)
            for info in infos:
                if info.topic_type != self.cfg.command_type:
                    who = f"{info.node_namespace.rstrip('/')}/{info.node_name}"
                    self._fatal(f"parameter 'command_type' is {self.cfg.command_type}, but the topic {topic} of "
                                f'input {inp.name!r} is published as {info.topic_type} by {who}; the input '
                                'topics must carry command_type', code=2)
                    return False
            if not infos:
                missing.append(f'a publisher on {topic}')
        if self.reset_client is not None and not self.reset_client.service_is_ready():
            missing.append(f'the service {self.reset_client.srv_name}')
        if self.cfg.mode == 'lockstep':
            # the plant's ends of the loop too: otherwise the first state or command can be lost
            # to discovery and the loop never starts
            if not self.sub_state.get_publisher_count():  # matched, not only on the graph
                missing.append(f'a publisher on {self.sub_state.topic_name}')
            if not self.pub_cmd.get_subscription_count():
                missing.append(f'a subscriber on {self.pub_cmd.topic_name}')
        if self.pub_selected.get_subscription_count() < self.wait_for_observers:
            # a recorder: without it the bag would miss the first ticks
            missing.append(f'{self.wait_for_observers} subscriber(s) on {self.pub_selected.topic_name}')
        self._missing = missing
        return not missing

    # -- episode flow ----------------------------------------------------------------------------
    def _start_episode(self):
        if self.cfg.iterations and self.learner.iteration >= self.cfg.iterations:
            self._finish()  # resumed from a checkpoint of the last update
            return
        if self.plan is None:
            self.plan = self.learner.ask()
        self.player.begin(self.plan)
        self.tick_stamp = -1
        self.selected = -1
        self.forwarded = False
        self.awaiting_reward = False
        self.pending_state = None
        if self.reset_client is None:
            self.phase = 'running'
            self.last_plant_rx = time.monotonic_ns()  # plant_timeout runs from here
            return
        self.phase = 'resetting'
        self.reset_attempts = 0
        self._call_reset()

    def _call_reset(self):
        self.reset_attempts += 1
        self.reset_t0 = time.monotonic_ns()
        self.reset_future = self.reset_client.call_async(Trigger.Request())
        self.reset_future.add_done_callback(self._on_reset)

    def _on_reset(self, future):
        if future is not self.reset_future or self.phase != 'resetting':
            return
        try:
            resp = future.result()
        except Exception as exc:  # noqa: BLE001 - report any transport failure
            self.get_logger().warn(f'reset call failed: {exc}')
            return self._retry_reset()
        if not resp.success:
            self.reset_failure = f'refused: {resp.message!r}'
            self.get_logger().warn(f'plant refused the reset: {resp.message!r}')
            return self._retry_reset()
        fields = dict(kv.split('=', 1) for kv in resp.message.split() if '=' in kv)
        self.start_stamp = int(fields.get('stamp_ns', -1))
        self.last_plant_rx = time.monotonic_ns()
        self.phase = 'running'
        if self.pending_state is not None and self.pending_state >= self.start_stamp:
            s, self.pending_state = self.pending_state, None
            self._begin_tick(s)

    def _retry_reset(self):
        if self.reset_attempts > self.cfg.reset_retries:
            self._fatal(f'the reset service {self.reset_client.srv_name} failed {self.reset_attempts} times '
                        f'(reset_retries={self.cfg.reset_retries}, reset_timeout={self.cfg.reset_timeout} s; '
                        f'last: {self.reset_failure}); stopping, nothing more is forwarded')
            return
        self._call_reset()

    def _on_state(self, buf):
        s = self._state_stamp(buf)
        self.last_plant_rx = time.monotonic_ns()
        if s > self.last_state_stamp:
            self.last_state_stamp = s
        if not self.lockstep:
            return
        if self.phase == 'resetting':
            self.pending_state = s
            return
        if self.phase in ('locked', 'stalled'):
            return  # the watchdog answers it with the safe command (paced)
        if self.phase != 'running' or s < self.start_stamp or s <= self.tick_stamp:
            return
        if self.awaiting_reward:  # the next state overtook this tick's reward: wait for it
            self.pending_state = s
            return
        self._begin_tick(s)

    def _begin_tick(self, s):
        self.tick_stamp = s
        self.forwarded = False
        self.tick_t0 = time.monotonic_ns()
        self.selected = self.player.select(np.logical_not(self.dead) if any(self.dead) else None)
        self._after_selection()

    def _after_selection(self):
        if self.selected < 0:
            self._stall()
            return
        self._publish_selected(self.tick_stamp)
        self._try_forward()

    def _publish_selected(self, s):
        """``~/selected`` for this tick's controller, stamped ``s`` (ns)."""
        i = self.selected
        sec, nanosec = divmod(s, 1_000_000_000)
        self.pub_selected.publish(self._selected_packers[i].pack(sec, nanosec, (float(i),)))

    def _try_forward(self):
        i = self.selected
        if self.forwarded or i < 0:
            return
        latest = self.latest[i]
        if latest is None or latest[0] != self.tick_stamp:
            return
        if latest[1] is None:  # rejected command for this tick: mask the controller and redraw
            self._mask_and_redraw(i)
            return
        self.pub_cmd.publish(latest[1])
        self.answered_stamp = max(self.answered_stamp, self.tick_stamp)
        self._sent(latest[1])
        self.forwarded = True
        self.awaiting_reward = True
        self.selection_counts[i] += 1

    def _mask_and_redraw(self, i):
        avail = np.logical_not(self.dead)
        avail[i] = False
        for j in range(self.m):  # a controller whose command for this tick was rejected is out too
            if self.latest[j] is not None and self.latest[j][0] == self.tick_stamp and self.latest[j][1] is None:
                avail[j] = False
        self.selected = self.player.reselect(avail)
        self._after_selection()

    def _stall(self):
        """No controller can answer this tick: the safe command for it and for every state after
        it, learning paused; the first valid command replays the interrupted episode."""
        dead = [n for n, d in zip(self.names, self.dead) if d]
        self.get_logger().error(f'no controller is live (masked: {dead}, rejected this tick: '
                                f'{[n for n, r in zip(self.names, self.reject_reason) if r]}): sending the '
                                'safe command, learning paused until one is back')
        self.phase = 'stalled'
        self._send_safe(self.tick_stamp)

    def _send_safe(self, s):
        msg = self.command_cls()
        if self.stamped:
            set_stamp(msg.header.stamp, s)
        self.pub_cmd.publish(msg)
        self.answered_stamp = max(self.answered_stamp, s)
        self.safe_commands += 1
        if self.phase == 'running':
            self._sent(msg)
            self.forwarded = True
            self.awaiting_reward = True

    def _sent(self, msg):
        self.sent_cmd, self.sent_t0, self.resends = msg, time.monotonic_ns(), 0

    def _deserialized_numbers(self, buf):
        """(stamp ns, numbers) of a command of a type cdr has no reader for, through rclpy."""
        msg = deserialize_message(buf, self.command_cls)
        return (stamp_ns(msg.header.stamp) if self.stamped else 0), command_values(msg)

    def _on_command(self, i, buf):
        s, numbers = self._command_numbers(buf)
        ok, reason = numbers_are_valid(numbers, self.cfg.command_limit)
        if not ok:
            self.rejected[i] += 1
            self.reject_reason[i] = reason
            self.get_logger().warn(f'rejected a command of {self.names[i]!r}: {reason}',
                                   throttle_duration_sec=1.0)
            self.latest[i] = (s, None)
        else:
            self.latest[i] = (s, buf)
            self.reject_reason[i] = ''
            self.received[i] += 1
            self.last_rx[i] = time.monotonic_ns()
            if not self.lockstep:  # the freshness of realtime mode (node clock); lockstep matches by stamp
                self.last_rx_node[i] = self.get_clock().now().nanoseconds
            if self.dead[i]:
                self.get_logger().info(f'controller {self.names[i]!r} is back')
            self.dead[i] = False
            if self.phase == 'stalled':
                self.get_logger().info(f'controller {self.names[i]!r} is live again: replaying the interrupted episode')
                self._start_episode()
                return
        if self.phase == 'running' and i == self.selected and self.lockstep:
            self._try_forward()

    def _on_reward(self, buf):
        self.last_plant_rx = time.monotonic_ns()
        stamp, position, _, _ = parse_joint_state(buf)
        reward = float(position[0])
        terminated = len(position) > 1 and position[1] > 0.5
        if not self.lockstep:
            if self.phase == 'running':
                self.reward_acc += reward
                self.reward_term = self.reward_term or terminated
            return
        if self.phase != 'running' or not self.awaiting_reward:
            return
        sec, nanosec = STAMP.unpack(stamp)
        if sec * 1_000_000_000 + nanosec != self.tick_stamp:
            return
        self.awaiting_reward = False
        self.ticks += 1
        if self.player.record(reward, terminated):
            self._end_episode()
        elif self.pending_state is not None:
            s, self.pending_state = self.pending_state, None
            self._begin_tick(s)

    def _realtime_tick(self):
        if self.phase != 'running':
            if self.phase == 'locked':
                self._send_safe(self.get_clock().now().nanoseconds)
            return
        if self.player.t > 0 or self.selected >= 0:
            # account the rewards that arrived during the previous mixer tick
            self.ticks += 1
            done = self.player.record(self.reward_acc, self.reward_term)
            self.reward_acc, self.reward_term = 0.0, False
            if done:
                self._end_episode()
                return
        now = self.get_clock().now().nanoseconds
        # fresh, and its latest command was not rejected (an older valid one is never used instead)
        avail = np.array([t is not None and (now - t) <= self.cfg.inputs[i].timeout * 1e9
                          and self.latest[i] is not None and self.latest[i][1] is not None
                          for i, t in enumerate(self.last_rx_node)])
        self.selected = self.player.select(avail)
        if self.selected < 0:
            self._send_safe(now)
            return
        self._publish_selected(now)
        self.pub_cmd.publish(self.latest[self.selected][1])
        self.selection_counts[self.selected] += 1

    def _end_episode(self):
        self.episodes += 1
        record = self.player.tell(self.learner)
        self.plan = None
        if record is not None:
            self.theta_history.append(self.learner.theta.tolist())
            self.probability_history.append(self.learner.probabilities.tolist())
            self.mean_returns.append(record.mean_return)
            self._publish_probabilities()
            self._publish_progress(record)
            if self.cfg.checkpoint_path:
                self._save_checkpoint()
            if self.cfg.iterations and self.learner.iteration >= self.cfg.iterations:
                self._finish()
                return
        self._start_episode()

    # -- safety: watchdog, lock ------------------------------------------------------------------
    def _watchdog(self):
        now = time.monotonic_ns()
        if self.phase == 'waiting':
            self._graph_polls += 1
            if self._graph_polls % 10 == 0:  # every 0.2 s
                self._ready_polls = self._ready_polls + 1 if self._graph_ready() else 0
            if self._ready_polls >= 2:  # ready on two polls in a row: discovery has settled
                self.get_logger().info('graph is up: starting to learn')
                self._start_episode()
                self._check_lock(now)  # a dead-man lock holds from the start: before the reset answers
            elif self._graph_polls % 250 == 0:  # every 5 s
                self.get_logger().info(f'waiting for {", ".join(getattr(self, "_missing", []))}')
            return
        if self._check_lock(now):
            return
        if self.phase in ('locked', 'stalled'):
            # lockstep: the plant's newest state gets the safe command, at most once per watchdog
            # period (20 ms), so a locked simulation idles at 50 Hz instead of racing
            if self.cfg.mode == 'lockstep' and self.last_state_stamp > self.answered_stamp:
                self._send_safe(self.last_state_stamp)
            return
        if self.phase == 'resetting' and now - self.reset_t0 > self.cfg.reset_timeout * 1e9:
            self.reset_failure = f'no answer within {self.cfg.reset_timeout} s'
            self.get_logger().warn(f'reset did not answer within {self.cfg.reset_timeout} s')
            self._retry_reset()
            return
        if self.phase != 'running' or self.cfg.mode != 'lockstep':
            return
        if self.tick_stamp < 0 and self.reset_client is not None and \
                now - self.last_plant_rx > self.cfg.reset_timeout * 1e9:
            # the reset was answered but its state never came (lost to a writer that had not yet
            # matched us): reset again
            self.reset_failure = f'no state within {self.cfg.reset_timeout} s of the answer'
            self.get_logger().warn(f'the plant answered the reset but sent no state within {self.cfg.reset_timeout} s')
            self.phase = 'resetting'
            self._retry_reset()
            return
        if self.tick_stamp >= 0 and not self.forwarded and self.selected >= 0:
            # waiting for the selected controller: its deadline runs from the tick's state
            if now - self.tick_t0 > self.cfg.inputs[self.selected].timeout * 1e9:
                i = self.selected
                self.missed[i] += 1
                if not self.dead[i]:
                    self.get_logger().warn(f'controller {self.names[i]!r} sent no command for the tick '
                                           f'within {self.cfg.inputs[i].timeout} s: masked until it is back')
                self.dead[i] = True
                self._mask_and_redraw(i)
        elif self.last_plant_rx is not None and now - self.last_plant_rx > self.cfg.plant_timeout * 1e9:
            # waiting for the plant: the reward of a forwarded command, or the next state
            what = 'the reward of the forwarded command' if self.awaiting_reward else 'the next state'
            self._fatal(f'the plant sent nothing for {self.cfg.plant_timeout} s (plant_timeout) while the mixer '
                        f'waited for {what}; stopping learning (nothing more is forwarded)')
        elif self.awaiting_reward and self.pending_state is None and \
                now - self.sent_t0 > RESEND_S * 1e9 * (self.resends + 1):
            self.resends += 1
            self.get_logger().warn(f'no reward {RESEND_S * self.resends:.1f} s after the command for tick '
                                   f'{self.tick_stamp}: sending it again', throttle_duration_sec=5.0)
            self.pub_cmd.publish(self.sent_cmd)

    def _check_lock(self, now) -> bool:
        """Enter or leave the lock; True when the phase changed."""
        lock_silent = (self.cfg.lock_timeout > 0 and
                       (self.last_lock_rx is None or now - self.last_lock_rx > self.cfg.lock_timeout * 1e9))
        if (self.locked or lock_silent) and self.phase in ('running', 'resetting', 'stalled'):
            why = (f'{self.cfg.lock_topic} is true' if self.locked else
                   f'nothing on {self.cfg.lock_topic} for {self.cfg.lock_timeout} s (dead-man)')
            self.get_logger().warn(f'locked ({why}): sending the safe command, learning paused')
            self.phase = 'locked'
            if self.cfg.mode == 'lockstep' and self.last_state_stamp > self.answered_stamp:
                self._send_safe(self.last_state_stamp)  # the plant's newest state, if not answered yet
            return True
        if self.phase == 'locked' and not (self.locked or lock_silent):
            self.get_logger().info('unlocked: replaying the interrupted episode')
            self._start_episode()
            return True
        return False

    def _on_lock(self, msg):
        self.last_lock_rx = time.monotonic_ns()
        self.locked = bool(msg.data)
        self._check_lock(self.last_lock_rx)  # at once: no forwarded command after a lock arrived

    # -- outputs ---------------------------------------------------------------------------------
    def _publish_probabilities(self):
        msg = Float64MultiArray()
        msg.layout.dim = [MultiArrayDimension(label=','.join(self.names), size=self.m, stride=self.m)]
        msg.data = [float(x) for x in self.learner.probabilities]
        self.pub_probs.publish(msg)

    def _publish_progress(self, record):
        msg = JointState()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.name = ['iteration', 'episode', 'mean_return', 'ticks']
        msg.position = [float(record.iteration), float(self.episodes), float(record.mean_return), float(self.ticks)]
        self.pub_progress.publish(msg)
        self.get_logger().info(
            f'update {record.iteration}: probabilities '
            f'{np.array2string(self.learner.probabilities, precision=3)} mean return {record.mean_return:.3f}')

    def _publish_diagnostics(self):
        now = time.monotonic_ns()
        arr = DiagnosticArray()
        arr.header.stamp = self.get_clock().now().to_msg()
        for i, n in enumerate(self.names):
            st = DiagnosticStatus(name=f'mixer: {n}', hardware_id=self.cfg.inputs[i].topic)
            age = None if self.last_rx[i] is None else (now - self.last_rx[i]) * 1e-9
            if self.dead[i]:
                st.level, st.message = DiagnosticStatus.ERROR, 'masked: missed its tick deadline'
            elif self.reject_reason[i]:
                st.level = DiagnosticStatus.WARN
                st.message = f'its latest command was rejected ({self.reject_reason[i]})'
            elif self.last_rx[i] is None:
                st.level, st.message = DiagnosticStatus.WARN, 'no command received yet'
            else:
                st.level, st.message = DiagnosticStatus.OK, 'live'
            st.values = [KeyValue(key='received', value=str(int(self.received[i]))),
                         KeyValue(key='selected', value=str(int(self.selection_counts[i]))),
                         KeyValue(key='rejected', value=str(int(self.rejected[i]))),
                         KeyValue(key='missed_ticks', value=str(int(self.missed[i]))),
                         KeyValue(key='seconds_since_last', value='never' if age is None else f'{age:.3f}'),
                         KeyValue(key='probability', value=f'{self.learner.probabilities[i]:.4f}')]
            arr.status.append(st)
        st = DiagnosticStatus(name='mixer: learner', hardware_id=self.get_fully_qualified_name())
        st.level = (DiagnosticStatus.OK if self.phase in ('running', 'resetting', 'finished') else
                    DiagnosticStatus.ERROR if self.phase in ('stalled', 'failed') else DiagnosticStatus.WARN)
        st.message = {'stalled': 'stalled: no controller is live, safe command, learning paused',
                      'locked': 'locked: safe command, learning paused'}.get(self.phase, self.phase)
        st.values = [KeyValue(key='iteration', value=str(self.learner.iteration)),
                     KeyValue(key='episodes', value=str(self.episodes)),
                     KeyValue(key='ticks', value=str(self.ticks)),
                     KeyValue(key='safe_commands', value=str(self.safe_commands)),
                     KeyValue(key='theta', value=json.dumps([round(x, 6) for x in self.learner.theta.tolist()]))]
        arr.status.append(st)
        self.pub_diag.publish(arr)

    # -- results and checkpoints -----------------------------------------------------------------
    def result(self) -> dict:
        return {
            'controllers': self.names,
            'theta_history': self.theta_history,
            'probability_history': self.probability_history,
            'final_probabilities': self.learner.probabilities.tolist(),
            'mean_returns': self.mean_returns,
            'iterations': self.learner.iteration,
            'ticks': self.ticks,
            'episodes': self.episodes,
            'seed': self.cfg.seed,
            'estimator': self.cfg.estimator,
            'selection_counts': list(self.selection_counts),
            'rejected_commands': list(self.rejected),
            'missed_ticks': list(self.missed),
            'safe_commands': self.safe_commands,
            'exit_code': self.exit_code,
        }

    def _save_checkpoint(self):
        atomic_write_json(self.cfg.checkpoint_path, {
            'learner': self.learner.state_dict(), 'episodes': self.episodes, 'ticks': self.ticks,
            'theta_history': self.theta_history, 'probability_history': self.probability_history,
            'mean_returns': self.mean_returns, 'controllers': self.names})

    def _load_checkpoint(self):
        path = self.cfg.checkpoint_path
        if not os.path.exists(path):
            self.get_logger().info(f'resume: no checkpoint at {path} yet, starting afresh')
            return
        try:
            with open(path) as f:
                ck = json.load(f)
            if ck['controllers'] != self.names:
                raise ValueError(f"checkpoint controllers {ck['controllers']} differ from {self.names}")
            self.learner.load_state_dict(ck['learner'])
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise ValueError(f'cannot resume from checkpoint {path}: {exc}') from None
        self.episodes, self.ticks = ck['episodes'], ck['ticks']
        self.theta_history, self.probability_history = ck['theta_history'], ck['probability_history']
        self.mean_returns = ck['mean_returns']
        self.get_logger().info(f'resumed from {path} at update {self.learner.iteration}')

    def write_result(self):
        if self.cfg.result_path:
            atomic_write_json(self.cfg.result_path, self.result())

    def _finish(self):
        self.phase = 'finished'
        self.write_result()
        self._publish_diagnostics()  # the final state, for whoever watches /diagnostics
        self.get_logger().info(f'finished {self.learner.iteration} updates: probabilities '
                               f'{np.array2string(self.learner.probabilities, precision=4)}')
        if not self.done.done():
            self.done.set_result(True)

    def _fatal(self, message, code: int = 3):
        """Stop: 2 for a configuration / wiring error, 3 for a fault of the graph (plant, reset)."""
        self.get_logger().error(message)
        self.exit_code = code
        self.phase = 'failed'
        self.write_result()
        self._publish_diagnostics()
        if not self.done.done():
            self.done.set_result(False)


def _typed(key, name):
    try:
        return message_class(name)
    except ValueError as exc:
        raise ValueError(f'parameter {key!r}: {exc}') from None


def _check_params_files(argv) -> None:
    """Every ``--params-file`` is readable YAML (rcl would only say "Couldn't parse params file")."""
    argv = list(argv)
    for i, a in enumerate(argv[:-1]):
        if a == '--params-file':
            path = argv[i + 1]
            try:
                with open(path) as f:
                    yaml.safe_load(f)
            except OSError as exc:
                raise ValueError(f'cannot read the parameters file {path}: {exc.strerror}') from None
            except yaml.YAMLError as exc:
                mark = getattr(exc, 'problem_mark', None)
                where = f' at line {mark.line + 1}, column {mark.column + 1}' if mark is not None else ''
                raise ValueError(f'the parameters file {path} is not valid YAML: '
                                 f"{getattr(exc, 'problem', None) or exc}{where}") from None


def main(args=None):
    try:
        _check_params_files(sys.argv if args is None else args)
        rclpy.init(args=args)
    except ValueError as exc:
        fail('mixer', str(exc))
    except Exception as exc:  # noqa: BLE001 - rcl's argument errors (RCLError)
        fail('mixer', f'cannot start with these arguments: {str(exc).splitlines()[0]}')
    try:
        node = MixerNode()
    except (ValueError, ParameterException) as exc:
        fail('mixer', str(exc))
    t0 = time.monotonic()
    try:
        spin([node], node.executor_kind, until=node.done)
    finally:
        if node.phase not in ('finished', 'failed'):
            node.write_result()  # interrupted: keep what was learned
        node.get_logger().info(f'mixer stopped after {time.monotonic() - t0:.1f} s, {node.ticks} ticks')
        node.destroy_node()
        rclpy.try_shutdown()
    sys.exit(node.exit_code)


if __name__ == '__main__':
    main()
