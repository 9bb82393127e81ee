"""The pure Mixer's protocol and fault logic, with a fake clock and a fake plant: no ROS, no sleeps.

:class:`World` plays the graph around one :class:`~improper_mixer.mixer.Mixer`: a lockstep plant
that steps once per command stamped with its current state, base controllers that answer every
state (or stay silent, or answer NaN), and a reset service that answers, refuses or stays silent.
Effects are queued and delivered after the event that caused them returns, as the node's
executor delivers messages; time moves only when a test advances the fake clock.
"""
from __future__ import annotations

import json
import math
from collections import deque

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from improper_mixer.config import MIXER_DEFAULTS, MixerConfig
from improper_mixer.mixer import ERROR, JUMP_S, OK, RESEND_S, TRANSITIONS, WARN, WATCHDOG_S, Mixer, Phase

DT = 20_000_000   # ns of sim time per tick
NS = 1_000_000_000


class FakeClock:
    def __init__(self):
        self.ns = 10 * NS

    def __call__(self) -> int:
        return self.ns

    def advance(self, seconds: float) -> None:
        self.ns += int(round(seconds * NS))


class SpyLearner:
    """A real learner, with every tell() recorded (its keyword arrays)."""

    def __init__(self, learner):
        self._learner = learner
        self.told = []

    def tell(self, returns, **kw):
        self.told.append({'returns': list(returns), **kw})
        return self._learner.tell(returns, **kw)

    def __getattr__(self, name):
        return getattr(self._learner, name)


