"""The simulator node shared by every plant: a numpy BatchPlant of batch size 1 behind the lockstep protocol.

Topics and service (relative, so a scenario runs in its namespace; see docs/design.md):

* publishes ``~/state`` (sensor_msgs/JointState, stamped with sim time), ``~/reward``
  (JointState name=[reward, terminated], stamped with the state the step started from) and
  ``/clock`` (rosgraph_msgs/Clock) every tick;
* subscribes ``~/command`` (the plant's command type in :mod:`improper_mixer.plants`:
  WrenchStamped for the cartpole, JointState for the queues);
* serves ``~/reset`` (std_srvs/Trigger): the k-th reset (k = 0, 1, ...) starts block k of the
  plant stream ``EpisodeStream(seed, PLANT, stride)``, draws the start noise, resets the model
  (``episodes=[k]``), advances sim time by ``dt``, publishes /clock and the new state and answers
  ``episode=<k> stamp_ns=<int>``.

Lockstep (``mode: lockstep``): one step per command whose header.stamp equals the current
state's stamp; commands for any other stamp are ignored (counted). Real time (``mode: realtime``):
a wall timer at ``rate`` Hz steps with the latest command; with none, or one more than
``stale_ticks`` ticks old, the plant's neutral action is applied. Non-finite or malformed
commands are rejected (counted, warned about at most once per 5 s) and the neutral action applied
in their place (lockstep: the step still happens, so the loop does not stall).

Before the first reset the node publishes nothing: sim time starts at 0 and the first state
(stamp = dt) comes with the first reset. Steps taken in real-time mode before a reset are skipped.

The physics is the model's own ``step``: the same noise, the same function, so an offline batch
and this node produce the same numbers bit for bit.
"""
from __future__ import annotations

import sys

import numpy as np
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from improper_mixer import plants
from improper_mixer.cdr import STAMP as _STAMP
from improper_mixer.plant import noise_stride
from improper_mixer.streams import PLANT, EpisodeStream

from .node_common import (CLOCK_QOS, STREAM_QOS, JointStatePacker, StateCodec, command_codec, declare_defaults,
                          pack_clock, parameters_dict, run_node)

__all__ = ['SimNode', 'main']


