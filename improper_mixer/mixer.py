"""The mixer's protocol as a pure state machine: events in, effects out (no ROS here).

Every tick the mixer draws controller m ~ softmax(theta) of the learner's plan (the improper
policy: one independent draw per tick, Sec. 3 of the paper), forwards controller m's command for
*this* tick, accumulates the discounted return, and at the end of an episode tells the learner and
resets the plant. :class:`Mixer` is that logic, driven by events and acting through an
:class:`Effects` sink; :class:`improper_mixer.mixer_node.MixerNode` only turns messages into events
and effects into messages. Time comes from injected clocks, so the fault logic is tested with a
fake clock (test/test_mixer.py).

Events
    :meth:`Mixer.start` (the graph is up), :meth:`~Mixer.on_state`, :meth:`~Mixer.on_command`,
    :meth:`~Mixer.on_reward`, :meth:`~Mixer.on_reset_done`, :meth:`~Mixer.on_lock`,
    :meth:`~Mixer.on_timer` (the 20 ms watchdog, steady clock), :meth:`~Mixer.on_realtime_tick`
    (``mode: realtime``, at ``rate`` Hz on the node clock), :meth:`~Mixer.fail` (a wiring error
    found by the node).
Effects (:class:`Effects`)
    forward the bytes of input i, send the safe command, resend, call reset, publish selected /
    probabilities / progress / diagnostics, save a checkpoint, write the result, log, finished.

Phases (:class:`Phase`; the allowed transitions are :data:`TRANSITIONS`, checked on every change)::

    WAITING   --start-->            RESETTING (RUNNING without a reset service; FINISHED if resumed done)
                                    | IDLE (a fleet group with no plan yet)
    IDLE      --a plan came-->      RESETTING | RUNNING   (fleet groups only: waiting for the
              --learner gone-->     RESETTING | RUNNING   learner's next plan; orphaned: the
                                                          last theta, nothing told)
    RESETTING --reset answered-->   RUNNING
    RESETTING --refused/no answer-> RESETTING (retry) | FAILED (reset_retries exhausted)
    RUNNING   --episode over-->     RESETTING | RUNNING (next episode) | FINISHED (iterations reached)
    RUNNING   --reset answered, no state--> RESETTING
    RUNNING   --no controller live-->       STALLED
    RUNNING   --the plant moved without the mixer's command (reset from outside)--> RESETTING
              (the episode is dropped, not told, and replayed) | PAUSED (a storm of such moves)
    PAUSED    --PAUSE_S later-->    RESETTING | RUNNING (replayed)
    RUNNING, RESETTING, STALLED, PAUSED --lock true or dead-man--> LOCKED
    LOCKED    --unlock-->           RESETTING | RUNNING (the interrupted episode is replayed)
    STALLED   --a valid command-->  RESETTING | RUNNING (replayed)
    any but FINISHED --plant timeout, reset failure, wiring error--> FAILED

Faults (fail safe, say what happened, lose no learning)
    Dead or stale controller: in lockstep a controller whose command for the tick has not come
    within its ``timeout`` (steady clock, from the state's arrival) is masked; the tick is redrawn
    among the live ones with softmax renormalised over them (:meth:`EpisodePlayer.reselect`), and
    the learner is told which controllers were available at every tick. A masked controller is
    live again with its next valid command. In realtime mode the timeout is the age of its latest
    command on the node clock.
    Bad commands (NaN/inf, beyond ``command_limit``, in any float field) are never forwarded:
    counted, the controller is WARN while its latest command is bad, the tick is redrawn.
    No controller live: the safe command (the node's default-constructed ``command_type``) stamped
    with the newest state, at most every watchdog period, learning paused; the first valid
    command replays the interrupted episode from its start (same plan).
    Lock: ``lock_topic`` true, or silent for ``lock_timeout`` (dead-man): safe commands only,
    learning paused, unlock replays the episode.
    Plant: nothing for ``plant_timeout`` s while waiting for it ends the run (exit code 3); a reset
    refused or unanswered within ``reset_timeout`` is retried ``reset_retries`` times; a forwarded
    command without its reward after :data:`RESEND_S` is sent again (the plant ignores repeats).
    Crash: the learner (with its history) is checkpointed after every update; resume continues.
"""
from __future__ import annotations

import enum
import json
import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from .config import MixerConfig
from .fleet import episode_of
from .learners import RolloutPlan
from .policy import cumulative, sample_index
from .rollout import accumulate_return
from .streams import SELECTION, EpisodeStream

__all__ = ['Phase', 'TRANSITIONS', 'DEPLOY_KEYS', 'JUMP_S', 'STORM_MOVES', 'PAUSE_S', 'InputState', 'Effects', 'Mixer', 'EpisodePlayer', 'RESEND_S',
           'WATCHDOG_S', 'OK', 'WARN', 'ERROR', 'command_values', 'command_is_valid', 'numbers_are_valid',
           'learner_report', 'learner_checkpoint', 'restore_learner']

# Lockstep: a forwarded command whose reward has not come after this long is published again
# (idempotent: the plant steps only on a command for its current state and ignores a repeat).
# Covers a command lost to discovery at start-up, before the plant's reader matched the mixer.
RESEND_S = 1.0
# The watchdog period (steady clock): the pace of safe commands while locked or stalled.
WATCHDOG_S = 0.02
# A state newer than the tick whose reward is awaited, with no reward for this long: the plant was
# moved from outside (a reset called by someone else). Long enough that a reward delayed by a loaded
# machine is not taken for one. That many moves within the window are a
# storm: the mixer pauses (safe commands) for PAUSE_S, then replays the episode.
JUMP_S = 3.0
STORM_MOVES, STORM_WINDOW_S, PAUSE_S = 3, 10.0, 5.0
# An input with more than one matched publisher (exclusive_inputs): a DDS writer numbers what it
# publishes 1, 2, 3, ..., so commands whose publication sequence numbers run on by exactly one come
# from one writer. A second live writer breaks the run at once (its numbers interleave); a dead one
# (a killed controller whose DDS participant has not yet timed out, ~20 s in Fast DDS) sends
# nothing and leaves the run whole. After this many commands in one run the input is forwarded again.
SINGLE_WRITER_RUN = 3
# Selection-stream keys of episodes played without learning (deploy): apart from the learner's.
DEPLOY_KEYS = 1 << 40
# Diagnostic levels, as diagnostic_msgs/DiagnosticStatus numbers them.
OK, WARN, ERROR = 0, 1, 2
_NS = 1_000_000_000


class Phase(enum.Enum):
    """Where the mixer is in its protocol (see the module docstring for the transitions)."""

    WAITING = 'waiting'       # the graph is not up yet
    RESETTING = 'resetting'   # a reset was called; its answer (and the episode's first state) is awaited
    RUNNING = 'running'       # playing an episode
    LOCKED = 'locked'         # the emergency lock or dead-man holds: safe commands, no learning
    STALLED = 'stalled'       # no controller is live: safe commands, no learning
    PAUSED = 'paused'         # the plant was moved from outside too often: safe commands, no learning
    IDLE = 'idle'             # a fleet group waiting for the learner's next plan
    FINISHED = 'finished'     # the configured iterations are done
    FAILED = 'failed'         # a fault ended the run (exit code 2 or 3)