class World:
    """A fake lockstep plant, M fake controllers and a reset service around a Mixer."""

    def __init__(self, n=2, **params):
        p = dict(MIXER_DEFAULTS, controllers=[f'c{i}' for i in range(n)], estimator='score', episodes=2,
                 episode_length=4, learning_rate=0.5, iterations=0)
        p.update({f'inputs.c{i}.timeout': 0.3 for i in range(n)})
        p.update(params)
        self.cfg = MixerConfig.from_params(p)
        self.clock = FakeClock()
        self.learner = SpyLearner(self.cfg.learner.build(n))
        self.mixer = Mixer(self.cfg, self.learner, self, self.clock, self.clock)
        self.queue = deque()
        self.effects = []
        self.logs = []
        self.result = None
        self.ended = None
        self.stamp = 0              # the plant's current state stamp (0: not reset yet)
        self.resets = 0
        self.steps = []             # (stamp, payload) of every command the plant stepped on
        self.answer = ['ok'] * n    # per controller: ok | silent | nan
        self.publishers = [1] * n   # matched publishers on each input topic
        self.seq = [0] * n          # each controller's writer: its publication sequence number
        self.rogue = [False] * n    # a second live writer answers on that input too
        self.rogue_seq = [1000] * n
        self.reset_mode = 'ok'      # ok | refuse | silent | no_state
        self.plant_alive = True
        self.drop_next_command = False
        self.transitions = []
        original = self.mixer._enter

        def enter(phase):
            self.transitions.append((self.mixer.phase, phase))
            original(phase)
        self.mixer._enter = enter

    # -- effects (queued like messages) ----------------------------------------------------------
    def forward(self, payload):
        self.effects.append(('forward', payload))
        self.queue.append(('command', payload[1], payload))

    def send_safe(self, stamp):
        self.effects.append(('safe', stamp))
        self.queue.append(('command', stamp, None))

    def resend(self, payload, stamp):
        self.effects.append(('resend', payload, stamp))
        self.queue.append(('command', stamp, payload))

    def call_reset(self, request, episode=None):
        self.effects.append(('reset', request))
        self.queue.append(('reset', request))

    def publish_selected(self, index, stamp):
        self.effects.append(('selected', index, stamp))

    def publish_probabilities(self, probabilities):
        self.effects.append(('probabilities', list(probabilities)))

    def publish_progress(self, *args):
        self.effects.append(('progress', *args))

    def publish_diagnostics(self):
        self.effects.append(('diagnostics',))

    def save_checkpoint(self, state):
        self.effects.append(('checkpoint', json.loads(json.dumps(state))))

    def write_result(self, result):
        self.result = json.loads(json.dumps(result))

    def log(self, level, text, throttle_s=0.0, key=None):
        self.logs.append((level, text))

    def finished(self, ok):
        self.ended = ok

    def foreign_types(self):
        return ''

    # -- the world -------------------------------------------------------------------------------
    def publish_state(self):
        self.mixer.on_state(self.stamp)
        for i, how in enumerate(self.answer):
            if how == 'ok':
                self.seq[i] += 1
                self.mixer.on_command(i, self.stamp, [float(i)], (i, self.stamp), self.publishers[i], seq=self.seq[i])
                if self.rogue[i]:
                    self.rogue_seq[i] += 1
                    self.mixer.on_command(i, self.stamp, [9.0], ('rogue', self.stamp), self.publishers[i],
                                          seq=self.rogue_seq[i])
            elif how == 'nan':
                self.mixer.on_command(i, self.stamp, [math.nan], ('nan', self.stamp))

    def pump(self, steps=1):
        """Deliver the queued effects; the plant takes at most ``steps`` steps (the rest wait)."""
        held = deque()
        while self.queue:
            kind, *args = self.queue.popleft()
            if kind == 'command' and steps <= 0:
                held.append((kind, *args))
                continue
            if kind == 'reset':
                if self.reset_mode == 'refuse':
                    self.mixer.on_reset_done(args[0], False, 'no')
                    continue
                if self.reset_mode == 'silent':
                    continue
                self.stamp += DT
                self.resets += 1
                self.mixer.on_reset_done(args[0], True, f'episode={self.resets - 1} stamp_ns={self.stamp}')
                if self.reset_mode != 'no_state':
                    self.publish_state()
            else:
                stamp, payload = args
                if not self.plant_alive or stamp != self.stamp:
                    continue
                if self.drop_next_command:
                    self.drop_next_command = False
                    continue
                steps -= 1
                self.steps.append((stamp, payload))
                reward = -1.0 if payload is None else -float(payload[0] if payload[0] != 'nan' else 9)
                self.mixer.on_reward(stamp, reward, False)
                self.stamp += DT
                self.publish_state()
        self.queue.extend(held)

    def outside_reset(self):
        """Someone else calls the plant's reset: a new state, no reward for the tick in flight."""
        self.stamp += DT
        self.resets += 1
        self.publish_state()

    def start(self, run=False):
        """The graph is up; ``run``: play until the mixer is done, else only the first state."""
        self.mixer.start()
        self.pump(math.inf if run else 0)

    def wait(self, seconds):
        """Advance the fake clock by ``seconds`` in watchdog periods; the plant steps once per
        period (50 Hz), so an unbounded run does not race through the test."""
        for _ in range(int(round(seconds / WATCHDOG_S))):
            self.clock.advance(WATCHDOG_S)
            self.mixer.on_timer()
            self.pump(1)

    def until(self, predicate, seconds=10.0):
        for _ in range(int(round(seconds / WATCHDOG_S))):
            if predicate():
                return
            self.wait(WATCHDOG_S)
        raise AssertionError('the condition did not hold within the (fake) time given')

    def forwarded(self):
        return [e[1] for e in self.effects if e[0] == 'forward']

    def selected(self):
        return [(e[1], e[2]) for e in self.effects if e[0] == 'selected']

    def diag(self, name):
        return next(r for r in self.mixer.diagnostics() if r[0] == f'mixer: {name}')


def check_invariants(w: World):
    """What every run must satisfy: each phase change is in the table; every forwarded command is
    the selected controller's for that very tick, never a rejected one."""
    for a, b in w.transitions:
        assert b in TRANSITIONS[a], (a, b)
    last_selected = {}
    for e in w.effects:
        if e[0] == 'selected':
            last_selected[e[2]] = e[1]
        elif e[0] == 'forward':
            who, stamp = e[1]
            assert who != 'nan'
            assert last_selected.get(stamp) == who, (e, last_selected.get(stamp))


