"""The simulator node shared by every plant: a numpy BatchPlant of batch size 1 behind the lockstep protocol.

Topics and service, relative to the node's namespace (not to its name: ``-r __node:=sim`` keeps
the graph connected; see docs/design.md):

* publishes ``plant/state`` (sensor_msgs/JointState, stamped with sim time), ``plant/reward``
  (JointState name=[reward, terminated], stamped with the state the step started from) and
  ``/clock`` (rosgraph_msgs/Clock) every tick, and ``plant/admissible`` once, latched
  (std_msgs/String, the JSON of :func:`improper_mixer.plants.admissible_commands` plus
  ``plant``, ``command_type`` and ``encoding``: the commands the plant accepts);
* subscribes ``plant/command`` (the plant's command type in :mod:`improper_mixer.plants`:
  WrenchStamped for the cartpole, JointState for the queues);
* serves ``plant/reset`` (std_srvs/Trigger): the k-th reset (k = 0, 1, ...) starts block k of the
  plant stream ``EpisodeStream(seed, PLANT, stride)``, draws the start noise, resets the model
  (``episodes=[k]``), advances sim time by ``dt``, publishes /clock and the new state and answers
  ``episode=<k> stamp_ns=<int>``;
* serves ``plant/reset_episode`` (rcl_interfaces/srv/SetParameters, the standard service that
  carries typed values): the same reset for a given episode, the integer parameter ``episode``
  (and optionally ``noise_block``, default the episode): block ``noise_block`` of the plant stream,
  ``episodes=[episode]`` for the model. A mixer that knows its episode's place in the run (a fleet
  group, or a replay) calls this one, so the noise depends on the episode and not on how many resets
  this plant has seen. The answer is ``results[0]``: ``successful`` and ``reason`` =
  ``episode=<k> stamp_ns=<int>``.

Lockstep (``mode: lockstep``): one step per command whose header.stamp equals the current
state's stamp; commands for any other stamp are ignored (counted). Real time (``mode: realtime``):
a wall timer at ``rate`` Hz steps with the latest command; with none, or one more than
``stale_ticks`` ticks old, the plant's neutral action is applied. Non-finite or malformed
commands are rejected, and so are finite commands the model does not accept (a service vector
[1, 1] with one server: :func:`improper_mixer.plants.command_problem`); each is counted (the
stats line), warned about at most once per 5 s, and the neutral action applied in its place
(lockstep: the step still happens, so the loop does not stall). No command kills the plant.

One plant per topic: until its first reset the node watches ``plant/state`` for other
publishers (the graph's count, on a 0.1 s steady timer, and at the first reset); another plant there (a second run, a
node started by hand) is an error and the node exits with code 2, naming it. Limits: after the
first reset it no longer watches (a plant that appears later sees this one and refuses itself,
so the running one goes on); two plants started together both refuse; a plant killed moments
before is on the graph until its DDS lease expires, so a replacement started at once refuses
too (``exclusive: false`` turns the check off); a publisher that is not a plant (a test probe,
a replay) counts as one.

Parameters are declared, each with a description (``ros2 param describe``): the generic ones
below and the plant's own (its registry entry's ``defaults`` and ``parameters``). Only ``rate``
and ``stale_ticks`` in real-time mode may change while the node runs (``ros2 param set``); the
rest are read-only. A key set for this node that it does not declare is refused, naming the
closest one; a ``-p`` beats the parameters files.

Before the first reset the node publishes nothing but ``plant/admissible``: sim time starts at 0
and the first state (stamp = dt) comes with the first reset. Steps taken in real-time mode
before a reset are skipped.

The physics is the model's own ``step``: the same noise, the same function, so an offline batch
and this node produce the same numbers bit for bit.
"""
from __future__ import annotations

import json
import sys
import time

import numpy as np
from rcl_interfaces.msg import ParameterType, SetParametersResult
from rcl_interfaces.srv import SetParameters
from rclpy.clock import Clock as RosClock
from rclpy.clock import ClockType
from rclpy.node import Node
from rclpy.task import Future
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from std_srvs.srv import Trigger