_P = Phase
TRANSITIONS = {
    _P.WAITING: {_P.RESETTING, _P.RUNNING, _P.IDLE, _P.LOCKED, _P.FINISHED, _P.FAILED},
    _P.RESETTING: {_P.RESETTING, _P.RUNNING, _P.LOCKED, _P.FAILED},
    _P.RUNNING: {_P.RESETTING, _P.RUNNING, _P.IDLE, _P.STALLED, _P.PAUSED, _P.LOCKED, _P.FINISHED, _P.FAILED},
    _P.STALLED: {_P.RESETTING, _P.RUNNING, _P.IDLE, _P.LOCKED, _P.FAILED},
    _P.PAUSED: {_P.RESETTING, _P.RUNNING, _P.IDLE, _P.LOCKED, _P.FAILED},
    _P.LOCKED: {_P.RESETTING, _P.RUNNING, _P.IDLE, _P.FAILED},
    _P.IDLE: {_P.RESETTING, _P.RUNNING, _P.IDLE, _P.LOCKED, _P.FINISHED, _P.FAILED},
    _P.FINISHED: set(),
    _P.FAILED: set(),
}
_PAUSED = (_P.LOCKED, _P.STALLED, _P.PAUSED)


@dataclass
class InputState:
    """One base controller's input, the way twist_mux keeps one handle per input.

    ``latest`` is (stamp ns, payload) of its newest command, payload None if it was rejected.
    ``last_rx`` is the steady time of its newest valid command, ``last_rx_node`` the node-clock
    time (realtime freshness). ``masked`` says it missed a tick's deadline (lockstep).
    """

    name: str
    topic: str
    timeout: float
    latest: tuple | None = None
    received: int = 0
    selected: int = 0
    rejected: int = 0
    missed: int = 0
    last_rx: int | None = None
    last_rx_node: int | None = None
    reject_reason: str = ''
    masked: bool = False
    publishers: int = 1      # matched publishers when its latest command came
    intruded: int = 0        # commands not forwarded because it had more than one publisher
    last_seq: int | None = None   # publication sequence number of its latest command (None: unknown)
    writer_run: int = 0      # commands in a row whose sequence numbers ran on by one (one writer)
    interleaved: int = 0     # breaks of that run while it had more than one publisher
    first_state_replayed: bool = False   # an episode was replayed for it (Mixer._first_state_lost)

    def one_writer(self) -> bool:
        """With several publishers matched, whether one writer alone sends: its latest commands
        run on by one and no second writer has interleaved since the second publisher came."""
        return self.writer_run >= SINGLE_WRITER_RUN and self.interleaved < 2

    def status(self, now: int) -> tuple:
        """(level, message) for /diagnostics."""
        if self.publishers > 1 and self.one_writer():
            return WARN, (f'{self.publishers} publishers on {self.topic}, but its commands come from one writer '
                          '(a restarted controller whose old process DDS has not yet dropped?): forwarded')
        if self.publishers > 1:
            return ERROR, f'{self.publishers} publishers on {self.topic}: another node publishes as this controller'
        if self.masked:
            return ERROR, 'masked: missed its tick deadline'
        if self.reject_reason:
            return WARN, f'its latest command was rejected ({self.reject_reason})'
        if self.last_rx is None:
            return WARN, 'no command received yet'
        return OK, 'live'


class Effects(Protocol):
    """What the mixer asks of the world (the node publishes, calls, writes and logs)."""

    def forward(self, payload) -> None: """Publish a controller's command (its bytes) on the output."""
    def send_safe(self, stamp_ns: int) -> None: """Publish the safe command, stamped ``stamp_ns``."""
    def resend(self, payload, stamp_ns: int) -> None: """Publish this tick's command again (payload None: the safe one)."""
    def call_reset(self, request: int, episode: int | None = None) -> None:
        """Call the plant's reset (for run-wide episode ``episode`` when known); answer with ``on_reset_done(request, ...)``."""
    def publish_selected(self, index: int, stamp_ns: int) -> None: """This tick's controller."""
    def publish_probabilities(self, probabilities) -> None: """softmax(theta) after an update (latched)."""
    def publish_progress(self, iteration: int, episodes: int, mean_return: float, ticks: int) -> None: ...
    def publish_diagnostics(self) -> None: """Publish :meth:`Mixer.diagnostics` now."""
    def save_checkpoint(self, state: dict) -> None: """Write :meth:`Mixer.checkpoint` atomically."""
    def write_result(self, result: dict) -> None: """Write :meth:`Mixer.result`."""
    def log(self, level: str, text: str, throttle_s: float = 0.0, key: str | None = None) -> None:
        """level: info | warn | error; at most once per ``throttle_s`` per ``key`` (default: the text)."""
    def finished(self, ok: bool) -> None: """The run is over (FINISHED or FAILED)."""
    def foreign_types(self) -> str: """'' or what publishes on the plant's topics with another type."""