# -- the healthy loop ------------------------------------------------------------------------------
def test_healthy_loop_learns_and_forwards_only_the_selected_controllers_command():
    w = World(iterations=3)
    w.start(run=True)
    assert w.mixer.phase is Phase.FINISHED and w.ended is True
    assert w.learner.iteration == 3
    assert w.mixer.ticks == 3 * 2 * 4 == len(w.steps)
    check_invariants(w)
    assert len(w.result['theta_history']) == 4 and w.result['iterations'] == 3
    assert all(t['available'] is None for t in w.learner.told)   # nobody was masked
    assert [e for e in w.effects if e[0] == 'progress'][-1][1:] == (3, 6, w.learner.history[-1].mean_return, 24)


def test_every_update_checkpoints_the_learner_with_its_history_and_restore_resumes():
    w = World(iterations=2, checkpoint_path='/unused/ck.json')
    w.start(run=True)
    ck = [e[1] for e in w.effects if e[0] == 'checkpoint']
    assert len(ck) == 2 and ck[-1]['learner']['iteration'] == 2 and len(ck[-1]['learner']['history']) == 2
    w2 = World(iterations=3)
    w2.mixer.restore(ck[0])
    assert w2.learner.iteration == 1 and w2.mixer.ticks == 8
    w2.start(run=True)
    assert w2.learner.iteration == 3
    # the resumed run's history is the whole run's: its first update is the checkpointed one
    assert w2.result['theta_history'][:2] == w.result['theta_history'][:2]
    with pytest.raises(ValueError, match='differ'):
        World(n=3).mixer.restore(ck[0])


# -- dead and stale controllers --------------------------------------------------------------------
def test_silent_controller_is_masked_after_its_timeout_redrawn_and_comes_back():
    w = World(n=2)
    w.start()
    w.answer[0] = 'silent'       # it answered the first state, then died
    # the loop runs while c1 is drawn; it waits at the first tick c0 is drawn for
    w.until(lambda: w.mixer.selected == 0 and not w.mixer.forwarded)
    assert w.mixer.phase is Phase.RUNNING
    stamp = w.mixer.tick_stamp
    w.wait(0.28)
    assert not w.mixer.inputs[0].masked           # not before its timeout
    w.wait(0.04)
    assert w.mixer.inputs[0].masked and w.mixer.inputs[0].missed == 1
    assert w.diag('c0')[1] == ERROR and w.diag('c1')[1] == OK
    assert (1, stamp) in w.selected() and (1, stamp) in w.forwarded()   # redrawn and forwarded
    n = len(w.selected())
    w.wait(0.5)
    assert all(i == 1 for i, _ in w.selected()[n:])   # only the live one while masked
    masks = [t['available'] for t in w.learner.told if t['available'] is not None]
    assert masks and all(not m[0, t, 0] for m in masks for t in range(m.shape[1]) if m[0, t].any() and not m[0, t].all())
    w.answer[0] = 'ok'
    w.wait(0.1)
    assert not w.mixer.inputs[0].masked and any('is back' in text for _, text in w.logs)
    w.wait(1.0)
    assert any(i == 0 for i, _ in w.selected()[n:])   # drawn again
    check_invariants(w)


def first_tick_selection(**params):
    w = World(n=2, **params)
    w.start()
    return w.mixer.selected


@pytest.mark.parametrize('seed', [0, 1, 2, 3])
def test_a_first_state_lost_to_discovery_replays_the_episode_and_changes_no_number(seed):
    clean = World(n=2, iterations=2, seed=seed)
    clean.start(run=True)
    first = first_tick_selection(seed=seed)
    # the controller drawn for the run's first tick never got that state (or its answer was lost):
    # it answers from the next state on
    w = World(n=2, iterations=2, seed=seed)
    w.answer[first] = 'silent'
    w.start()
    assert w.mixer.selected == first and not w.mixer.forwarded
    w.wait(0.28)
    assert w.resets == 1
    w.answer[first] = 'ok'       # matched by now: the replayed state reaches it
    w.wait(0.04)
    assert w.resets == 2 and not w.mixer.inputs[first].masked and w.mixer.inputs[first].missed == 0
    assert any(level == 'warn' and 'replaying the episode from its reset' in text for level, text in w.logs)
    w.until(lambda: w.mixer.done, 60)
    assert w.result['theta_history'] == clean.result['theta_history']          # bit for bit
    assert [t['returns'] for t in w.learner.told] == [t['returns'] for t in clean.learner.told]
    assert all(t['available'] is None for t in w.learner.told)                  # nobody was masked
    # the plant stepped on the same controllers' commands (one DT later: the extra reset)
    assert [(s, p[0]) for s, p in w.steps] == [(s + DT, p[0]) for s, p in clean.steps]
    assert w.result['missed_ticks'] == [0, 0]
    check_invariants(w)


