"""The mixer's ROS-free logic: parameter validation, command validation, the episode player."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from improper_mixer.learners import make_learner
from improper_mixer.mixer import EpisodePlayer, MixerConfig, command_is_valid
from improper_mixer.rollout import OfflineRunner
from improper_mixer.scenarios import MIXER_DEFAULTS
from improper_mixer.streams import PLANT, EpisodeStream
from sim_nodes.finite_mdps import chain_controllers, chain_mdp


def params(**kw):
    p = dict(MIXER_DEFAULTS)
    p['controllers'] = ['a', 'b']
    p.update(kw)
    return p


def test_defaults_are_valid():
    cfg = MixerConfig.from_params(params())
    assert cfg.controllers == ('a', 'b')
    assert [i.topic for i in cfg.inputs] == ['a/command', 'b/command']
    assert all(i.timeout == 0.5 for i in cfg.inputs)


@pytest.mark.parametrize('key,value,needle', [
    ('controllers', [], 'controllers'),
    ('controllers', ['a', 'a'], 'duplicate'),
    ('controllers', ['1x'], 'valid ROS name'),
    ('learning_rate', 0.0, 'learning_rate'),
    ('learning_rate', -1e-3, 'learning_rate'),
    ('episode_length', 0, 'episode_length'),
    ('gamma', 1.0, 'gamma'),
    ('estimator', 'exact', 'estimator'),
    ('estimator', 'adam', 'estimator'),
    ('mode', 'fast', 'mode'),
    ('runs', 0, 'runs'),
    ('dwell_ticks', 0, 'dwell_ticks'),
    ('seed', -1, 'seed'),
    ('rate', float('nan'), 'rate'),
    ('output_topic', '', 'output_topic'),
])
def test_bad_parameter_is_named(key, value, needle):
    with pytest.raises(ValueError, match=needle):
        MixerConfig.from_params(params(**{key: value}))


def test_resume_needs_checkpoint_path():
    with pytest.raises(ValueError, match='checkpoint_path'):
        MixerConfig.from_params(params(resume=True))


@settings(max_examples=200, deadline=None)
@given(key=st.sampled_from(['learning_rate', 'runs', 'rollouts', 'episodes', 'episode_length',
                            'dwell_ticks', 'rate', 'reset_timeout']),
       value=st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10, 10)))
def test_numeric_parameters_property(key, value):
    """Any value is either accepted as a positive finite number or refused naming the parameter."""
    try:
        cfg = MixerConfig.from_params(params(**{key: value}))
    except ValueError as exc:
        assert key in str(exc)
        return
    got = getattr(cfg.learner if hasattr(cfg.learner, key) else cfg, key)
    assert math.isfinite(got) and got > 0


@settings(max_examples=200, deadline=None)
@given(fx=st.floats(allow_nan=True, allow_infinity=True), limit=st.floats(0.1, 100))
def test_command_validation_property(fx, limit):
    from geometry_msgs.msg import WrenchStamped
    msg = WrenchStamped()
    msg.wrench.force.x = fx
    ok, reason = command_is_valid(msg, limit)
    assert ok == (math.isfinite(fx) and abs(fx) <= limit)
    assert ok or reason


def test_command_validation_arrays():
    from sensor_msgs.msg import JointState
    msg = JointState()
    msg.position = [0.0, 1.0]
    assert command_is_valid(msg)[0]
    msg.position = [0.0, float('nan')]
    assert not command_is_valid(msg)[0]


def _play_like_the_graph(runner_kw, learner, n_iterations):
    """Drive the learner one episode at a time through EpisodePlayer, as the mixer node does."""
    mdp = chain_mdp(0.9)
    _, ctrls = chain_controllers()
    T = runner_kw['episode_length']
    stride = mdp.start_noise_dim + T * mdp.step_noise_dim
    plant_stream = EpisodeStream(runner_kw['seed'], PLANT, stride)
    player = EpisodePlayer(2, T, 0.9, runner_kw['seed'], runner_kw.get('dwell_ticks', 1))
    resets = 0
    thetas = []
    while learner.iteration < n_iterations:
        plan = learner.ask()
        player.begin(plan)
        plant_stream.start(resets)
        resets += 1
        state = mdp.reset(plant_stream.draw(mdp.start_noise_dim)[None], np.array([resets - 1]))
        while True:
            m = player.select()
            action = ctrls[m].act(state)
            state, r, term = mdp.step(action, plant_stream.draw(mdp.step_noise_dim)[None])
            if player.record(float(r[0]), bool(term[0])):
                break
        if player.tell(learner) is not None:
            thetas.append(learner.theta.copy())
    return np.array(thetas)


@pytest.mark.parametrize('estimator,dwell', [('score', 1), ('paper', 1), ('two-sided', 2)])
def test_episode_player_reproduces_offline_runner(estimator, dwell):
    """The per-tick mixer logic gives bit-identical theta to the batched offline runner."""
    kw = dict(episode_length=40, gamma=0.9, seed=11, dwell_ticks=dwell)
    mk = dict(gamma=0.9, learning_rate=0.5, seed=11, runs=3, rollouts=2, episodes=6)
    offline = make_learner(2, estimator, **mk)
    mdp = chain_mdp(0.9)
    _, ctrls = chain_controllers()
    runner = OfflineRunner(mdp, ctrls, common_random_numbers=False, **kw)
    off = []
    for _ in range(4):
        runner.iterate([offline])
        off.append(offline.theta.copy())
    graph = _play_like_the_graph(kw, make_learner(2, estimator, **mk), 4)
    np.testing.assert_array_equal(np.array(off), graph)


def test_masked_selection_frequencies():
    """With a controller masked, draws follow softmax renormalised over the others (chi-square)."""
    learner = make_learner(3, 'score', episodes=1, seed=3, theta0=0.0)
    plan = learner.ask()
    player = EpisodePlayer(3, 20000, 0.9, seed=5)
    player.begin(plan)
    avail = np.array([True, False, True])
    counts = np.zeros(3)
    for _ in range(20000):
        counts[player.select(avail)] += 1
        player.record(0.0)
    assert counts[1] == 0
    expected = np.array([0.5, 0.5]) * counts.sum()
    assert stats.chisquare(counts[[0, 2]], expected).pvalue > 1e-3
    assert player.available[:, 1].sum() == 0


def test_no_controller_available_returns_minus_one():
    learner = make_learner(2, 'score', episodes=1)
    player = EpisodePlayer(2, 5, 0.9, seed=0)
    player.begin(learner.ask())
    assert player.select(np.array([False, False])) == -1


def test_reward_must_be_finite():
    learner = make_learner(2, 'score', episodes=1)
    player = EpisodePlayer(2, 5, 0.9, seed=0)
    player.begin(learner.ask())
    player.select()
    with pytest.raises(ValueError, match='finite'):
        player.record(float('nan'))