class Mixer:
    """The mixer's protocol (see the module docstring).

    Parameters
    ----------
    cfg : MixerConfig
    learner : object
        Met only through ask/tell: ``ask() -> RolloutPlan``, ``tell(returns, selections=,
        rewards=, sampled=, available=) -> UpdateRecord or None``, and for reports
        ``theta``, ``probabilities``, ``iteration``, ``history``, ``theta_history()``,
        ``probability_history()``, ``state_dict()`` / ``load_state_dict()``.
    effects : Effects
    clock : callable () -> int
        Steady time in ns (deadlines, timeouts, the dead-man).
    node_clock : callable () -> int
        The node's clock in ns (sim time under use_sim_time): realtime freshness and the safe
        command's stamp in realtime mode.
    """

    def __init__(self, cfg: MixerConfig, learner, effects: Effects, clock, node_clock=None):
        self.cfg = cfg
        self.names = list(cfg.controllers)
        self.m = len(self.names)
        self.lockstep = cfg.lockstep
        self.learner = learner
        self.out = effects
        self.clock = clock
        self.node_clock = node_clock or clock
        self.inputs = [InputState(i.name, i.topic, i.timeout) for i in cfg.inputs]
        self._timeout_ns = [int(i.timeout * _NS) for i in cfg.inputs]
        self.limit = cfg.command_limit if cfg.command_limit is not None else math.inf
        self.player = EpisodePlayer(self.m, cfg.episode_length, cfg.learner.gamma, cfg.learner.seed, cfg.dwell_ticks)
        self.phase = Phase.WAITING
        self.exit_code = 0
        self.ticks = 0
        self.episodes = 0
        self.safe_commands = 0
        self.plan = None             # the learner's plan of the episode to play (kept until told)
        self.reset_episode = None    # its run-wide episode number (the plant noise block), None in deploy
        self.remote = bool(getattr(learner, 'remote', False))  # a fleet group: the learner is elsewhere
        self.orphaned = False        # a fleet group whose learner is gone: the last theta, nothing told
        self.learning = cfg.learning
        self.frozen = False          # on_finish: freeze reached: mixing with the learned theta
        self.episode_learns = False  # the current episode's result goes to the learner
        self.deploy_episodes = 0
        # the tick: its state's stamp, the controller drawn for it, what was sent for it
        self.start_stamp = -1        # stamp of the episode's first state (from the reset's answer)
        self.tick_stamp = -1
        self.tick_t0 = 0
        self.selected = -1
        self.forwarded = False
        self.awaiting_reward = False
        self.pending_state = None    # a state that came while the tick's reward was awaited
        self.pending_t0 = 0
        self.outside_moves = 0       # times the plant moved without the mixer's command
        self.bad_rewards = 0         # non-finite rewards (their episodes were replayed)
        self.stall_t0 = 0
        self._moves = []             # steady times of the recent ones (storm detection)
        self.pause_until = 0
        self.last_state_stamp = -1
        self.answered_stamp = -1     # the newest state stamp a command (forwarded or safe) was sent for
        self.sent = None             # (payload or None for the safe command, stamp) of this tick
        self.sent_t0 = 0
        self.resends = 0
        self.last_plant_rx = None
        # reset calls
        self.reset_request = 0
        self.reset_attempts = 0
        self.reset_t0 = 0
        self.reset_failure = ''
        # lock
        self.locked = False
        self.last_lock_rx = None
        # realtime: rewards that arrived during the current mixer tick
        self.reward_acc = 0.0
        self.reward_term = False
        self.terminate_next = False
        # what the plant sent, for the plant-timeout message
        self.states_seen = self.rewards_seen = self.rewards_unmatched = 0

    # -- phase -----------------------------------------------------------------------------------
    def _enter(self, phase: Phase) -> None:
        if phase not in TRANSITIONS[self.phase]:
            raise RuntimeError(f'mixer: no transition {self.phase.name} -> {phase.name}')
        self.phase = phase

    @property
    def done(self) -> bool:
        return self.phase in (Phase.FINISHED, Phase.FAILED)

    # -- events ----------------------------------------------------------------------------------
    def start(self) -> None:
        """The graph is up: start learning (the first episode's reset)."""
        self.out.log('info', 'graph is up: starting to learn')
        self._start_episode()
        if not self.done:
            self._check_lock(self.clock())  # a dead-man lock holds from the start, before the reset answers

    def fail(self, message: str, code: int = 2) -> None:
        """End the run: 2 for a configuration or wiring error, 3 for a fault of the graph."""
        self._fatal(message, code)

    def on_state(self, stamp: int) -> None:
        """A plant state stamped ``stamp`` (ns) arrived."""
        self.last_plant_rx = self.clock()
        self.states_seen += 1
        if stamp > self.last_state_stamp:
            self.last_state_stamp = stamp
        if not self.lockstep:
            return
        phase = self.phase
        if phase is Phase.RESETTING:
            self.pending_state = stamp
        elif phase is not Phase.RUNNING or stamp < self.start_stamp or stamp <= self.tick_stamp:
            return  # paused phases answer the newest state with the safe command (on_timer)
        elif self.awaiting_reward:  # the next state overtook this tick's reward: wait for it
            if self.pending_state is None:
                self.pending_t0 = self.last_plant_rx
            self.pending_state = stamp
        elif self.tick_stamp >= 0 and not self.forwarded:
            self._moved_from_outside('a new state came before the tick was answered')
        else:
            self._begin_tick(stamp)

    def on_command(self, i: int, stamp: int, numbers, payload, publishers: int = 1, inadmissible: str = '',
                   seq: int | None = None) -> None:
        """Input ``i`` sent a command for the state stamped ``stamp``: ``numbers`` are its floats
        (validated here), ``payload`` what to forward (its bytes), ``publishers`` how many
        publishers its topic had matched when it came (more than one: maybe an intrusion),
        ``inadmissible`` why the plant would refuse it ('' if it would not: see the node's check
        against the plant's ``plant/admissible``), ``seq`` its writer's publication sequence number
        (None: unknown; then a second publisher blocks the input while it lasts)."""
        if self.done:
            return
        inp = self.inputs[i]
        publishers = max(1, publishers)   # 0: its publisher left after sending (a queued message)
        run_on = seq is not None and inp.last_seq is not None and seq == inp.last_seq + 1
        inp.writer_run = inp.writer_run + 1 if run_on else 0
        inp.last_seq = seq
        if publishers != inp.publishers:
            if publishers > 1:
                self.out.log('warn', f'{publishers} publishers on {inp.topic}, the input of {inp.name!r}: another '
                                     'node may publish as this controller'
                                     + (f'; its commands are forwarded only while they come from one writer '
                                        f'({SINGLE_WRITER_RUN} in a row, by their DDS sequence numbers)'
                                        if self.cfg.exclusive_inputs else ''))
            else:
                self.out.log('info', f'{inp.topic} has one publisher again')
            inp.publishers = publishers
        if publishers == 1:
            inp.interleaved = 0
        elif seq is not None and not run_on:
            # a restarted controller breaks the run once (its new writer starts again at 1); a
            # second live writer breaks it at its first command and the first writer at its next
            inp.interleaved += 1
            if inp.interleaved == 2:
                self.out.log('error', f'commands of two writers interleave on {inp.topic}, the input of '
                                      f'{inp.name!r}: another node publishes as this controller'
                                      + ('; not forwarded while it has more than one publisher'
                                         if self.cfg.exclusive_inputs else ''))
        if publishers > 1 and self.cfg.exclusive_inputs and not inp.one_writer():
            ok, reason = False, None   # which publisher sent it is unknown: never forwarded
            inp.intruded += 1
        else:
            ok, reason = numbers_are_valid(numbers, self.limit)
            if ok and inadmissible:
                ok, reason = False, f'inadmissible for the plant: {inadmissible}'
        if reason is None:
            inp.latest = (stamp, None)
        elif not ok:
            inp.rejected += 1
            inp.reject_reason = reason
            self.out.log('warn', f'rejected a command of {inp.name!r}: {reason}', 1.0, f'rejected {i}')
            inp.latest = (stamp, None)
        else:
            inp.latest = (stamp, payload)
            inp.reject_reason = ''
            inp.received += 1
            inp.last_rx = self.clock()
            if not self.lockstep:
                inp.last_rx_node = self.node_clock()
            if inp.masked:
                self.out.log('info', f'controller {inp.name!r} is back')
                inp.masked = False
            if self.phase is Phase.STALLED:
                self.out.log('info', f'controller {inp.name!r} is live again: replaying the interrupted episode')
                self._start_episode()
                return
        if self.phase is Phase.RUNNING and i == self.selected and self.lockstep:
            self._try_forward()

    def on_reward(self, stamp: int | None, reward: float, terminated: bool) -> None:
        """The plant's reward for the step from the state stamped ``stamp`` (None: an unstamped
        reward, which in lockstep is the tick's whose command was forwarded last)."""
        self.last_plant_rx = self.clock()
        self.rewards_seen += 1
        terminated = terminated or self.terminate_next
        if not self.lockstep:
            if self.phase is Phase.RUNNING:
                self.reward_acc += reward
                self.reward_term = self.reward_term or terminated
                self.terminate_next = False
            return
        if self.phase is not Phase.RUNNING or not self.awaiting_reward or \
                (stamp is not None and stamp != self.tick_stamp):
            self.rewards_unmatched += 1
            return
        if not math.isfinite(reward):
            self.bad_rewards += 1
            self.out.log('error', f'the plant sent a non-finite reward ({reward}) for tick {self.tick_stamp}: '
                                  'the episode is dropped, not told to the learner, and replayed', 1.0, 'bad reward')
            self._start_episode()
            return
        self.awaiting_reward = False
        self.terminate_next = False
        self.ticks += 1
        if self.player.record(reward, terminated):
            self._end_episode()
        elif self.pending_state is not None:
            s, self.pending_state = self.pending_state, None
            self._begin_tick(s)

    def on_reset_done(self, request: int, ok: bool | None, message: str) -> None:
        """The answer to reset call ``request``: ok True/False (success field), None if the call
        itself failed (``message`` says why)."""
        if request != self.reset_request or self.phase is not Phase.RESETTING:
            return
        if ok is None:
            self.out.log('warn', f'reset call failed: {message}')
            return self._retry_reset()
        if not ok:
            self.reset_failure = f'refused: {message!r}'
            self.out.log('warn', f'plant refused the reset: {message!r}')
            return self._retry_reset()
        fields = dict(kv.split('=', 1) for kv in message.split() if '=' in kv)
        try:
            self.start_stamp = int(fields.get('stamp_ns', -1))
        except ValueError:
            self.start_stamp = -1
        self.last_plant_rx = self.clock()
        self._enter(Phase.RUNNING)
        s, self.pending_state = self.pending_state, None
        if s is not None and s >= self.start_stamp:  # the episode's first state came before the answer
            self._begin_tick(s)
        # (an older one is the last state of the previous episode: dropped, never a tick)

    def on_terminated(self, terminated: bool) -> None:
        """``terminated_topic``: true ends the episode at the tick in progress (the next reward
        accounted is its last). A flag that arrives after that tick's reward ends the next tick."""
        if terminated:
            self.terminate_next = True

    def on_lock(self, locked: bool) -> None:
        """A message on the lock topic; takes effect at once."""
        self.last_lock_rx = self.clock()
        self.locked = bool(locked)
        if self.phase is not Phase.WAITING:
            self._check_lock(self.last_lock_rx)

    def on_timer(self) -> None:
        """The watchdog (every :data:`WATCHDOG_S`, steady clock): deadlines, timeouts, pacing."""
        now = self.clock()
        phase = self.phase
        if phase is Phase.WAITING or self.done or self._check_lock(now):
            return
        cfg = self.cfg
        if phase in _PAUSED:
            # lockstep: the plant's newest state gets the safe command, at most once per period,
            # so a paused simulation idles at 50 Hz instead of racing
            if self.lockstep and self.last_state_stamp > self.answered_stamp:
                self._send_safe(self.last_state_stamp)
            if phase is Phase.STALLED and all(inp.reject_reason for inp in self.inputs) and \
                    now - self.stall_t0 > cfg.plant_timeout * _NS:
                reasons = '; '.join(f'{inp.name}: {inp.reject_reason}' for inp in self.inputs)
                self._fatal(f'every controller\'s commands are rejected ({reasons}) for {cfg.plant_timeout} s: '
                            f'check command_limit ({cfg.command_limit}) and the controllers; stopping', code=2)
                return
            if phase is Phase.PAUSED and now >= self.pause_until:
                self.out.log('info', 'pause over: replaying the interrupted episode')
                self._moves.clear()
                self._start_episode()
            return
        if phase is Phase.IDLE:
            if self._orphaned():   # the learner is gone: mix with its last theta rather than wait
                self._start_episode()
            return
        if phase is Phase.RESETTING:
            if now - self.reset_t0 > cfg.reset_timeout * _NS:
                self.reset_failure = f'no answer within {cfg.reset_timeout} s'
                self.out.log('warn', f'reset did not answer within {cfg.reset_timeout} s')
                self._retry_reset()
            return
        if not self.lockstep:
            return
        if self.tick_stamp < 0 and cfg.reset_service is not None and \
                now - self.last_plant_rx > cfg.reset_timeout * _NS:
            # the reset was answered but its state never came (lost to a writer that had not yet
            # matched us): reset again
            self.reset_failure = f'no state within {cfg.reset_timeout} s of the answer'
            self.out.log('warn', f'the plant answered the reset but sent no state within {cfg.reset_timeout} s')
            self._enter(Phase.RESETTING)
            self._retry_reset()
        elif self.tick_stamp >= 0 and not self.forwarded and self.selected >= 0:
            # waiting for the selected controller: its deadline runs from the tick's state
            i = self.selected
            if now - self.tick_t0 > self._timeout_ns[i]:
                inp = self.inputs[i]
                if self._first_state_lost(i):
                    return
                inp.missed += 1
                if not inp.masked:
                    self.out.log('warn', f'controller {inp.name!r} sent no command for the tick within '
                                         f'{inp.timeout} s: masked until it is back')
                inp.masked = True
                self._mask_and_redraw(i)
        elif self.last_plant_rx is not None and now - self.last_plant_rx > cfg.plant_timeout * _NS:
            what = 'the reward of the forwarded command' if self.awaiting_reward else 'the next state'
            self._fatal(f'the plant sent nothing for {cfg.plant_timeout} s (plant_timeout) while the mixer '
                        f'waited for {what} ({self._plant_silence()}); stopping learning (nothing more is '
                        'forwarded)')
        elif self.awaiting_reward and self.pending_state is not None and now - self.pending_t0 > JUMP_S * _NS:
            self._moved_from_outside(f'a newer state came and no reward for the tick within {JUMP_S} s')
        elif self.awaiting_reward and self.pending_state is None and \
                now - self.sent_t0 > RESEND_S * _NS * (self.resends + 1):
            self.resends += 1
            self.out.log('warn', f'no reward {RESEND_S * self.resends:.1f} s after the command for tick '
                                 f'{self.tick_stamp}: sending it again', 5.0, 'resend')
            self.out.resend(*self.sent)

    def on_realtime_tick(self) -> None:
        """``mode: realtime``: account the last tick's rewards, then forward a fresh command."""
        if self.phase is not Phase.RUNNING:
            if self.phase in (Phase.LOCKED, Phase.IDLE):  # held safe while locked or between plans
                self._send_safe(self.node_clock())
            return
        if self.player.t > 0 or self.selected >= 0:
            self.ticks += 1
            done = self.player.record(self.reward_acc, self.reward_term)
            self.reward_acc, self.reward_term = 0.0, False
            if done:
                self._end_episode()
                return
        now = self.node_clock()
        self.selected = self.player.select(self._available_realtime(now))
        if self.selected < 0:
            self._send_safe(now)
            return
        inp = self.inputs[self.selected]
        self.out.publish_selected(self.selected, now)
        self.out.forward(inp.latest[1])
        inp.selected += 1

    def _moved_from_outside(self, why: str) -> None:
        """The plant is not where the episode left it (someone else reset or stepped it): the
        episode is dropped without telling the learner and replayed; a storm of moves pauses."""
        now = self.clock()
        self.outside_moves += 1
        self._moves = [t for t in self._moves if now - t <= STORM_WINDOW_S * _NS] + [now]
        if len(self._moves) >= STORM_MOVES:
            self.out.log('error', f'the plant was moved from outside {len(self._moves)} times within '
                                  f'{STORM_WINDOW_S:.0f} s (a reset storm?): safe commands, learning paused for '
                                  f'{PAUSE_S:.0f} s, then the episode is replayed')
            self._enter(Phase.PAUSED)
            self.pause_until = now + int(PAUSE_S * _NS)
            if self.lockstep and self.last_state_stamp > self.answered_stamp:
                self._send_safe(self.last_state_stamp)
            return
        self.out.log('warn', f'the plant moved without the mixer\'s command ({why}; a reset from outside?): '
                             'the interrupted episode is dropped, not told to the learner, and replayed', 1.0, 'moved')
        self._start_episode()

    def _plant_silence(self) -> str:
        """Which of the ways a plant can look silent this is, for the plant-timeout message."""
        if self.rewards_unmatched:
            return (f'{self.rewards_unmatched} reward(s) arrived but none matched the stamp of the tick '
                    f'{self.tick_stamp}')
        if self.states_seen and not self.rewards_seen:
            return f'states arrive on {self.cfg.state_topic} but no reward came on {self.cfg.reward_topic}'
        other = self.out.foreign_types()
        if other:
            return f'nothing of the configured types arrived: {other}'
        return 'nothing arrived since'

    # -- availability: decided here, handed to the learner by the player's masks -----------------
    def _available_lockstep(self, exclude: int | None = None):
        """Controllers that may answer this tick: not masked, and (on a redraw) neither the one
        that failed nor one whose command for this tick was rejected. None: every controller."""
        masked = [inp.masked for inp in self.inputs]
        if exclude is None:
            return None if not any(masked) else np.logical_not(masked)
        avail = np.logical_not(masked)
        avail[exclude] = False
        for j, inp in enumerate(self.inputs):
            if inp.latest is not None and inp.latest[0] == self.tick_stamp and inp.latest[1] is None:
                avail[j] = False
        return avail

    def _available_realtime(self, now: int):
        """Fresh (younger than its timeout on the node clock) and its latest command valid."""
        return np.array([inp.last_rx_node is not None and now - inp.last_rx_node <= self._timeout_ns[i]
                         and inp.latest is not None and inp.latest[1] is not None
                         for i, inp in enumerate(self.inputs)])

    # -- the episode -----------------------------------------------------------------------------
    def _start_episode(self) -> None:
        if self.learning and self._iterations_reached():
            self._iterations_done()  # resumed from a checkpoint of the last update
            return
        plan = None
        if self.learning:
            if self.plan is None:
                self.plan = self.learner.ask()   # a fleet group: None until the learner sends one
            plan = self.plan
            orphaned = self._orphaned() if self.remote else False
            if plan is None and not orphaned:
                self._enter(Phase.IDLE)
                return
        if plan is not None:
            self.reset_episode = episode_of(self.learner, plan)
        else:  # deploy, or an orphaned group: the current mixture on selection keys of its own; nothing is told
            plan = RolloutPlan(np.array(self.learner.theta), np.array(self.learner.probabilities),
                               DEPLOY_KEYS + self.deploy_episodes, -1)
            self.deploy_episodes += 1
            self.reset_episode = None
        self.episode_learns = self.learning and self.reset_episode is not None  # a plan of the learner's
        self.player.begin(plan)
        self.tick_stamp = -1
        self.selected = -1
        self.forwarded = False
        self.awaiting_reward = False
        self.pending_state = None
        if self.cfg.reset_service is None:
            self._enter(Phase.RUNNING)
            self.last_plant_rx = self.clock()  # plant_timeout runs from here
            return
        self._enter(Phase.RESETTING)
        self.reset_attempts = 0
        self._call_reset()

    def _orphaned(self) -> bool:
        """A fleet group whose learner went silent (learner_timeout): say so once; it then mixes
        with the learner's last theta and tells nothing until the learner is heard again."""
        gone = self.remote and self.learner.gone()
        if gone and not self.orphaned:
            self.out.log('warn', f'the learner sent nothing for {self.cfg.learner_timeout} s: mixing with its last '
                                 f'theta (update {self.learner.iteration}, probabilities '
                                 f'{np.array2string(np.asarray(self.learner.probabilities), precision=3)}); '
                                 'nothing is told until it is back')
        elif not gone and self.orphaned:
            self.out.log('info', 'the learner is back: learning again from this episode')
        changed, self.orphaned = gone != self.orphaned, gone
        if changed:
            self.out.publish_diagnostics()
        return gone

    # -- fleet groups: the learner's messages ------------------------------------------------------
    def on_plan(self) -> None:
        """The learner gave this group a plan (the learner object holds it): play it if idle."""
        if self.phase is Phase.IDLE:
            self._start_episode()

    def _announce_update(self, record, source: str = '') -> None:
        """Publish and log the learner's update ``record`` (the mixer's own, or the fleet learner's)."""
        self.out.publish_probabilities(self.learner.probabilities)
        self.out.publish_progress(record.iteration, self.episodes, record.mean_return, self.ticks)
        self.out.log('info', f'update {record.iteration}{source}: probabilities '
                             f'{np.array2string(self.learner.probabilities, precision=3)} '
                             f'mean return {record.mean_return:.3f}')

    def on_remote_update(self, record) -> None:
        """The fleet learner made an update (``record``, None if it only said it has finished)."""
        if record is not None:
            self._announce_update(record, ' (fleet learner)')
        if self.phase is Phase.IDLE and self._iterations_reached():
            self._iterations_done()

    def _call_reset(self) -> None:
        self.reset_attempts += 1
        self.reset_t0 = self.clock()
        self.reset_request += 1
        self.out.call_reset(self.reset_request, self.reset_episode)

    def _retry_reset(self) -> None:
        if self.reset_attempts > self.cfg.reset_retries:
            self._fatal(f'the reset service {self.cfg.reset_service} failed {self.reset_attempts} times '
                        f'(reset_retries={self.cfg.reset_retries}, reset_timeout={self.cfg.reset_timeout} s; '
                        f'last: {self.reset_failure}); stopping, nothing more is forwarded')
            return
        self._call_reset()

    def _begin_tick(self, stamp: int) -> None:
        self.states_seen = self.rewards_seen = self.rewards_unmatched = 0
        self.tick_stamp = stamp
        self.forwarded = False
        self.tick_t0 = self.clock()
        self.selected = self.player.select(self._available_lockstep())
        self._after_selection()

    def _after_selection(self) -> None:
        if self.selected < 0:
            self._stall()
            return
        self.out.publish_selected(self.selected, self.tick_stamp)
        self._try_forward()

    def _try_forward(self) -> None:
        i = self.selected
        if self.forwarded or i < 0:
            return
        latest = self.inputs[i].latest
        if latest is None or latest[0] != self.tick_stamp:
            return
        if latest[1] is None:  # its command for this tick was rejected: redraw among the others
            self._mask_and_redraw(i)
            return
        self.out.forward(latest[1])
        self.answered_stamp = max(self.answered_stamp, self.tick_stamp)
        self._sent(latest[1], self.tick_stamp)
        self.forwarded = True
        self.awaiting_reward = True
        self.inputs[i].selected += 1

    def _first_state_lost(self, i: int) -> bool:
        """Input ``i``, drawn for an episode's first tick, missed its deadline having sent nothing
        since the mixer started: its first state or its first command was most likely lost to
        discovery (a writer counts a reader as matched before that reader has matched it, and a
        volatile reader drops what came before its own match; the mixer's start only saw its own
        side of each match). Replay the episode from its reset, once per input: the plan and its
        keys are kept, so a keyed plant and the selection stream start again exactly as before and
        the numbers do not change. True if it did."""
        inp = self.inputs[i]
        if self.player.t > 0 or inp.latest is not None or inp.first_state_replayed or self.cfg.reset_service is None:
            return False
        inp.first_state_replayed = True
        self.out.log('warn', f'controller {inp.name!r} has sent nothing since the mixer started and no command for '
                             f"the episode's first state within {inp.timeout} s (its first state or command lost "
                             'to discovery?): replaying the episode from its reset, once')
        self._start_episode()
        return True

    def _mask_and_redraw(self, i: int) -> None:
        self.selected = self.player.reselect(self._available_lockstep(exclude=i))
        self._after_selection()

    def _stall(self) -> None:
        """No controller can answer this tick: the safe command for it and every state after it,
        learning paused; the first valid command replays the interrupted episode."""
        masked = [inp.name for inp in self.inputs if inp.masked]
        rejected = [inp.name for inp in self.inputs if inp.reject_reason]
        self.out.log('error', f'no controller is live (masked: {masked}, rejected this tick: {rejected}): '
                              'sending the safe command, learning paused until one is back')
        self._enter(Phase.STALLED)
        self.stall_t0 = self.clock()
        self._send_safe(self.tick_stamp)

    def _send_safe(self, stamp: int) -> None:
        self.out.send_safe(stamp)
        self.answered_stamp = max(self.answered_stamp, stamp)
        self.safe_commands += 1
        if self.phase is Phase.RUNNING:
            self._sent(None, stamp)
            self.forwarded = True
            self.awaiting_reward = True

    def _sent(self, payload, stamp: int) -> None:
        self.sent, self.sent_t0, self.resends = (payload, stamp), self.clock(), 0

    def _iterations_reached(self) -> bool:
        if self.frozen:
            return False
        if self.remote and self.learner.finished:  # the fleet learner has made its updates
            return True
        return bool(self.cfg.iterations) and self.learner.iteration >= self.cfg.iterations

    def _iterations_done(self) -> None:
        """``iterations`` updates made: stop, or (``on_finish: freeze``) keep mixing without learning."""
        if self.cfg.on_finish == 'stop':
            self._finish()
            return
        self.frozen = True
        self.learning = False
        self.out.write_result(self.result())
        self.out.log('info', f'finished {self.learner.iteration} updates: frozen, mixing with probabilities '
                             f'{np.array2string(self.learner.probabilities, precision=4)}, learning off')
        self.out.publish_diagnostics()
        self._start_episode()

    def _end_episode(self) -> None:
        self.episodes += 1
        if not self.episode_learns:   # played without learning, or learning was switched off in it
            self._start_episode()
            return
        try:
            record = self.player.tell(self.learner)
        except ValueError as exc:   # a non-finite gradient or theta: the learner keeps its theta
            self._fatal(f'the learner refused the update ({exc}); theta kept at '
                        f'{np.array2string(np.asarray(self.learner.theta), precision=4)}; stopping')
            return
        self.plan = None
        if record is not None:
            self._announce_update(record)
            if self.cfg.checkpoint_path:
                self.out.save_checkpoint(self.checkpoint())
            if self._iterations_reached():
                self._iterations_done()
                return
        self._start_episode()

    # -- runtime changes -------------------------------------------------------------------------
    def set_learning(self, on: bool) -> str:
        """Switch learning on or off (deploy). Off: the episode under way is not told to the
        learner (its plan is kept and replayed when learning resumes); the current mixture is
        played. Returns what happened, for the caller to report."""
        on = bool(on)
        if on == self.learning:
            return f'learning was already {"on" if on else "off"}'
        self.learning = on
        if not on:
            self.episode_learns = False
        self.frozen = self.frozen and not on
        text = ('learning on: from the next episode' if on else
                'learning off: mixing with the current theta, nothing is told to the learner')
        self.out.log('info', text)
        return text

    def reconfigure(self, cfg: MixerConfig) -> None:
        """Apply a checked config whose dynamic settings changed (config.DYNAMIC_PARAMETERS):
        input timeouts and the command limit at once, dwell_ticks from the next tick, the step
        size and iterations at the next update, learning from the next episode."""
        self.cfg = cfg
        self._timeout_ns = [int(i.timeout * _NS) for i in cfg.inputs]
        for inp, new in zip(self.inputs, cfg.inputs):
            inp.timeout = new.timeout
        self.limit = cfg.command_limit if cfg.command_limit is not None else math.inf
        self.player.dwell = cfg.dwell_ticks
        if hasattr(self.learner, 'learning_rate'):  # a learner setting, read at its next update
            self.learner.learning_rate = cfg.learner.learning_rate
        self.set_learning(cfg.learning)

    # -- lock ------------------------------------------------------------------------------------
    def _check_lock(self, now: int) -> bool:
        """Enter or leave the lock; True when the phase changed."""
        cfg = self.cfg
        silent = cfg.lock_timeout is not None and (self.last_lock_rx is None or
                                                  now - self.last_lock_rx > cfg.lock_timeout * _NS)
        if (self.locked or silent) and self.phase in (Phase.RUNNING, Phase.RESETTING, Phase.STALLED, Phase.PAUSED,
                                                      Phase.IDLE):
            why = (f'{cfg.lock_topic} is true' if self.locked else
                   f'nothing on {cfg.lock_topic} for {cfg.lock_timeout} s (dead-man)')
            self.out.log('warn', f'locked ({why}): sending the safe command, learning paused')
            self._enter(Phase.LOCKED)
            if self.lockstep and self.last_state_stamp > self.answered_stamp:
                self._send_safe(self.last_state_stamp)  # the plant's newest state, if not answered yet
            return True
        if self.phase is Phase.LOCKED and not (self.locked or silent):
            self.out.log('info', 'unlocked: replaying the interrupted episode')
            self._start_episode()
            return True
        return False

    # -- the end ---------------------------------------------------------------------------------
    def _finish(self) -> None:
        self._enter(Phase.FINISHED)
        self.out.write_result(self.result())
        self.out.publish_diagnostics()  # the final state, for whoever watches /diagnostics
        self.out.log('info', f'finished {self.learner.iteration} updates: probabilities '
                             f'{np.array2string(self.learner.probabilities, precision=4)}')
        self.out.finished(True)

    def _fatal(self, message: str, code: int = 3) -> None:
        if self.done:
            return
        self.out.log('error', message)
        self.exit_code = code
        self._enter(Phase.FAILED)
        self.out.write_result(self.result())
        self.out.publish_diagnostics()
        self.out.finished(False)

    # -- reports ---------------------------------------------------------------------------------
    def result(self) -> dict:
        """What was learned and what happened (JSON-serialisable; the run's result file)."""
        return {
            'controllers': self.names,
            **learner_report(self.learner),
            'ticks': self.ticks,
            'episodes': self.episodes,
            'seed': self.cfg.learner.seed,
            'estimator': self.cfg.learner.estimator,
            'selection_counts': [inp.selected for inp in self.inputs],
            'rejected_commands': [inp.rejected for inp in self.inputs],
            'missed_ticks': [inp.missed for inp in self.inputs],
            'intruded_commands': [inp.intruded for inp in self.inputs],
            'safe_commands': self.safe_commands,
            'outside_moves': self.outside_moves,
            'bad_rewards': self.bad_rewards,
            'exit_code': self.exit_code,
        }

    def checkpoint(self) -> dict:
        """The learner (with its history) and the run's counters, after the last update."""
        return learner_checkpoint(self.learner, self.names, self.episodes, self.ticks)

    def restore(self, checkpoint: dict) -> None:
        """Continue from :meth:`checkpoint`'s output; ``ValueError`` if it does not fit."""
        self.episodes, self.ticks = restore_learner(self.learner, checkpoint, self.names)

    def diagnostics(self) -> list:
        """Rows (name, level, message, hardware_id or None, [(key, value)]) for /diagnostics."""
        now = self.clock()
        probs = self.learner.probabilities
        rows = []
        for i, inp in enumerate(self.inputs):
            level, message = inp.status(now)
            age = 'never' if inp.last_rx is None else f'{(now - inp.last_rx) * 1e-9:.3f}'
            rows.append((f'mixer: {inp.name}', level, message, inp.topic, [
                ('received', str(inp.received)), ('selected', str(inp.selected)),
                ('rejected', str(inp.rejected)), ('missed_ticks', str(inp.missed)),
                ('publishers', str(inp.publishers)), ('intruded', str(inp.intruded)),
                ('seconds_since_last', age), ('probability', f'{probs[i]:.4f}')]))
        phase = self.phase
        cfg = self.cfg
        level = (WARN if self.orphaned else OK if phase in (Phase.RUNNING, Phase.RESETTING, Phase.FINISHED, Phase.IDLE) else
                 ERROR if phase in (Phase.STALLED, Phase.FAILED, Phase.PAUSED) else WARN)
        message = {Phase.STALLED: 'stalled: no controller is live, safe command, learning paused',
                   Phase.PAUSED: 'paused: the plant was moved from outside too often, safe command',
                   Phase.LOCKED: 'locked: safe command, learning paused',
                   Phase.IDLE: "idle: waiting for the fleet learner's next plan"}.get(phase, phase.value)
        if self.orphaned:
            message = (f'orphaned: no word from the learner for {cfg.learner_timeout} s, '
                       'mixing with its last theta, nothing told')

        theta = json.dumps([round(float(x), 6) for x in self.learner.theta])
        rows.append(('mixer: learner', level, message, None, [
            ('iteration', str(self.learner.iteration)), ('episodes', str(self.episodes)),
            ('ticks', str(self.ticks)), ('safe_commands', str(self.safe_commands)),
            ('outside_moves', str(self.outside_moves)), ('theta', theta),
            ('mode', 'orphaned' if self.orphaned else
             'learning' if self.learning else 'frozen' if self.frozen else 'deploy')]
            + ([('fleet_learner', str(cfg.fleet_learner)), ('results_sent', str(self.learner.results_sent))]
               if self.remote else [])))
        return rows