def test_a_controller_silent_from_the_start_is_replayed_for_once_then_masked():
    first = first_tick_selection()
    w = World(n=2)
    w.answer[first] = 'silent'
    w.start()
    w.wait(0.32)                  # its deadline: the episode is replayed from its reset
    assert w.resets == 2 and not w.mixer.inputs[first].masked
    assert w.mixer.selected == first and not w.mixer.forwarded   # the replayed tick draws it again
    w.wait(0.32)                  # and it stays silent: masked and redrawn, not replayed again
    assert w.mixer.inputs[first].masked and w.mixer.inputs[first].missed == 1 and w.resets == 2
    assert w.mixer.forwarded and w.mixer.selected != first
    assert sum('replaying the episode from its reset' in text for _, text in w.logs) == 1
    check_invariants(w)


def test_rejected_commands_are_never_forwarded_counted_and_redrawn_at_once():
    w = World(n=2, iterations=4)
    w.answer[0] = 'nan'
    w.start(run=True)   # no waiting for a timeout: a rejected command is redrawn when it arrives
    assert w.mixer.phase is Phase.FINISHED
    assert all(p[0] == 1 for p in w.forwarded())
    assert w.mixer.inputs[0].rejected >= w.mixer.ticks and w.mixer.inputs[0].missed == 0
    assert w.result['rejected_commands'][0] >= w.result['ticks']   # c0 answered NaN to every state
    assert w.diag('c0')[1] == WARN and 'rejected' in w.diag('c0')[2]
    check_invariants(w)


def test_command_limit_rejects_commands_beyond_it():
    w = World(n=2, command_limit=0.5, iterations=1)   # controller i answers the value i
    w.start(run=True)
    assert all(p[0] == 0 for p in w.forwarded()) and w.mixer.inputs[1].rejected > 0
    assert 'beyond the limit' in w.diag('c1')[2]


# -- stall and replay ------------------------------------------------------------------------------
def test_no_live_controller_stalls_with_safe_commands_and_replays_the_episode():
    w = World(n=2)
    w.start()
    w.answer = ['silent', 'silent']
    w.wait(0.1)    # the next tick finds both silent
    w.wait(0.7)
    assert w.mixer.phase is Phase.STALLED and w.diag('learner')[1] == ERROR
    iteration, told, plan = w.learner.iteration, len(w.learner.told), w.mixer.plan
    n_safe = sum(1 for e in w.effects if e[0] == 'safe')
    w.wait(1.0)    # the plant idles on safe commands, one per watchdog period at most
    safe = [e for e in w.effects if e[0] == 'safe']
    assert len(safe) - n_safe <= round(1.0 / WATCHDOG_S) + 1 and len(safe) > n_safe
    assert w.learner.iteration == iteration and len(w.learner.told) == told
    assert not [e for e in w.effects[-40:] if e[0] == 'forward']
    w.answer = ['ok', 'ok']
    w.mixer.on_command(1, w.stamp, [1.0], (1, w.stamp))
    w.pump()
    assert w.mixer.phase in (Phase.RUNNING, Phase.RESETTING)
    assert w.mixer.plan is plan            # the interrupted episode is replayed with its plan
    check_invariants(w)


# -- lock and dead-man -----------------------------------------------------------------------------
def test_lock_sends_only_safe_commands_and_unlock_replays():
    w = World(n=2, lock_topic='lock')
    w.start()
    w.mixer.on_lock(True)
    assert w.mixer.phase is Phase.LOCKED
    n_fwd = len(w.forwarded())
    w.pump()
    w.wait(0.5)
    assert len(w.forwarded()) == n_fwd
    assert w.steps[-1][1] is None   # the plant stepped on safe commands
    assert w.diag('learner')[1] == WARN
    plan = w.mixer.plan
    w.mixer.on_lock(False)
    w.pump()
    assert w.mixer.plan is plan and len(w.forwarded()) > n_fwd
    check_invariants(w)