class SimNode(Node):
    """A plant model behind the lockstep protocol.

    Parameters (ROS): ``plant`` (a plant of :mod:`improper_mixer.plants`: cartpole, two_queues,
    path_graph, ...), ``plant_module`` (optional: the module that registers it) and the model's
    own (the spec's ``build`` and ``defaults``), ``seed``, ``episode_length``, ``mode`` (lockstep
    | realtime), ``rate`` (Hz, real time), ``dt`` (sim seconds per tick; 0: the plant's
    ``dt``), ``stale_ticks`` (real time: a command older than this many ticks is ignored).
    """

    def __init__(self, node_name: str = 'plant', *, default_plant: str = 'two_queues', **kwargs):
        kwargs.setdefault('allow_undeclared_parameters', True)
        kwargs.setdefault('automatically_declare_parameters_from_overrides', True)
        super().__init__(node_name, **kwargs)
        declare_defaults(self, {'plant': default_plant, 'seed': 0, 'episode_length': 30, 'mode': 'lockstep',
                                'rate': 50.0, 'dt': 0.0, 'stale_ticks': 2})
        params = parameters_dict(self)
        self.kind = str(params['plant'])
        try:
            self.spec = plants.plant_spec(self.kind, params.get('plant_module') or None)
        except ValueError as exc:
            valid = ', '.join(sorted(n for n, s in plants.registered_plants().items() if s.executable))
            raise ValueError(f'parameter plant must be one of {valid}, got {self.kind!r} ({exc})') from None
        declare_defaults(self, dict(self.spec.defaults))
        params = parameters_dict(self)
        self.mode = str(params['mode'])
        if self.mode not in ('lockstep', 'realtime'):
            raise ValueError(f"parameter mode must be 'lockstep' or 'realtime', got {self.mode!r}")
        self.seed = int(params['seed'])
        self.episode_length = int(params['episode_length'])
        if self.episode_length < 1:
            raise ValueError(f'parameter episode_length must be >= 1, got {self.episode_length}')
        self.plant = self.spec.build(params)
        dt = float(params['dt']) or float(self.spec.dt)
        if not dt > 0:
            raise ValueError(f'parameter dt must be > 0, got {dt}')
        self.dt = dt
        self.dt_ns = int(round(dt * 1e9))
        self.rate = float(params['rate'])
        self.stale_ns = int(params['stale_ticks']) * self.dt_ns
        self.stride = noise_stride(self.plant, self.episode_length)
        self.stream = EpisodeStream(self.seed, PLANT, self.stride)
        self.d0 = int(self.plant.start_noise_dim)
        self.d = int(self.plant.step_noise_dim)
        self.neutral = [float(x) for x in np.asarray(self.plant.neutral_action, dtype=np.float64).ravel()]
        self.action_dim = int(self.plant.action_dim)

        # Counters (logged at shutdown; also useful to tests through the node object).
        self.resets = 0
        self.steps = 0
        self.ignored = 0
        self.rejected = 0
        self.neutral_steps = 0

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

        self.state_pub = self.create_publisher(JointState, '~/state', STREAM_QOS)
        self.reward_pub = self.create_publisher(JointState, '~/reward', STREAM_QOS)
        self.clock_pub = self.create_publisher(Clock, '/clock', CLOCK_QOS)
        self.command_sub = self.create_subscription(self.cmd_codec.msg_class, '~/command', self._on_command,
                                                    STREAM_QOS, raw=True)
        self.reset_srv = self.create_service(Trigger, '~/reset', self._on_reset)
        self.latest = None          # real time: (stamp_ns, action list) of the newest command
        self.timer = None
        if self.mode == 'realtime':
            if not self.rate > 0:
                raise ValueError(f'parameter rate must be > 0 in real-time mode, got {self.rate}')
            self.timer = self.create_timer(1.0 / self.rate, self._on_timer)
        self.get_logger().info(
            f'{self.kind} plant, {self.mode}, seed={self.seed}, episode_length={self.episode_length}, '
            f'dt={self.dt}, noise stride={self.stride}, command type {self.command_type}')

    # -- time and publishing -------------------------------------------------------------------
    def _advance(self) -> None:
        self.t_ns += self.dt_ns
        self.sec, self.nsec = divmod(self.t_ns, 1_000_000_000)
        self.stamp = _STAMP.pack(self.sec, self.nsec)
        self.clock_pub.publish(pack_clock(self.sec, self.nsec))

    def _publish_state(self, row) -> None:
        self.state_pub.publish(self.codec.pack(self.sec, self.nsec, row))

    # -- reset --------------------------------------------------------------------------------
    def _on_reset(self, request, response):
        k = self.resets
        self.stream.start(k)
        noise = self.stream.draw(self.d0).reshape(1, self.d0)
        states = self.plant.reset(noise, episodes=np.array([k], dtype=np.int64))
        self.resets = k + 1
        self.started = True
        self.terminated = False
        self.latest = None
        self._advance()
        self._publish_state(states[0])
        response.success = True
        response.message = f'episode={k} stamp_ns={self.t_ns}'
        return response

    # -- stepping -----------------------------------------------------------------------------
    def _on_command(self, buf) -> None:
        stamp, action, empty = self.cmd_codec.parse(buf)
        if self.mode == 'realtime':
            if action is None and not empty:
                self._reject()
            else:
                sec, nsec = _STAMP.unpack(stamp)
                self.latest = (sec * 1_000_000_000 + nsec, action)
            return
        if not self.started or stamp != self.stamp:
            self.ignored += 1
            return
        if action is None:
            if empty:  # the mixer's safe command: a default message, no service / zero force
                self.neutral_steps += 1
            else:
                self._reject()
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

    def _step(self, action) -> None:
        noise = self.stream.draw(self.d).reshape(1, self.d)
        states, rewards, terminated = self.plant.step(np.array([action], dtype=np.float64), noise)
        self.steps += 1
        term = bool(terminated[0])
        self.terminated = term
        self.reward_pub.publish(self.reward_packer.pack(self.sec, self.nsec, (float(rewards[0]), 1.0 if term else 0.0)))
        self._advance()
        self._publish_state(states[0])

    def stats(self) -> dict:
        return {'resets': self.resets, 'steps': self.steps, 'ignored_commands': self.ignored,
                'rejected_commands': self.rejected, 'neutral_steps': self.neutral_steps}

    def close(self) -> None:
        text = 'plant stats: ' + ', '.join(f'{k}={v}' for k, v in self.stats().items())
        if self.context.ok():
            self.get_logger().info(text)
        else:  # after SIGINT the context is gone and /rosout with it
            print(f'[{self.get_fully_qualified_name()}] {text}', file=sys.stderr, flush=True)


def main(args=None, default_plant: str = 'two_queues') -> int:
    return run_node(lambda: SimNode(default_plant=default_plant), args)