def learner_report(learner) -> dict:
    """The learned part of a result file: theta and mixture histories, final mixture, updates."""
    return {
        'theta_history': [list(map(float, t)) for t in learner.theta_history()],
        'probability_history': [list(map(float, p)) for p in learner.probability_history()],
        'final_probabilities': [float(p) for p in learner.probabilities],
        'mean_returns': [float(r.mean_return) for r in learner.history],
        'iterations': learner.iteration,
    }


def learner_checkpoint(learner, names, episodes: int, ticks: int) -> dict:
    """A checkpoint (the mixer's and the fleet learner's format): the learner's state and the run's counters."""
    return {'learner': learner.state_dict(), 'episodes': int(episodes), 'ticks': int(ticks), 'controllers': list(names)}


def restore_learner(learner, checkpoint: dict, names) -> tuple:
    """Load :func:`learner_checkpoint`'s output into ``learner``; returns (episodes, ticks).
    ``ValueError`` if it is not a checkpoint or is for other controllers."""
    try:
        if list(checkpoint['controllers']) != list(names):
            raise ValueError(f"checkpoint controllers {checkpoint['controllers']} differ from {list(names)}")
        learner.load_state_dict(checkpoint['learner'])
        return int(checkpoint['episodes']), int(checkpoint['ticks'])
    except (KeyError, TypeError) as exc:
        raise ValueError(f'not a mixer checkpoint ({type(exc).__name__}: {exc})') from None