def test_dead_man_locks_from_the_start_and_when_the_lock_topic_goes_silent():
    w = World(n=2, lock_topic='lock', lock_timeout=0.5)
    w.start()
    assert w.mixer.phase is Phase.LOCKED and not w.forwarded()
    w.mixer.on_lock(False)
    w.pump()
    assert w.mixer.phase is not Phase.LOCKED and w.forwarded()
    for _ in range(5):          # a lock message every 0.3 s keeps it unlocked
        w.wait(0.3)
        w.mixer.on_lock(False)
    assert w.mixer.phase is not Phase.LOCKED
    w.wait(0.6)
    assert w.mixer.phase is Phase.LOCKED and 'dead-man' in w.logs[-1][1] + ''.join(t for _, t in w.logs)


# -- the plant ---------------------------------------------------------------------------------------
def test_silent_plant_ends_the_run_with_exit_code_3_and_forwards_nothing_more():
    w = World(n=2, plant_timeout=2.0)
    w.start()
    w.plant_alive = False
    w.wait(0.2)
    n = len(w.forwarded())
    w.wait(1.7)
    assert w.mixer.phase is Phase.RUNNING
    w.wait(0.5)
    assert w.mixer.phase is Phase.FAILED and w.mixer.exit_code == 3 and w.ended is False
    assert 'plant_timeout' in w.logs[-1][1] and w.result['exit_code'] == 3
    w.plant_alive = True
    w.publish_state()
    w.pump()
    assert len(w.forwarded()) == n


@pytest.mark.parametrize('mode', ['refuse', 'silent'])
def test_reset_refused_or_unanswered_is_retried_then_fails(mode):
    w = World(n=2, reset_retries=2, reset_timeout=1.0)
    w.reset_mode = mode
    w.start()
    w.wait(5.0)
    assert w.mixer.phase is Phase.FAILED and w.mixer.exit_code == 3
    assert sum(1 for e in w.effects if e[0] == 'reset') == 3
    assert 'failed 3 times' in w.logs[-1][1] and ('refused' in w.logs[-1][1]) == (mode == 'refuse')
    assert not w.forwarded()


def test_reset_answered_without_its_state_is_called_again():
    w = World(n=2, reset_timeout=1.0)
    w.reset_mode = 'no_state'
    w.start()
    w.reset_mode = 'ok'
    w.wait(0.98)
    assert sum(1 for e in w.effects if e[0] == 'reset') == 1   # not before reset_timeout
    w.wait(0.04)
    kinds = [e[0] for e in w.effects]
    assert kinds.count('reset') == 2 and 'forward' not in kinds[:kinds.index('reset', 1)]
    assert any('sent no state' in text for _, text in w.logs)
    w.wait(0.1)
    assert w.forwarded()


def test_lost_command_is_resent_unchanged():
    w = World(n=2)
    w.drop_next_command = True
    w.start()
    assert w.mixer.awaiting_reward and not w.steps
    sent = w.forwarded()[-1]
    w.wait(RESEND_S + 0.05)
    assert ('resend', sent, sent[1]) in w.effects and w.steps and w.steps[0][1] == sent


def test_a_stale_reset_answer_is_ignored():
    w = World(n=2)
    w.reset_mode = 'silent'
    w.start()
    w.mixer.on_reset_done(w.mixer.reset_request + 5, True, 'episode=0 stamp_ns=1')
    assert w.mixer.phase is Phase.RESETTING


# -- realtime mode -----------------------------------------------------------------------------------
def test_realtime_forwards_only_fresh_valid_commands():
    w = World(n=2, mode='realtime', reset_service='', iterations=1)
    w.mixer.start()
    w.mixer.on_command(0, 0, [0.0], (0, 0))
    w.mixer.on_command(1, 0, [math.nan], ('nan', 0))
    for _ in range(3):
        w.mixer.on_realtime_tick()
    assert w.forwarded() == [(0, 0)] * 3
    w.clock.advance(0.5)  # older than the 0.3 s timeout: safe command instead
    w.mixer.on_realtime_tick()
    assert w.forwarded() == [(0, 0)] * 3 and w.effects[-1][0] == 'safe'