from improper_mixer import plants
from improper_mixer.cdr import STAMP as _STAMP
from improper_mixer.plant import noise_stride
from improper_mixer.ros_util import check_node_parameters, section_node_names, with_cli_overrides
from improper_mixer.streams import PLANT, EpisodeStream

from .node_common import (CLOCK_QOS, LATCHED_QOS, STREAM_QOS, JointStatePacker, ParameterEntry, StateCodec,
                          command_codec, declare_entries, entries_from_spec, pack_clock, run_node)

__all__ = ['SimNode', 'main', 'STATE_TOPIC', 'REWARD_TOPIC', 'COMMAND_TOPIC', 'RESET_SERVICE', 'ADMISSIBLE_TOPIC',
           'GENERIC_PARAMETERS']

STATE_TOPIC = 'plant/state'
REWARD_TOPIC = 'plant/reward'
COMMAND_TOPIC = 'plant/command'
RESET_SERVICE = 'plant/reset'
RESET_EPISODE_SERVICE = 'plant/reset_episode'
ADMISSIBLE_TOPIC = 'plant/admissible'
#: How a command message carries the action row, by command type (``encoding`` in plant/admissible).
ENCODINGS = {'sensor_msgs/msg/JointState': 'position', 'geometry_msgs/msg/WrenchStamped': 'wrench.force.x'}

_BIG = 1 << 31
#: s a plant that refused to run stays on the graph before it exits (so that a second plant
#: started with it sees it and refuses too)
REFUSED_LINGER_S = 2.0


def GENERIC_PARAMETERS(default_plant: str) -> list:  # noqa: N802 - a table, built per default plant
    """The simulator's own parameters (the plant's come from its registry entry)."""
    return [
        ParameterEntry('plant', default_plant, 'the registered plant to simulate (improper_mixer.plants)'),
        ParameterEntry('plant_module', '', "module that registers the plant, imported first; '' = none"),
        ParameterEntry('seed', 0, "the run's seed: the plant stream's noise blocks", range=(0, _BIG)),
        ParameterEntry('episode_length', 30, 'ticks per episode (lt): the stride of the noise blocks',
                       range=(1, _BIG)),
        ParameterEntry('mode', 'lockstep', 'lockstep (one step per command for the current stamp) or realtime'),
        ParameterEntry('rate', 50.0, 'realtime mode: steps per second (> 0); settable while running in realtime',
                       range=(0.0, float('inf'))),
        ParameterEntry('dt', 0.0, "sim seconds per tick; 0 = the plant's own", range=(0.0, float('inf'))),
        ParameterEntry('stale_ticks', 2, 'realtime mode: a command older than this many ticks is not applied '
                       '(the neutral action is); settable while running in realtime', range=(0, _BIG)),
        ParameterEntry('exclusive', True, 'refuse to run (exit 2) when another node publishes on plant/state '
                       'before the first reset'),
    ]


