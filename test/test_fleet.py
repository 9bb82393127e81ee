"""The fleet protocol (improper_mixer.fleet), pure: N simulated groups, any arrival order, faults.

Each simulated group plays the plan it is given with the offline rollout (one episode: plant block
``plan.episode``, selection block ``plan.noise_key``); the learner's theta sequence must equal the
offline experiment's bit for bit whatever N and whatever order the results come in.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from improper_mixer import fleet
from improper_mixer.experiments import Experiment
from improper_mixer.plant import noise_stride
from improper_mixer.rollout import rollout
from improper_mixer.streams import PLANT, SELECTION, BlockStream

S = 1_000_000_000


def offline_thetas(exp: Experiment, iterations: int) -> list:
    learner = exp.learner(0)
    runner = exp.runner(1)
    for _ in range(iterations):
        runner.iterate([learner])
    return learner.theta_history()


class SimGroup:
    """A group as the learner sees it: plays a plan with the offline rollout (one episode)."""

    def __init__(self, name, exp):
        self.name, self.exp = name, exp

    def play(self, plan: fleet.FleetPlan) -> str:
        e = self.exp
        # fresh readers: a group jumps to the plan's blocks, whatever it played before
        plant_noise = BlockStream(e.seed, PLANT, noise_stride(e.plant, e.episode_length), 0).blocks([plan.episode])
        uniforms = BlockStream(e.seed, SELECTION, e.episode_length, 0).blocks([plan.noise_key])
        batch = rollout(e.plant, e.controllers, np.array(plan.probabilities)[None], e.episode_length, e.gamma,
                        plant_noise, uniforms, e.dwell_ticks, np.array([plan.episode]))
        res = fleet.EpisodeResult(self.name, plan.ident, float(batch.returns[0]), batch.selections[0],
                                  batch.rewards[0], batch.sampled[0], None, int(batch.lengths[0]))
        return fleet.result_message(res)   # through the JSON of the wire


def run_fleet(exp, iterations, n_groups, order_seed, kill=None):
    """Drive a FleetLearner with n simulated groups; results arrive in a random order.
    ``kill=(group, after)``: that group dies holding its plan after ``after`` results."""
    rng = np.random.default_rng(order_seed)
    fl = fleet.FleetLearner(exp.learner(0), session=7, iterations=iterations, group_timeout=5.0)
    groups = {f'/g{i}/mixer': SimGroup(f'/g{i}/mixer', exp) for i in range(n_groups)}
    now = 0
    inflight = []   # (group, plan)
    for g in groups:
        inflight += [(g, p) for p in fl.on_status(g, True, None, now)]
    played = {g: 0 for g in groups}
    dead = set()
    while not fl.finished:
        now += S // 100
        assert inflight, 'no work out and not finished: the protocol stalled'
        g, plan = inflight.pop(int(rng.integers(len(inflight))))
        if g in dead:
            continue
        if kill is not None and g == kill[0] and played[g] == kill[1]:
            dead.add(g)          # dies holding this plan: no result, no status
            now += 6 * S         # the others' statuses keep them alive
            for other in groups:
                if other not in dead:
                    fl.last_seen[other] = now
            gone = fl.on_timer(now)
            assert gone == [(g, plan.index, 'silent')]
            inflight += [(h, p) for p in fl.assign_idle() for h in [p.group]]
            continue
        played[g] += 1
        res = fleet.read_result(groups[g].play(plan), exp.M, exp.episode_length)
        accepted, record, plans, why = fl.on_result(res, now)
        assert accepted, why
        inflight += [(p.group, p) for p in plans]
    return fl.learner.theta_history(), fl


@pytest.mark.parametrize('estimator,extra', [('score', {'episodes': 5, 'learning_rate': 0.05}),
                                             ('paper', {'runs': 3, 'rollouts': 2, 'learning_rate': 0.05})])
@pytest.mark.parametrize('n_groups', [1, 2, 3, 5])
def test_theta_sequence_is_the_offline_one_for_any_n_and_order(estimator, extra, n_groups):
    exp = Experiment('queues-equal', estimator=estimator, episode_length=20, plant_crn=False, **extra)
    want = offline_thetas(exp, 4)
    got, fl = run_fleet(exp, 4, n_groups, order_seed=n_groups)
    assert len(got) == len(want) == 5
    for a, b in zip(got, want):
        assert np.array_equal(a, b), (a, b)
    assert fl.ignored == 0


def test_cartpole_with_falling_episodes_is_bit_identical():
    exp = Experiment('cartpole-asymmetric', estimator='score', episodes=4, learning_rate=0.05, episode_length=60)
    want = offline_thetas(exp, 3)
    got, _ = run_fleet(exp, 3, 3, order_seed=11)
    for a, b in zip(got, want):
        assert np.array_equal(a, b)


def test_a_group_that_dies_holding_a_plan_loses_it_to_another_and_numbers_stay():
    exp = Experiment('queues-equal', estimator='score', episodes=6, learning_rate=0.05, episode_length=20,
                     plant_crn=False)
    want = offline_thetas(exp, 3)
    got, fl = run_fleet(exp, 3, 3, order_seed=3, kill=('/g1/mixer', 2))
    for a, b in zip(got, want):
        assert np.array_equal(a, b)
    assert fl.reassigned == 1


def _learner(episodes=3):
    exp = Experiment('queues-equal', estimator='score', episodes=episodes, learning_rate=0.05, episode_length=10)
    return exp, fleet.FleetLearner(exp.learner(0), session=5, iterations=2, group_timeout=2.0)


def _result(exp, plan, group=None, ident=None):
    g = SimGroup(group or plan.group, exp)
    text = json.loads(g.play(plan))
    if ident is not None:
        text.update(zip(('session', 'iteration', 'index', 'attempt'), ident))
    return fleet.read_result(json.dumps(text), exp.M, exp.episode_length)


def test_late_result_of_a_reassigned_plan_is_ignored():
    exp, fl = _learner()
    [a] = fl.on_status('/a', True, None, 0)
    fl.on_status('/b', True, None, 0)
    fl.last_seen['/b'] = 3 * S
    assert fl.on_timer(3 * S) == [('/a', 0, 'silent')]
    [c] = fl.on_status('/c', True, None, 3 * S)
    assert (c.index, c.attempt) == (0, 1)
    accepted, _, _, why = fl.on_result(_result(exp, a), 3 * S)   # /a was only slow
    assert not accepted and 'reassigned' in why
    assert fl.on_result(_result(exp, c), 3 * S)[0]
    assert fl.ignored == 1


def test_results_of_another_session_or_twice_are_ignored():
    exp, fl = _learner()
    [a] = fl.on_status('/a', True, None, 0)
    res = _result(exp, a)
    assert fl.on_result(res, 0)[0]
    assert fl.on_result(res, 0)[3] == 'plan 0 is already in'
    [b] = fl.on_status('/b', True, None, 0)
    other = _result(exp, b, ident=(99, b.iteration, b.index, b.attempt))
    accepted, _, _, why = fl.on_result(other, 0)
    assert not accepted and 'another learner session' in why


def test_a_group_that_asks_again_while_holding_a_plan_gets_the_same_one():
    exp, fl = _learner()
    [a] = fl.on_status('/a', True, None, 0)
    [again] = fl.on_status('/a', True, None, S)          # the plan message was lost
    assert again == a
    # but when its status says it finished that plan, its result is on the way: new work
    [nxt] = fl.on_status('/a', True, a.ident, S)
    assert nxt.index == 1
    assert fl.on_result(_result(exp, a), S)[0]          # and the result still counts


def test_groups_that_wait_get_the_next_iteration_when_it_is_planned():
    exp, fl = _learner(episodes=2)
    [a] = fl.on_status('/a', True, None, 0)
    [b] = fl.on_status('/b', True, None, 0)
    assert fl.on_status('/late', True, None, 0) == []   # nothing left in this iteration
    assert fl.on_result(_result(exp, a), 0)[1] is None
    accepted, record, plans, _ = fl.on_result(_result(exp, b), 0)
    assert record is not None and record.iteration == 1
    assert sorted(p.group for p in plans) == ['/b', '/late']   # the finisher first, then the waiting one
    assert {p.iteration for p in plans} == {1}


def test_checkpoint_resume_replays_the_interrupted_iteration():
    exp, fl = _learner(episodes=3)
    plans = [fl.on_status(f'/g{i}', True, None, 0)[0] for i in range(3)]
    for p in plans:
        nxt = fl.on_result(_result(exp, p), 0)[2]
    p1 = nxt[0]                                          # iteration 1 under way
    assert (p1.iteration, p1.index) == (1, 0)
    state = json.loads(json.dumps(fl.learner.state_dict()))
    learner = exp.learner(0)
    learner.load_state_dict(state)
    resumed = fleet.FleetLearner(learner, session=6, iterations=2)
    [q1] = resumed.on_status('/g5', True, None, 0)
    assert (q1.iteration, q1.index, q1.episode, q1.noise_key) == (p1.iteration, p1.index, p1.episode, p1.noise_key)
    assert q1.probabilities == p1.probabilities and q1.session == 6


def test_client_asks_once_plays_the_offered_plan_and_sends_the_result():
    sent = []
    now = [0]
    c = fleet.FleetClient('/g/mixer', 2, lambda t: sent.append(('status', json.loads(t))),
                          lambda t: sent.append(('result', json.loads(t))), lambda: now[0], learner_timeout=2.0)
    assert c.ask() is None and sent[-1][0] == 'status' and sent[-1][1]['idle']
    assert not c.gone()                                  # never heard: waiting, not orphaned
    c.on_theta({'session': 1, 'iteration': 0, 'finished': False, 'theta': [0.0, 1.0],
                'probabilities': [0.25, 0.75], 'episode_length': 3})
    plan = fleet.FleetPlan('/g/mixer', 1, 0, 4, 0, 17, 9, (0.0, 1.0), (0.25, 0.75))
    assert not c.on_plan(fleet.FleetPlan('/other/mixer', *list(plan.__dict__.values())[1:]))
    assert c.on_plan(plan)
    rp = c.ask()
    assert (rp.noise_key, rp.index) == (9, 4) and c.plan_episode(rp) == 17
    assert not c.on_plan(plan)                           # a resend of the plan under way
    c.tell([1.5], selections=np.array([[0, 1, -1]]), rewards=np.array([[0.5, 1.0, 0.0]]),
           sampled=np.array([[True, True, False]]))
    kind, res = sent[-1]
    assert kind == 'result' and res['index'] == 4 and res['ticks'] == 2 and res['return'] == 1.5
    n = len(sent)
    assert c.ask() is None and len(sent) == n            # the result was the request
    assert json.loads(c.status())['done'] == [1, 0, 4, 0]
    now[0] = 3 * S
    assert c.gone()


@pytest.mark.parametrize('text', ['', '[]', '{"group": 1}', '{"group": "/g", "session": 1}', 'nan'])
def test_malformed_messages_are_refused_with_a_reason(text):
    with pytest.raises(ValueError):
        fleet.read_plan(text, 2)
    with pytest.raises(ValueError):
        fleet.read_result(text, 2, 3)


def test_a_result_of_the_wrong_shape_is_refused():
    res = fleet.EpisodeResult('/g', (1, 0, 0, 0), 1.0, np.zeros(4, int), np.zeros(4), np.zeros(4, bool), None, 4)
    with pytest.raises(ValueError, match='shapes'):
        fleet.read_result(fleet.result_message(res), 2, 5)


def test_floats_survive_the_wire_exactly():
    rng = np.random.default_rng(0)
    x = rng.normal(size=1000) * 10.0 ** rng.integers(-300, 300, size=1000)
    res = fleet.EpisodeResult('/g', (1, 0, 0, 0), float(x[0]), np.zeros(1000, int), x, np.ones(1000, bool), None, 1000)
    back = fleet.read_result(fleet.result_message(res), 2, 1000)
    assert np.array_equal(back.rewards, x) and back.ret == x[0]


def test_the_first_plans_wait_for_the_groups_a_run_starts():
    exp = Experiment('queues-equal', estimator='score', episodes=4, learning_rate=0.05, episode_length=10)
    fl = fleet.FleetLearner(exp.learner(0), session=1, iterations=1, wait_for_groups=3)
    assert fl.on_status('/a', True, None, 0) == [] and fl.on_status('/b', True, None, 0) == []
    plans = fl.on_status('/c', True, None, 0)
    assert [(p.group, p.index) for p in plans] == [('/a', 0), ('/b', 1), ('/c', 2)]
    assert [p.index for p in fl.on_status('/late', True, None, 0)] == [3]   # a late joiner gets work


class _Out:
    """The mixer's effects, recorded (no ROS)."""

    def __init__(self):
        self.calls = []

    def __getattr__(self, name):
        return lambda *a, **k: self.calls.append((name, a))