# -- properties ------------------------------------------------------------------------------------
events = st.lists(st.one_of(
    st.tuples(st.just('wait'), st.floats(0.0, 1.5)),
    st.tuples(st.just('answer'), st.integers(0, 2), st.sampled_from(['ok', 'silent', 'nan'])),
    st.tuples(st.just('lock'), st.booleans()),
    st.tuples(st.just('plant'), st.booleans()),
    st.tuples(st.just('reset'), st.sampled_from(['ok', 'refuse', 'silent', 'no_state'])),
    st.tuples(st.just('drop'), st.just(True)),
), max_size=25)


@settings(max_examples=150, deadline=None)
@given(script=events)
def test_any_sequence_of_faults_keeps_the_protocol(script):
    """Whatever happens around it, the mixer changes phase only along the table, forwards only
    the selected controller's valid command for the tick, and learns only from whole episodes."""
    w = World(n=3, lock_topic='lock', plant_timeout=3.0, reset_timeout=0.5, reset_retries=2)
    w.start()
    for ev in script:
        if ev[0] == 'wait':
            w.wait(ev[1])
        elif ev[0] == 'answer':
            w.answer[ev[1]] = ev[2]
        elif ev[0] == 'lock':
            w.mixer.on_lock(ev[1])
            w.pump()
        elif ev[0] == 'plant':
            w.plant_alive = ev[1]
        elif ev[0] == 'reset':
            w.reset_mode = ev[1]
        else:
            w.drop_next_command = True
        if w.mixer.done:
            break
    check_invariants(w)
    for told in w.learner.told:
        sel = np.asarray(told['selections'])
        assert (sel >= 0).all(), 'an episode with a tick nobody answered was told to the learner'
        if told['available'] is not None:
            avail = np.asarray(told['available'])[0]
            assert avail[np.arange(sel.shape[1]), sel[0]].all(), 'a masked controller was recorded as applied'
    assert w.mixer.ticks <= len(w.steps)   # every tick counted is a step the plant took


# -- deploy: learning off, freeze, runtime changes ---------------------------------------------------
def test_learning_off_mixes_the_given_theta_and_tells_nothing():
    w = World(n=2, learning=False, theta=[0.0, 3.0])
    w.start()
    w.wait(2.0)
    assert w.mixer.ticks > 40 and not w.learner.told and w.learner.iteration == 0
    picks = [i for i, _ in w.selected()]
    share = picks.count(1) / len(picks)          # softmax([0, 3]) gives c1 0.953
    assert 0.85 < share <= 1.0, share
    assert dict(w.diag('learner')[4])['mode'] == 'deploy'


def test_on_finish_freeze_keeps_mixing_with_the_learned_theta():
    w = World(n=2, iterations=2, on_finish='freeze')
    w.start(run=False)
    w.wait(3.0)
    assert w.mixer.phase is Phase.RUNNING and w.ended is None and w.result['iterations'] == 2
    ticks = w.mixer.ticks
    w.wait(1.0)
    assert w.mixer.ticks > ticks and w.learner.iteration == 2 and len(w.learner.told) == 4
    assert dict(w.diag('learner')[4])['mode'] == 'frozen'


def test_switching_learning_off_mid_episode_keeps_the_plan_for_later():
    w = World(n=2)
    w.start()
    w.wait(0.04)
    plan = w.mixer.plan
    assert w.mixer.player.t > 0 and plan is not None
    w.mixer.set_learning(False)
    w.wait(0.5)
    assert not w.learner.told and w.mixer.plan is plan    # the interrupted episode was not told
    w.mixer.set_learning(True)
    w.wait(1.0)
    assert w.learner.told and w.mixer.plan is not plan and w.learner.iteration >= 1


def test_reconfigure_applies_dynamic_settings():
    w = World(n=2)
    w.start()
    cfg = MixerConfig.from_params(dict(MIXER_DEFAULTS, controllers=['c0', 'c1'], estimator='score', episodes=2,
                                       episode_length=4, learning_rate=0.25, command_limit=0.5,
                                       dwell_ticks=3, **{'inputs.c0.timeout': 2.0, 'inputs.c1.timeout': 0.3}))
    w.mixer.reconfigure(cfg)
    assert w.learner.learning_rate == 0.25 and w.mixer.player.dwell == 3
    assert w.mixer.inputs[0].timeout == 2.0 and w.mixer.limit == 0.5
    w.wait(1.0)
    assert all(p[0] == 0 for p in w.forwarded()[-10:])    # c1 answers 1.0 > 0.5: rejected now