def command_values(msg) -> list:
    """The numbers a command message carries, for validation: every float field, arrays flattened,
    nested messages (and sequences of them) included, the header left out."""
    values = []
    stack = [msg]
    while stack:
        m = stack.pop()
        for name in getattr(m, '__slots__', ()):
            v = getattr(m, name)
            if isinstance(v, float):
                values.append(v)
            elif isinstance(v, (list, tuple, np.ndarray)) or type(v).__name__ == 'array':
                for x in v:
                    if isinstance(x, (float, int, np.floating, np.integer)) and not isinstance(x, bool):
                        values.append(float(x))
                    elif hasattr(x, '__slots__'):  # a sequence of messages (PoseArray.poses, ...)
                        stack.append(x)
            elif hasattr(v, '__slots__') and name != '_header':
                stack.append(v)
    return values


def command_is_valid(msg, limit: float = math.inf) -> tuple:
    """(ok, reason): a command is forwarded only if every number is finite and within +-limit."""
    return numbers_are_valid(command_values(msg), limit)


def numbers_are_valid(values, limit: float = math.inf) -> tuple:
    """(ok, reason) of a command's numbers (:func:`command_values`, or read from its bytes by
    :data:`improper_mixer.cdr.NUMBER_READERS`): ok if every one is finite and within +-limit."""
    for v in values:
        if not math.isfinite(v):
            return False, f'non-finite value {v}'
        if abs(v) > limit:
            return False, f'value {v} beyond the limit {limit}'
    return True, ''