def test_a_group_whose_learner_goes_silent_mixes_with_the_last_theta_and_says_so():
    from improper_mixer.config import MIXER_DEFAULTS, MixerConfig
    from improper_mixer.mixer import Mixer, Phase
    now = [0]
    cfg = MixerConfig.from_params({**MIXER_DEFAULTS, 'controllers': ['a', 'b'], 'fleet_learner': '/ns/learner',
                                   'learner_timeout': 2.0, 'episode_length': 3})
    sent = []
    client = fleet.FleetClient('/ns/g/mixer', 2, sent.append, sent.append, lambda: now[0], 2.0)
    out = _Out()
    mixer = Mixer(cfg, client, out, lambda: now[0], lambda: now[0])
    mixer.start()
    assert mixer.phase is Phase.IDLE and json.loads(sent[-1])['idle']      # no plan yet: it asks
    client.on_theta({'session': 3, 'iteration': 2, 'finished': False, 'theta': [0.0, 2.0],
                     'probabilities': [0.1, 0.9], 'mean_return': 1.0, 'episodes': 4})
    now[0] += 1 * S
    mixer.on_timer()
    assert mixer.phase is Phase.IDLE                                        # heard 1 s ago: waits
    now[0] += 2 * S
    mixer.on_timer()                                                        # 3 s of silence: orphaned
    assert mixer.orphaned and mixer.phase is Phase.RESETTING and not mixer.episode_learns
    assert mixer.player.plan.probabilities.tolist() == [0.1, 0.9]           # the last theta's mixture
    assert any(c[0] == 'log' and 'mixing with its last theta' in c[1][1] for c in out.calls)
    learner_row = [r for r in mixer.diagnostics() if r[0] == 'mixer: learner'][0]
    assert learner_row[1] == 1 and 'orphaned' in learner_row[2]            # WARN, and says why
    # the learner is back with a plan: the next episode learns again
    client.on_plan(fleet.FleetPlan('/ns/g/mixer', 3, 2, 0, 0, 40, 40, (0.0, 2.0), (0.1, 0.9)))
    mixer.phase = Phase.RUNNING
    mixer._end_episode()
    assert not mixer.orphaned and mixer.episode_learns and mixer.reset_episode == 40