class SimNode(Node):
    """A plant model behind the lockstep protocol.

    Parameters (ROS): ``plant`` (a plant of :mod:`improper_mixer.plants`: cartpole, two_queues,
    path_graph, ...), ``plant_module`` (optional: the module that registers it) and the model's
    own (the spec's ``defaults``), ``seed``, ``episode_length``, ``mode`` (lockstep | realtime),
    ``rate`` (Hz, real time), ``dt`` (sim seconds per tick; 0: the plant's ``dt``),
    ``stale_ticks`` (real time: a command older than this many ticks is ignored), ``exclusive``.
    ``argv``: the process's arguments (their ``-p`` values beat every parameters file; unknown
    keys for this node are refused).
    """

    def __init__(self, node_name: str = 'plant', *, default_plant: str = 'two_queues', argv=None, **kwargs):
        argv = list(argv or [])
        kwargs = with_cli_overrides(kwargs, argv, node_name)
        super().__init__(node_name, **kwargs)
        try:
            self._configure(default_plant, argv)
        except BaseException:
            self.destroy_node()  # a node that cannot run lets go of DDS now (ros_util.fail)
            raise

    def _configure(self, default_plant, argv):
        generic = GENERIC_PARAMETERS(default_plant)
        params = declare_entries(self, generic[:2])
        self.kind = str(params['plant'])
        try:
            self.spec = plants.plant_spec(self.kind, params.get('plant_module') or None)
        except ValueError as exc:
            valid = ', '.join(sorted(n for n, s in plants.registered_plants().items() if s.executable))
            raise ValueError(f'parameter plant must be one of {valid}, got {self.kind!r} ({exc})') from None
        own = entries_from_spec(self.spec.defaults, self.spec.parameters, f'plant {self.kind}')
        clash = {e.name for e in own} & {e.name for e in generic}
        if clash:
            raise ValueError(f'plant {self.kind}: its parameters {sorted(clash)} clash with the simulator\'s')
        params.update(declare_entries(self, generic[2:]))
        params.update(declare_entries(self, own))
        check_node_parameters(self, argv)
        self.mode = str(params['mode'])
        if self.mode not in ('lockstep', 'realtime'):
            raise ValueError(f"parameter mode must be 'lockstep' or 'realtime', got {self.mode!r}")
        self.seed = int(params['seed'])
        self.episode_length = int(params['episode_length'])
        self.plant = self.spec.build(params)
        dt = float(params['dt']) or float(self.spec.dt)
        if not dt > 0:
            raise ValueError(f'parameter dt must be > 0, got {dt}')
        self.dt = dt
        self.dt_ns = int(round(dt * 1e9))
        self.rate = float(params['rate'])
        self.stale_ticks = int(params['stale_ticks'])
        self.stale_ns = self.stale_ticks * self.dt_ns
        self.stride = noise_stride(self.plant, self.episode_length)
        self.stream = EpisodeStream(self.seed, PLANT, self.stride)
        self.d0 = int(self.plant.start_noise_dim)
        self.d = int(self.plant.step_noise_dim)
        self.neutral = [float(x) for x in np.asarray(self.plant.neutral_action, dtype=np.float64).ravel()]
        self.action_dim = int(self.plant.action_dim)
        self.admissible = plants.admissible_commands(self.plant)
        self._admissible_seen = set()   # rows found admissible (a row's verdict never changes)
        if self.mode == 'realtime':  # the settable ones: applied by _on_parameters_set
            for name in ('rate', 'stale_ticks'):
                descriptor = self.describe_parameter(name)
                descriptor.read_only = False
                self.set_descriptor(name, descriptor)

        # Counters (the stats line at shutdown; also read by tests through the node object).
        self.resets = 0
        self.steps = 0
        self.ignored = 0
        self.rejected = 0
        self.inadmissible = 0
        self.neutral_steps = 0
        self.exit_code = 0
        self.refused = False
        self.done = Future()

        # Sim time: the current state's stamp (also as the 8 raw CDR bytes commands carry).
        self.t_ns = 0
        self.sec = 0
        self.nsec = 0
        self.stamp = _STAMP.pack(0, 0)
        self.started = False
        self.terminated = False

        # Messages are written and read serialized (building message objects would cost more
        # Python time than the tick itself; docs/design.md); the layouts are fixed once here.
        self.codec = StateCodec.for_plant(self.spec, int(self.plant.state_dim))
        self.reward_packer = JointStatePacker(['reward', 'terminated'], 2)
        self.cmd_codec = command_codec(self.spec.command_type, self.action_dim)
        self.command_type = self.cmd_codec.type_name

        self.state_pub = self.create_publisher(JointState, STATE_TOPIC, STREAM_QOS)
        self.reward_pub = self.create_publisher(JointState, REWARD_TOPIC, STREAM_QOS)
        self.clock_pub = self.create_publisher(Clock, '/clock', CLOCK_QOS)
        self.admissible_pub = self.create_publisher(String, ADMISSIBLE_TOPIC, LATCHED_QOS)
        self.command_sub = self.create_subscription(self.cmd_codec.msg_class, COMMAND_TOPIC, self._on_command,
                                                    STREAM_QOS, raw=True)
        self.reset_srv = self.create_service(Trigger, RESET_SERVICE, self._on_reset)
        self.reset_episode_srv = self.create_service(SetParameters, RESET_EPISODE_SERVICE, self._on_reset_episode)
        self.admissible_pub.publish(String(data=self.admissible_json()))
        # one plant per topic until the first reset: the graph's publishers of plant/state, looked
        # at on a 0.1 s steady timer (a watch subscription with matched events is not used: the
        # EventsExecutor can hold an event of it after it is destroyed, and then crashes on it)
        self._watching = bool(params['exclusive'])
        self._suspected_ns = None
        self._watch_timer = self.create_timer(0.1, self._check_exclusive,
                                              clock=RosClock(clock_type=ClockType.STEADY_TIME))
        self.latest = None          # real time: (stamp_ns, action list or None) of the newest command
        self.timer = None
        if self.mode == 'realtime':
            if not self.rate > 0:
                raise ValueError(f'parameter rate must be > 0 in real-time mode, got {self.rate}')
            self.timer = self.create_timer(1.0 / self.rate, self._on_timer)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.add_post_set_parameters_callback(self._on_parameters_set)
        name = self.get_name()
        if name != 'plant' and 'plant' in section_node_names(argv) and name not in section_node_names(argv):
            self.get_logger().warning(
                f"this node is named {name!r}: the parameters files' sections for 'plant' do not apply to it "
                f'(rcl matches sections by node name); its topics stay {self.resolve_topic_name(STATE_TOPIC)}, ...')
        self.get_logger().info(
            f'{self.kind} plant, {self.mode}, seed={self.seed}, episode_length={self.episode_length}, '
            f'dt={self.dt}, noise stride={self.stride}, command type {self.command_type}, '
            f'state on {self.state_pub.topic_name}')

    def admissible_json(self) -> str:
        """What ``plant/admissible`` carries: the plant's admissible commands
        (:func:`improper_mixer.plants.admissible_commands`) with ``plant``, ``command_type`` and
        ``encoding`` (how a command message carries the action row)."""
        return json.dumps({'plant': self.kind, 'command_type': self.command_type,
                           'encoding': ENCODINGS.get(self.command_type, ''), **self.admissible}, sort_keys=True)

    # -- parameters ---------------------------------------------------------------------------
    def _on_set_parameters(self, params) -> SetParametersResult:
        """``ros2 param set``: rclpy has refused the read-only ones; ``rate`` and ``stale_ticks``
        (real time) are checked here and applied by :meth:`_on_parameters_set`."""
        for p in params:
            if p.name == 'rate' and not (isinstance(p.value, float) and p.value > 0):
                return SetParametersResult(successful=False, reason=f'rate must be a number > 0, got {p.value!r}')
            if p.name == 'stale_ticks' and not (isinstance(p.value, int) and p.value >= 0):
                return SetParametersResult(successful=False,
                                           reason=f'stale_ticks must be an integer >= 0, got {p.value!r}')
        return SetParametersResult(successful=True)

    def _on_parameters_set(self, params) -> None:
        for p in params:
            if p.name == 'rate' and self.timer is not None:
                self.rate = float(p.value)
                self.destroy_timer(self.timer)
                self.timer = self.create_timer(1.0 / self.rate, self._on_timer)
                self.get_logger().info(f'rate set to {self.rate} Hz')
            elif p.name == 'stale_ticks':
                self.stale_ticks = int(p.value)
                self.stale_ns = self.stale_ticks * self.dt_ns
                self.get_logger().info(f'stale_ticks set to {self.stale_ticks}')

    # -- one plant per topic ------------------------------------------------------------------
    def _check_exclusive(self) -> None:
        """Ours is one publisher on plant/state; any other is a second plant, and mixing two
        plants' states would be learning from both. Its name is reported once the graph knows it
        (discovery names a node a little after its endpoints), or after 2 s without it."""
        if not self._watching or self.refused:
            return
        now = time.monotonic_ns()
        if self._suspected_ns is None:
            if self.count_publishers(self.state_pub.topic_name) <= 1:
                return
            self._suspected_ns = now
        topic = self.state_pub.topic_name
        own = self.get_fully_qualified_name()
        infos = self.get_publishers_info_by_topic(topic)
        others = sorted({f"{i.node_namespace.rstrip('/')}/{i.node_name}" for i in infos} - {own})
        unknown = [o for o in others if '_NODE_NAME_UNKNOWN_' in o]
        if (unknown or not others) and now - self._suspected_ns < 2_000_000_000:
            return
        who = ', '.join(o for o in others if o not in unknown) or 'a node not yet named on the graph'
        self._refuse(f'another publisher on {topic} ({who}): a second plant on these topics would mix its '
                     'states with this one; stop it, use another namespace or ROS_DOMAIN_ID (or set exclusive: false)')

    def _refuse(self, message: str) -> None:
        """Exit with code 2, after staying on the graph for :data:`REFUSED_LINGER_S`: a plant
        started at the same moment then sees this one too and refuses as well."""
        print(f'[{self.get_name()}] error: {message}', file=sys.stderr, flush=True)
        self.exit_code = 2
        self.refused = True
        self._linger = self.create_timer(REFUSED_LINGER_S, lambda: self.done.done() or self.done.set_result(False),
                                         clock=RosClock(clock_type=ClockType.STEADY_TIME))

    def _stop_watching(self) -> None:
        self._watching = False  # the timer stays (destroying it from a callback is not safe here) but idles

    # -- time and publishing -------------------------------------------------------------------
    def _advance(self) -> None:
        self.t_ns += self.dt_ns
        self.sec, self.nsec = divmod(self.t_ns, 1_000_000_000)
        self.stamp = _STAMP.pack(self.sec, self.nsec)
        self.clock_pub.publish(pack_clock(self.sec, self.nsec))

    def _publish_state(self, row) -> None:
        self.state_pub.publish(self.codec.pack(self.sec, self.nsec, row))

    # -- reset --------------------------------------------------------------------------------
    def _refuses(self) -> bool:
        if self._watching and self.count_publishers(self.state_pub.topic_name) > 1:
            self._suspected_ns = 0  # no more waiting for the other's name: refuse now
            self._check_exclusive()
        return self.refused

    def _reset_to(self, episode: int, block: int) -> str:
        """Start ``episode`` from block ``block`` of the plant stream; the answer's text."""
        self._stop_watching()
        self.stream.start(block)
        noise = self.stream.draw(self.d0).reshape(1, self.d0)
        states = self.plant.reset(noise, episodes=np.array([episode], dtype=np.int64))
        self.resets += 1
        self.started = True
        self.terminated = False
        self.latest = None
        self._advance()
        self._publish_state(states[0])
        return f'episode={episode} stamp_ns={self.t_ns}'

    def _on_reset(self, request, response):
        if self._refuses():  # refused to run: answer nothing the mixer could take for a state
            response.success, response.message = False, 'this plant refused to run (another plant on its topics)'
            return response
        k = self.resets
        response.message = self._reset_to(k, k)
        response.success = True
        return response

    def _on_reset_episode(self, request, response):
        result = SetParametersResult(successful=False)
        response.results = [result]
        if self._refuses():
            result.reason = 'this plant refused to run (another plant on its topics)'
            return response
        values = {}
        for p in request.parameters:
            if p.value.type != ParameterType.PARAMETER_INTEGER:
                result.reason = f'parameter {p.name!r} must be an integer'
                return response
            values[p.name] = int(p.value.integer_value)
        unknown = sorted(set(values) - {'episode', 'noise_block'})
        if unknown or 'episode' not in values:
            result.reason = f"expected the integer parameter 'episode' (and optionally 'noise_block'), got {sorted(values)}"
            return response
        episode, block = values['episode'], values.get('noise_block', values['episode'])
        if episode < 0 or block < 0:
            result.reason = f'episode and noise_block must be >= 0, got {episode}, {block}'
            return response
        result.reason = self._reset_to(episode, block)
        result.successful = True
        return response

    # -- stepping -----------------------------------------------------------------------------
    def _on_command(self, buf) -> None:
        stamp, action, empty = self.cmd_codec.parse(buf)
        lockstep = self.mode == 'lockstep'
        if lockstep and (not self.started or stamp != self.stamp):
            self.ignored += 1
            return
        if action is not None:
            key = tuple(action)
            if key not in self._admissible_seen:  # the queues' few 0/1 rows are checked once each
                problem = plants.command_problem(self.admissible, action)
                if problem:
                    self._reject_inadmissible(action, problem)
                    action = None
                elif len(self._admissible_seen) < 4096:
                    self._admissible_seen.add(key)
        elif not empty:  # empty: the mixer's safe command, a default message (no service, no force)
            self._reject()
        if not lockstep:
            sec, nsec = _STAMP.unpack(stamp)
            self.latest = (sec * 1_000_000_000 + nsec, action)
            return
        if action is None:
            if empty:
                self.neutral_steps += 1
            action = self.neutral
        self._step(action)

    def _on_timer(self) -> None:
        if not self.started:
            return
        latest = self.latest
        if latest is None or latest[1] is None or self.t_ns - latest[0] > self.stale_ns or latest[0] > self.t_ns:
            self.neutral_steps += 1
            action = self.neutral
        else:
            action = latest[1]
        self._step(action)

    def _reject(self) -> None:
        self.rejected += 1
        self.get_logger().warning(f'rejected a non-finite or malformed command ({self.rejected} so far); '
                                  'applying the neutral action', throttle_duration_sec=5.0)

    def _reject_inadmissible(self, action, problem) -> None:
        self.inadmissible += 1
        self.get_logger().warning(f'rejected an inadmissible command {action} ({problem}; {self.inadmissible} so '
                                  'far); applying the neutral action', throttle_duration_sec=5.0)

    def _step(self, action) -> None:
        noise = self.stream.draw(self.d).reshape(1, self.d)
        try:
            states, rewards, terminated = self.plant.step(np.array([action], dtype=np.float64), noise)
        except ValueError as exc:  # the model refused what its admissible_commands let through
            self._reject_inadmissible(action, str(exc))
            states, rewards, terminated = self.plant.step(np.array([self.neutral], dtype=np.float64), noise)
        self.steps += 1
        term = bool(terminated[0])
        self.terminated = term
        self.reward_pub.publish(self.reward_packer.pack(self.sec, self.nsec, (float(rewards[0]), 1.0 if term else 0.0)))
        self._advance()
        self._publish_state(states[0])

    def stats(self) -> dict:
        return {'resets': self.resets, 'steps': self.steps, 'ignored_commands': self.ignored,
                'rejected_commands': self.rejected, 'inadmissible_commands': self.inadmissible,
                'neutral_steps': self.neutral_steps}

    def close(self) -> None:
        text = 'plant stats: ' + ', '.join(f'{k}={v}' for k, v in self.stats().items())
        if self.context.ok():
            self.get_logger().info(text)
        else:  # after SIGINT the context is gone and /rosout with it
            print(f'[{self.get_fully_qualified_name()}] {text}', file=sys.stderr, flush=True)


def main(args=None, default_plant: str = 'two_queues') -> int:
    return run_node(lambda argv: SimNode(default_plant=default_plant, argv=argv), args, 'plant')