# -- the plant moved from outside --------------------------------------------------------------------
def test_reset_from_outside_drops_the_episode_replays_it_and_keeps_learning():
    w = World(n=2, iterations=2)
    w.start()                      # the first tick's command is on its way to the plant
    plan = w.mixer.plan
    w.outside_reset()              # ... which someone resets meanwhile: the command is now stale
    w.wait(JUMP_S - 0.1)
    assert w.mixer.outside_moves == 0 and w.mixer.awaiting_reward   # the reward may still come
    w.until(lambda: w.mixer.outside_moves == 1, 0.2)
    assert any('moved without' in t for _, t in w.logs)
    assert w.mixer.plan is plan and not w.learner.told        # dropped, not told: replayed
    assert sum(1 for e in w.effects if e[0] == 'reset') == 2   # the replay starts with its own reset
    w.until(lambda: w.mixer.done, 20.0)
    assert w.mixer.phase is Phase.FINISHED and w.result['outside_moves'] == 1
    assert all(len(t['selections'][0]) == 4 for t in w.learner.told)
    check_invariants(w)


def test_a_state_before_the_tick_was_answered_is_a_move_from_outside():
    w = World(n=2)
    w.answer = ['silent', 'silent']
    w.start()
    w.outside_reset()
    assert w.mixer.outside_moves == 1 and w.mixer.phase is Phase.RESETTING


def test_reset_storm_pauses_then_resumes():
    w = World(n=2)
    w.start()
    for _ in range(3):             # JUMP_S apart: within the storm window
        w.outside_reset()
        w.wait(JUMP_S + 0.1)
    assert w.mixer.phase is Phase.PAUSED and w.diag('learner')[1] == ERROR
    n = len(w.forwarded())
    w.wait(2.0)
    assert len(w.forwarded()) == n and w.steps[-1][1] is None   # safe commands only
    w.wait(3.5)
    assert w.mixer.phase is not Phase.PAUSED and len(w.forwarded()) > n
    check_invariants(w)


def test_an_input_with_a_second_publisher_is_not_forwarded_while_it_lasts():
    w = World(n=2)
    w.start()
    w.wait(0.2)
    w.publishers[0], w.rogue[0] = 2, True   # a rogue publishes on c0's topic too
    n = len(w.forwarded())
    w.wait(1.0)
    # c0's own command may still go out for the first tick (it came before the rogue's, in c0's
    # run of sequence numbers); from the rogue's first command on, nothing of c0's input
    assert not any(p[0] == 'rogue' for p in w.forwarded())
    assert all(p[0] == 1 for p in w.forwarded()[n + 1:]) and len(w.forwarded()) > n + 1
    assert w.diag('c0')[1] == ERROR and '2 publishers' in w.diag('c0')[2]
    assert w.mixer.inputs[0].intruded > 0 and any('another node publishes' in t for _, t in w.logs)
    w.rogue[0] = False             # the rogue stops sending but stays matched: still not forwarded
    w.wait(1.0)
    assert all(p[0] == 1 for p in w.forwarded()[n + 1:]) and w.diag('c0')[1] == ERROR
    w.publishers[0] = 1
    w.wait(1.0)
    assert any(p[0] == 0 for p in w.forwarded()[n:]) and w.diag('c0')[1] == OK
    check_invariants(w)