@pytest.mark.parametrize('params,match', [
    ({'fleet_learner': 'learner'}, 'fully qualified node name'),
    ({'fleet_learner': '/ns/learner/'}, 'fully qualified node name'),
    ({'fleet_learner': '/ns/1learner'}, 'fully qualified node name'),
    ({'fleet_learner': '/ns/learner', 'checkpoint_path': '/tmp/c.json'}, 'keeps no learner state'),
    ({'learner_timeout': 0.0}, "'learner_timeout' must be > 0"),
])
def test_fleet_parameters_are_checked(params, match):
    from improper_mixer.config import MIXER_DEFAULTS, MixerConfig
    with pytest.raises(ValueError, match=match):
        MixerConfig.from_params({**MIXER_DEFAULTS, 'controllers': ['a', 'b'], **params})


def test_a_group_paused_too_long_gives_its_plan_back_but_stays_a_group():
    exp, fl = _learner()
    [a] = fl.on_status('/a', True, None, 0)
    assert fl.on_status('/a', False, None, 1 * S, paused=True) == []     # locked: its plan waits
    assert fl.on_timer(2 * S) == []                                       # not for long yet
    fl.on_status('/a', False, None, 3 * S, paused=True)
    assert fl.on_timer(int(3.5 * S)) == [('/a', 0, 'paused')]
    assert '/a' in fl.live_groups()
    [b] = fl.on_status('/b', True, None, 4 * S)
    assert (b.index, b.attempt) == (0, 1)
    assert not fl.on_result(_result(exp, a), 5 * S)[0]                    # played after the unlock: ignored


def test_a_group_that_leaves_gives_its_plan_to_another_at_once():
    exp, fl = _learner(episodes=2)
    [a] = fl.on_status('/a', True, None, 0)
    assert fl.on_status('/b', True, None, 0)[0].index == 1
    fl.on_result(_result(exp, fl._plan(1, '/b')), 0)               # /b is idle again, waiting
    plans = fl.on_status('/a', False, None, S, leaving=True)         # /a stops (SIGINT) holding plan 0
    assert [(p.group, p.index, p.attempt) for p in plans] == [('/b', 0, 1)]
    assert fl.live_groups() == ['/b']