class EpisodePlayer:
    """Plays one episode a tick at a time, exactly as :func:`improper_mixer.rollout.rollout` does.

    It draws the tick's uniform from the selection stream of the plan's noise key, picks the
    controller by the inverse CDF (:func:`improper_mixer.policy.sample_index`, the rule the
    offline rollouts use), and accumulates the discounted return with
    :func:`improper_mixer.rollout.accumulate_return`: the same floats as the offline batch.

    Parameters
    ----------
    n_controllers, episode_length, gamma, seed, dwell_ticks : see :class:`MixerConfig`.
    """

    def __init__(self, n_controllers: int, episode_length: int, gamma: float, seed: int,
                 dwell_ticks: int = 1, trial: int = 0):
        self.m = int(n_controllers)
        self.T = int(episode_length)
        self.gamma = float(gamma)
        self.dwell = int(dwell_ticks)
        self.stream = EpisodeStream(seed, SELECTION, self.T, trial)
        self.plan = None

    def begin(self, plan) -> None:
        self.plan = plan
        self.stream.start(plan.noise_key)
        self.cdf = cumulative(plan.probabilities)
        self.t = 0
        self.ret = 0.0
        self.discount = 1.0
        self.current = -1
        self.rewards = np.zeros(self.T)
        self.selections = np.full(self.T, -1, dtype=np.int64)
        self.sampled = np.zeros(self.T, dtype=bool)
        self.available = np.ones((self.T, self.m), dtype=bool)
        self.done = False
        self.terminated = False
        # The episode's selection uniforms, drawn a block of T at a time (the same numbers, bit for
        # bit, as one draw per tick) with the controller each picks from the unmasked CDF: one
        # vectorised sample_index per block instead of numpy calls on every tick.
        self._uniforms = []
        self._picks = []
        self._used = 0        # uniforms used: select() takes the next one
        self._pick = None     # the unmasked pick of this tick's uniform (None once u is rescaled)
        self._drawn = None    # the CDF this tick's fresh draw came from (None: no fresh draw)

    def _draw_block(self) -> None:
        block = self.stream.draw(self.T)
        self._uniforms += block.tolist()
        # sample_index is elementwise over a batch of uniforms: the same pick as u by u
        self._picks += sample_index(self.cdf, block).tolist()

    def select(self, available=None) -> int:
        """The controller for this tick; ``available`` masks controllers with no fresh command
        (None: every controller is available).

        One uniform is drawn every tick (so the stream stays aligned with the offline blocks). A
        controller is drawn afresh every ``dwell_ticks`` ticks, or earlier when the held one is
        unavailable; with a mask the draw uses softmax renormalised over the available
        controllers. Returns -1 when none is available (the mixer then sends its safe command).
        """
        k = self._used
        if k == len(self._uniforms):
            self._draw_block()
        self._used = k + 1
        self.u = self._uniforms[k]
        self._pick = self._picks[k]
        self._drawn = None
        return self._choose(available, (self.t % self.dwell == 0) or self.current < 0)

    def reselect(self, available) -> int:
        """Redraw this tick's controller among ``available`` (its pick turned out unusable).

        No new uniform is drawn (the stream stays aligned with the offline blocks). If this
        tick's pick was itself a fresh draw from the interval [lo, hi) of the CDF, the redraw uses
        (u - lo) / (hi - lo): given that pick, that is again uniform on [0, 1), so the redraw
        follows softmax renormalised over ``available`` exactly (reusing u as it is would tie the
        redraw to the CDF neighbour of the unusable controller).
        """
        if self._drawn is not None:
            cdf, c, u = self._drawn, self.current, self.u
            # the CDF interval the draw came from (the last index with positive probability owns
            # everything up to 1, see sample_index)
            lo = float(cdf[c - 1]) if c > 0 else 0.0
            hi = float(cdf[c]) if u < cdf[c] else 1.0
            if hi > lo:
                self.u = min(max((u - lo) / (hi - lo), 0.0), math.nextafter(1.0, 0.0))
                self._pick = None
        self._drawn = None
        return self._choose(available, True)

    def _choose(self, available, due: bool) -> int:
        u, t = self.u, self.t
        if available is None:
            everyone = True
            self.available[t] = True
        else:
            avail = np.asarray(available, dtype=bool)
            self.available[t] = avail
            if not avail.any():
                self.current = -1
                self.selections[t] = -1
                return -1
            everyone = bool(avail.all())
        if due or not (everyone or avail[self.current]):  # a fresh draw
            if everyone:
                cdf = self.cdf
                self.current = self._pick if self._pick is not None else int(sample_index(cdf, u))
            else:
                q = self.plan.probabilities * avail
                total = q.sum()
                if not total > 0:  # the plan gives no weight to any available one (a bandit's arm)
                    self.current = -1
                    self.selections[t] = -1
                    return -1
                cdf = cumulative(q / total)
                self.current = int(sample_index(cdf, u))
            self.sampled[t] = True
            self._drawn = cdf
        self.selections[t] = self.current
        return self.current

    def record(self, reward: float, terminated: bool = False) -> bool:
        """Account the reward of this tick's transition; True when the episode is over."""
        reward = float(reward)
        if not math.isfinite(reward):
            raise ValueError(f'reward must be finite, got {reward}')
        self.ret, self.discount = accumulate_return(self.ret, self.discount, reward, self.gamma)
        self.rewards[self.t] = reward
        self.t += 1
        self.terminated = bool(terminated)
        self.done = self.terminated or self.t >= self.T
        return self.done

    def tell(self, learner):
        """Give the finished episode to the learner; returns its update record (or None)."""
        masked = not self.available[:self.t].all()
        return learner.tell([self.ret], selections=self.selections[None], rewards=self.rewards[None],
                            sampled=self.sampled[None],
                            available=self.available[None] if masked else None)