def test_a_restarted_controller_is_forwarded_while_its_dead_writer_is_still_matched():
    """SIGKILL leaves the dead writer matched until DDS times its participant out (~20 s in Fast
    DDS); the new writer numbers from 1 again. One writer sends: after SINGLE_WRITER_RUN commands
    in a run the input is forwarded again, with WARN (not ERROR) in /diagnostics."""
    from improper_mixer.mixer import SINGLE_WRITER_RUN
    w = World(n=2)
    w.start()
    w.wait(0.5)
    w.publishers[0], w.seq[0] = 2, 0     # the restarted process's writer, the dead one still matched
    n = len(w.forwarded())
    w.wait(1.0)
    c0 = [k for k, p in enumerate(w.forwarded()[n:]) if p[0] == 0]
    assert c0, 'the restarted controller is never forwarded'
    assert w.mixer.inputs[0].intruded <= SINGLE_WRITER_RUN   # only the commands before the run was long enough
    level, text = w.diag('c0')[1:3]
    assert level == WARN and 'from one writer' in text, (level, text)
    assert not any('interleave' in t for _, t in w.logs)
    check_invariants(w)


@pytest.mark.parametrize('burst', [1, 5])
def test_a_second_live_writer_is_never_forwarded_even_in_bursts(burst):
    """A rogue that answers each state ``burst`` times in a row (its own run of sequence numbers)
    still interleaves with the controller: none of its commands is ever forwarded."""
    w = World(n=2)
    w.start()
    w.wait(0.2)
    w.publishers[0] = 2
    original = w.publish_state

    def publish_with_bursts():
        original()
        for _ in range(burst - 1):
            w.rogue_seq[0] += 1
            w.mixer.on_command(0, w.stamp, [9.0], ('rogue', w.stamp), 2, seq=w.rogue_seq[0])
    w.publish_state = publish_with_bursts
    w.rogue[0] = True
    w.wait(2.0)
    assert not any(p[0] == 'rogue' for p in w.forwarded())
    assert all(p[0] == 1 for p in w.forwarded()[-20:]) and w.diag('c0')[1] == ERROR
    check_invariants(w)


def test_without_sequence_numbers_a_second_publisher_blocks_the_input():
    """An RMW that gives no publication sequence number (None): nothing tells one writer from
    two, so a second publisher blocks the input while it lasts."""
    w = World(n=2)
    w.start()
    w.wait(0.2)
    original = w.mixer.on_command
    w.mixer.on_command = lambda *a, **k: original(*a, **{**k, 'seq': None})
    w.publishers[0] = 2
    n = len(w.forwarded())
    w.wait(1.0)
    assert all(p[0] == 1 for p in w.forwarded()[n:]) and w.diag('c0')[1] == ERROR


def test_a_command_limit_that_rejects_everything_ends_the_run_with_exit_code_2():
    w = World(n=2, command_limit=1e-3, plant_timeout=2.0)   # c1 answers 1.0; c0 answers 0.0 ...
    w.answer[0] = 'nan'                                      # ... and NaN: nothing is valid
    w.start()
    w.wait(1.5)
    assert w.mixer.phase is Phase.STALLED
    w.wait(1.0)
    assert w.mixer.phase is Phase.FAILED and w.mixer.exit_code == 2
    assert 'command_limit' in w.logs[-1][1] and 'rejected' in w.logs[-1][1]


def test_non_finite_reward_drops_the_episode_and_a_refused_update_ends_the_run():
    w = World(n=2)
    w.start()
    w.mixer.on_reward(w.mixer.tick_stamp, math.nan, False)
    assert w.mixer.bad_rewards == 1 and w.mixer.phase is Phase.RESETTING and not w.learner.told

    class Refusing(SpyLearner):
        def tell(self, returns, **kw):
            raise ValueError('non-finite gradient')
    w2 = World(n=2)
    w2.learner = Refusing(w2.cfg.learner.build(2))
    w2.mixer.learner = w2.learner
    w2.start()
    w2.wait(1.0)
    assert w2.mixer.phase is Phase.FAILED and w2.mixer.exit_code == 3 and w2.ended is False
    assert 'refused the update (non-finite gradient); theta kept' in w2.logs[-1][1]


def test_result_files_are_strict_json(tmp_path):
    import json as _json

    from improper_mixer.files import atomic_write_json
    atomic_write_json(str(tmp_path / 'r.json'), {'p': [0.5, math.nan], 'v': -math.inf, 'ok': 1.0})
    text = (tmp_path / 'r.json').read_text()
    assert 'NaN' not in text and 'Infinity' not in text
    assert _json.loads(text, parse_constant=lambda c: pytest.fail(c)) == {'p': [0.5, None], 'v': None, 'ok': 1.0}
