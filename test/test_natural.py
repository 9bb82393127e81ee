"""Tests of the natural-gradient learner, its estimators, the bandit baselines and divergence refusal.

Statistics use fixed seeds and state their tolerance (4 standard errors of a mean of independent
estimates). Exact references: :func:`improper_mixer.exact.value_and_gradient` on a random 4-state
MDP with 3 controllers (gamma 0.5, T = 40, truncation 0.5^40 * 2 below 1e-11) and the paper's
chain (gamma 0.9, T = 200).
"""
from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from improper_mixer import estimators as est
from improper_mixer.exact import TabularController, value, value_and_gradient
from improper_mixer.learners import (DivergenceError, Exp3, LearnerSettings, NaturalPG, ProjectionFreePG, UCB1,
                                     make_learner)
from improper_mixer.plant import noise_stride
from improper_mixer.policy import softmax
from improper_mixer.rollout import OfflineRunner, rollout
from improper_mixer.streams import PLANT, SELECTION, BlockStream
from test_estimators import problem
from test_learners import BernoulliBandit
from sim_nodes.finite_mdps import chain_controllers, chain_mdp


def play(mdp, controllers, probs, n, T, seed, first=0):
    """n episodes of the mixture probs (M,), episode blocks first..first+n-1."""
    keys = first + np.arange(n)
    sel = BlockStream(seed, SELECTION, T).blocks(keys)
    pn = BlockStream(seed, PLANT, noise_stride(mdp, T)).blocks(keys)
    return rollout(mdp, controllers, np.tile(probs, (n, 1)), T, mdp.gamma, pn, sel)


def batch_parts(batch, probs, gamma):
    q = np.broadcast_to(est.tick_probabilities(probs), batch.selections.shape + (len(probs),))
    togo = est.reward_to_go(batch.rewards, gamma)
    feats = est.baseline_features(batch.selections, batch.rewards, batch.sampled, q, gamma)
    return q, togo, feats


# -- estimators ---------------------------------------------------------------------------------------

@pytest.mark.parametrize('name', ['chain', 'random'])
def test_score_gradient_with_the_learned_baseline_is_unbiased(name):
    """g = sum_t (e_m - pi)(G_t - features_t beta), beta fitted on independent episodes: E g = grad V."""
    mdp, K, controllers, theta, T = problem(name)
    p = softmax(theta)
    _, grad = value_and_gradient(mdp, K, theta)
    fit = play(mdp, controllers, p, 500, T, seed=1)
    q, togo, feats = batch_parts(fit, p, mdp.gamma)
    beta = est.fit_baseline(feats, togo, fit.selections >= 0)
    assert np.any(beta != 0)
    n_est, per = 400, 10
    data = play(mdp, controllers, p, n_est * per, T, seed=2)
    q, togo, feats = batch_parts(data, p, mdp.gamma)
    credit = togo - feats @ beta
    grads, plain = [], []
    for i in range(n_est):
        rows = slice(i * per, (i + 1) * per)
        _, g, _ = est.natural_gradient(data.selections[rows], data.sampled[rows], q[rows], credit[rows])
        _, g0, _ = est.natural_gradient(data.selections[rows], data.sampled[rows], q[rows], togo[rows])
        grads.append(g * per)  # natural_gradient averages over the episodes: the batch's sum
        plain.append(g0 * per)
    grads, plain = np.array(grads), np.array(plain)
    mean, se = grads.mean(axis=0), grads.std(axis=0, ddof=1) / np.sqrt(n_est)
    print(f'\n[{name}] g with baseline {np.round(mean, 5)} +- {np.round(se, 5)} vs grad V {np.round(grad, 5)}; '
          f'variance {np.trace(np.cov(grads.T)):.3g} vs {np.trace(np.cov(plain.T)):.3g} without it')
    grads = grads / per  # back to the per-episode mean natural_gradient returns
    mean, se = grads.mean(axis=0), grads.std(axis=0, ddof=1) / np.sqrt(n_est)
    assert np.all(np.abs(mean - grad) <= 4 * se + 1e-12)
    # and the baseline lowers the variance of the plain reward-to-go estimate
    assert np.trace(np.cov(grads.T)) < np.trace(np.cov(plain.T))


def test_natural_direction_is_unbiased_for_the_natural_gradient():
    """Fixed-length episodes: F = T (diag pi - pi pi^T) exactly, so F^+ g is unbiased for F^+ grad V."""
    mdp, K, controllers, theta, T = problem('random')
    p = softmax(theta)
    _, grad = value_and_gradient(mdp, K, theta)
    fisher = T * (np.diag(p) - np.outer(p, p))
    centre = np.eye(3) - 1.0 / 3
    truth = centre @ np.linalg.pinv(fisher + 1e-3 * np.trace(fisher) / 3 * centre) @ grad
    n_est, per = 400, 5
    data = play(mdp, controllers, p, n_est * per, T, seed=3)
    q, togo, _ = batch_parts(data, p, mdp.gamma)
    fit = play(mdp, controllers, p, 400, T, seed=4)  # a per-tick baseline from independent episodes
    base = est.reward_to_go(fit.rewards, mdp.gamma).mean(axis=0)
    dirs = np.array([est.natural_gradient(data.selections[i * per:(i + 1) * per], data.sampled[i * per:(i + 1) * per],
                                          q[i * per:(i + 1) * per], (togo - base)[i * per:(i + 1) * per])[0]
                     for i in range(n_est)])
    assert np.allclose(dirs.sum(axis=1), 0.0, atol=1e-12)  # centred: orthogonal to the all-ones direction
    mean, se = dirs.mean(axis=0), dirs.std(axis=0, ddof=1) / np.sqrt(n_est)
    print(f'\nF^+ g {np.round(mean, 5)} +- {np.round(se, 5)} vs F^+ grad V {np.round(truth, 5)}')
    assert np.all(np.abs(mean - truth) <= 4 * se)


def test_natural_direction_is_the_centred_per_tick_advantage():
    """Unmasked ticks: F^+ g = sum_t 1{m_t = m} c_t / (pi_m N) centred (up to the damping)."""
    rng = np.random.default_rng(0)
    p = np.array([0.6, 0.3, 0.1])
    sel = rng.choice(3, size=(4, 50), p=p)
    credit = rng.standard_normal((4, 50))
    d, g, f = est.natural_gradient(sel, None, np.broadcast_to(p, (4, 50, 3)), credit, damping=1e-9)
    n = sel.size
    adv = np.array([credit[sel == m].sum() / (p[m] * n) for m in range(3)])
    adv -= adv.mean()
    np.testing.assert_allclose(d, adv, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(f, 50 * (np.diag(p) - np.outer(p, p)), rtol=1e-12)


def test_importance_weights_reweight_to_the_target_mixture():
    mdp, K, controllers, theta, T = problem('random')
    behaviour, target = softmax(theta), softmax(np.array([-0.2, 0.3, 0.0]))
    data = play(mdp, controllers, behaviour, 20000, T, seed=5)
    qb = np.broadcast_to(behaviour, data.selections.shape + (3,))
    qt = np.broadcast_to(target, data.selections.shape + (3,))
    w = est.importance_weights(data.selections, data.sampled, qb, qt)
    wr = w * data.returns
    mean, se = wr.mean(), wr.std(ddof=1) / np.sqrt(len(wr))
    v_target = value(mdp, K, probabilities=target)
    print(f'\nIS estimate {mean:.5f} +- {se:.5f} vs V(target) {v_target:.5f}')
    assert abs(mean - v_target) <= 4 * se
    assert abs(w.mean() - 1.0) <= 4 * w.std(ddof=1) / np.sqrt(len(w))
    clipped = est.importance_weights(data.selections, data.sampled, qb, qt, clip=2.0)
    assert clipped.max() <= 2.0 and np.all(clipped <= w + 1e-15)


def test_tick_probabilities_follow_the_mixer_masking_rule():
    p = np.array([0.5, 0.3, 0.2])
    avail = np.ones((1, 3, 3), dtype=bool)
    avail[0, 1, 0] = False
    avail[0, 2] = False
    q = est.tick_probabilities(p, avail)
    assert q[0, 0].tobytes() == p.tobytes()                   # a full tick keeps pi itself
    np.testing.assert_allclose(q[0, 1], [0.0, 0.6, 0.4])    # renormalised over the available ones
    assert np.all(q[0, 2] == 0.0)                            # nothing available: no draw
    # a tick where a single controller is available carries no score and no Fisher information
    only = np.zeros((1, 2, 3), dtype=bool)
    only[0, :, 1] = True
    qq = est.tick_probabilities(p, only)
    d, g, f = est.natural_gradient(np.array([[1, 1]]), None, qq, np.array([[3.0, -2.0]]))
    assert np.all(g == 0.0) and np.all(f == 0.0) and np.all(d == 0.0)


def test_baseline_features_of_a_tick_do_not_depend_on_its_own_draw():
    rng = np.random.default_rng(1)
    p = np.array([0.5, 0.3, 0.2])
    sel = rng.choice(3, size=(1, 12), p=p)
    rew = rng.standard_normal((1, 12))
    q = np.broadcast_to(p, (1, 12, 3))
    base = est.baseline_features(sel, rew, None, q, 0.9)
    for t in range(12):
        other = sel.copy()
        other[0, t] = (sel[0, t] + 1) % 3
        # the same up to the rounding of the running sums (past, future = total - past - own)
        np.testing.assert_allclose(est.baseline_features(other, rew, None, q, 0.9)[0, t], base[0, t],
                                   rtol=0, atol=1e-12)


def test_controller_advantages_are_bounded_and_consistent():
    rng = np.random.default_rng(2)
    p = np.array([0.7, 0.29, 0.01])
    true_adv = np.array([0.0, 1.0, -2.0])
    sel = rng.choice(3, size=(200, 100), p=p)
    credit = true_adv[sel] + rng.standard_normal(sel.shape)
    a = est.controller_advantages(sel, None, np.broadcast_to(p, sel.shape + (3,)), credit, p, prior=1.0)
    np.testing.assert_allclose(a, true_adv - p @ true_adv, atol=0.1)
    # one lucky draw of a rare controller moves it by at most its credit / (1 + prior)
    sel1 = np.zeros((1, 10), dtype=int)
    sel1[0, 3] = 2
    c1 = np.zeros((1, 10))
    c1[0, 3] = 5.0
    a1 = est.controller_advantages(sel1, None, np.broadcast_to(p, (1, 10, 3)), c1, p, prior=1.0)
    assert a1[2] - a1.min() <= 2.5 + 1e-12


# -- learners: names, ask/tell, checkpoints ------------------------------------------------------------

NEW_NAMES = ('response-surface', 'natural', 'exp3', 'ucb1', 'projection-free')


def test_every_rollout_estimator_name_builds_from_the_settings():
    assert set(NEW_NAMES) <= set(est.ROLLOUT_ESTIMATORS) and 'exact' not in est.ROLLOUT_ESTIMATORS
    for name in est.ROLLOUT_ESTIMATORS:
        lr = LearnerSettings(estimator=name).build(3)
        plan = lr.ask()
        assert np.all(np.isfinite(plan.theta)) and np.isclose(plan.probabilities.sum(), 1.0)
        assert np.all(np.isfinite(lr.probabilities)) and np.isclose(lr.probabilities.sum(), 1.0)
        if name in est.BANDIT_LEARNERS:
            assert sorted(plan.probabilities.tolist()) == [0.0, 0.0, 1.0]  # one controller per episode
    assert isinstance(make_learner(2, 'natural'), NaturalPG)
    assert isinstance(make_learner(2, 'exp3'), Exp3) and isinstance(make_learner(2, 'ucb1'), UCB1)
    assert isinstance(make_learner(2, 'projection-free'), ProjectionFreePG)
    with pytest.raises(ValueError, match='step_size'):
        make_learner(2, 'natural', step_size=0.0)
    with pytest.raises(ValueError, match='momentum'):
        make_learner(2, 'natural', momentum=1.0)
    with pytest.raises(ValueError, match='exploration'):
        make_learner(2, 'exp3', exploration=0.0)


def fake_episodes(rng, n, horizon, m):
    sel = rng.integers(0, m, (n, horizon))
    sel[:, horizon - 2:] = np.where(rng.random((n, 2)) < 0.3, -1, sel[:, horizon - 2:])
    sel[:, -1] = np.where(sel[:, -2] < 0, -1, sel[:, -1])
    rew = np.where(sel >= 0, rng.standard_normal((n, horizon)) - sel, 0.0)
    returns = (rew * 0.9 ** np.arange(horizon)).sum(axis=1)
    return returns, sel, rew, sel >= 0


def test_natural_told_one_episode_at_a_time_equals_the_batch():
    rng = np.random.default_rng(3)
    a = make_learner(3, 'natural', natural_episodes=3, seed=1)
    b = copy.deepcopy(a)
    for _ in range(6):
        ret, sel, rew, smp = fake_episodes(rng, 3, 9, 3)
        a.ask_batch()
        rec_a = a.tell(ret, selections=sel, rewards=rew, sampled=smp)
        for j in range(3):
            b.ask()
            rec_b = b.tell(ret[j:j + 1], selections=sel[j], rewards=rew[j], sampled=smp[j],
                           available=np.ones((9, 3), dtype=bool))  # an all-true mask changes nothing
        assert rec_a.theta.tobytes() == rec_b.theta.tobytes()
    assert a.iteration == b.iteration == 6 and len(a.buffer) == len(b.buffer) == 18


@pytest.mark.parametrize('name', NEW_NAMES)
def test_checkpoint_taken_mid_iteration_replays_the_same_plan(name):
    rng = np.random.default_rng(4)
    lr = make_learner(3, name, natural_episodes=2, seed=5)
    for _ in range(5):
        plans = lr.ask_batch()
        ret, sel, rew, smp = fake_episodes(rng, len(plans), 8, 3)
        lr.tell(ret, selections=sel, rewards=rew, sampled=smp)
    first = lr.ask()
    state = json.loads(json.dumps(lr.state_dict()))
    resumed = make_learner(3, name, natural_episodes=2, seed=99)
    resumed.load_state_dict(state)
    replay = resumed.ask_batch()
    rest = lr.ask_batch()
    original = [first, *rest]
    assert len(replay) == len(original)
    for p, q in zip(original, replay):
        assert p.noise_key == q.noise_key and p.probabilities.tobytes() == q.probabilities.tobytes()
    ret, sel, rew, smp = fake_episodes(rng, len(original), 8, 3)
    ra = lr.tell(ret, selections=sel, rewards=rew, sampled=smp)
    rb = resumed.tell(ret, selections=sel, rewards=rew, sampled=smp)
    assert ra.theta.tobytes() == rb.theta.tobytes()
    assert lr.probabilities.tobytes() == resumed.probabilities.tobytes()


def test_natural_offline_runner_matches_telling_each_episode():
    """The offline batch runner and a one-episode-at-a-time driver (the mixer's calls) agree bit for bit."""
    mdp, K, controllers, _, _ = problem('chain')
    T = 40
    offline = make_learner(2, 'natural', seed=2, theta0=np.log([0.9, 0.1]))
    online = copy.deepcopy(offline)
    runner = OfflineRunner(mdp, controllers, T, 0.9, seed=2)
    for _ in range(15):
        runner.iterate([offline])
    sel_stream = BlockStream(2, SELECTION, T, 0)
    plant_stream = BlockStream(2, PLANT, noise_stride(mdp, T), 0)
    for episode in range(15):
        plan = online.ask()
        batch = rollout(mdp, controllers, plan.probabilities[None], T, 0.9, plant_stream.blocks([episode]),
                        sel_stream.blocks([plan.noise_key]))
        online.tell(batch.returns, selections=batch.selections[0], rewards=batch.rewards[0],
                    sampled=batch.sampled[0])
    assert online.theta.tobytes() == offline.theta.tobytes()


# -- convergence ---------------------------------------------------------------------------------------

def test_natural_default_settles_near_the_chain_optimum():
    """Chain MDP from p0 = (0.9, 0.1), the default settings, 4 trials of 20,000 plant ticks: the exact
    value of every trial's mixture is within 2% of V* over the last quarter of the run (the bench's
    target is 1%; 2% leaves room for the fluctuation of a constant-step learner)."""
    mdp = chain_mdp(0.9)
    K, controllers = chain_controllers()
    from improper_mixer.exact import best_mixture
    _, v_star = best_mixture(mdp, K)
    trials = 4
    learners = [LearnerSettings(estimator='natural').build(2, trial=t) for t in range(trials)]
    for lr in learners:
        lr.theta = np.log(np.array([0.9, 0.1]))
    runner = OfflineRunner(mdp, controllers, 30, 0.9, seed=0, n_trials=trials)
    history = []
    while runner.env_steps_per_trial.min() < 20_000:
        runner.iterate(learners)
        history.append([lr.probabilities for lr in learners])
    tail = np.array(history[-len(history) // 4:])
    values = np.array([[value(mdp, K, probabilities=p) for p in row] for row in tail[::10]])
    print(f'\nchain: final mixtures {np.round(tail[-1][:, 0], 3)}, worst gap {(v_star - values).max() / v_star:.4f}')
    assert np.all(np.abs(values - v_star) <= 0.02 * v_star)


BANDIT_MEANS = np.array([0.9, 0.5, 0.2])
BANDIT_K = np.array([[0.1, 0.8, 0.1], [0.1, 0.1, 0.8], [0.8, 0.1, 0.1]])  # mean rewards 0.51, 0.30, 0.79


@pytest.mark.parametrize('name,episodes,horizon', [('ucb1', 600, 5), ('exp3', 600, 5),
                                                   ('projection-free', 600, 5), ('natural', 800, 5)])
def test_learners_find_the_best_controller_of_a_bandit(name, episodes, horizon):
    controllers = [TabularController(f'K{m}', BANDIT_K[m][None]) for m in range(3)]
    trials = 4
    runner = OfflineRunner(BernoulliBandit(BANDIT_MEANS), controllers, horizon, 0.9, seed=7, n_trials=trials)
    learners = [make_learner(3, name, gamma=0.9, seed=7, trial=t, theta0=0.0) for t in range(trials)]
    while runner.episodes_done.min() < episodes:
        runner.iterate(learners)
    best = np.array([lr.probabilities[2] for lr in learners])
    print(f'\n{name}: probability of the best controller after {episodes} episodes {np.round(best, 3)}')
    assert np.all(best > {'exp3': 0.5, 'projection-free': 0.5, 'natural': 0.8}.get(name, 0.9))


# -- divergence ----------------------------------------------------------------------------------------

def test_a_diverging_update_is_refused_and_theta_kept():
    lr = make_learner(2, 'score', episodes=2, learning_rate=1e308, seed=0)
    lr.ask_batch()
    theta = lr.theta.copy()
    with pytest.raises(DivergenceError, match='not finite'):
        lr.tell([1.0, -50.0], selections=[[0, 1, 0], [1, 1, 0]], rewards=[[1.0, 0, 0], [-50.0, 0, 0]])
    assert isinstance(DivergenceError('x'), ValueError) and isinstance(DivergenceError('x'), FloatingPointError)
    assert lr.theta.tobytes() == theta.tobytes() and lr.iteration == 0
    assert np.all(np.isfinite(lr.probabilities))
    # the episodes can be told again (the refused update left nothing half-done)
    with pytest.raises(DivergenceError):
        lr.tell([1.0, -50.0], selections=[[0, 1, 0], [1, 1, 0]], rewards=[[1.0, 0, 0], [-50.0, 0, 0]])

    nat = make_learner(2, 'natural', step_size=1e308, max_kl=0, momentum=0.0, window=0, seed=0)
    nat.ask()
    theta = nat.theta.copy()
    with pytest.raises(DivergenceError):
        nat.tell([-1e300], selections=[[0, 1, 0]], rewards=[[-1e300, 1e300, -1e300]])
    assert nat.theta.tobytes() == theta.tobytes() and np.all(np.isfinite(nat.probabilities))
    with pytest.raises(ValueError, match='finite'):
        nat.tell([1.0], selections=[[0, 1, 0]], rewards=[[np.nan, 0.0, 0.0]])
    with pytest.raises(ValueError, match='selections'):
        nat.tell([1.0])


# -- the mixer's per-tick path ---------------------------------------------------------------------

def play_like_the_mixer(learner, n_iterations, seed, T, dwell):
    """Drive a learner one episode and one tick at a time through EpisodePlayer (the mixer node's
    logic), on the chain with the plant stream a lockstep simulator draws (block k at reset k)."""
    from improper_mixer.mixer import EpisodePlayer
    from improper_mixer.streams import EpisodeStream
    mdp = chain_mdp(0.9)
    _, ctrls = chain_controllers()
    plant_stream = EpisodeStream(seed, PLANT, mdp.start_noise_dim + T * mdp.step_noise_dim)
    player = EpisodePlayer(2, T, 0.9, seed, dwell)
    thetas, resets = [], 0
    while learner.iteration < n_iterations:
        player.begin(learner.ask())
        plant_stream.start(resets)
        state = mdp.reset(plant_stream.draw(mdp.start_noise_dim)[None], np.array([resets]))
        resets += 1
        while True:
            m = player.select()
            state, r, term = mdp.step(ctrls[m].act(state), plant_stream.draw(mdp.step_noise_dim)[None])
            if player.record(float(r[0]), bool(term[0])):
                break
        if player.tell(learner) is not None:
            thetas.append(learner.theta.copy())
    return np.array(thetas)


@pytest.mark.parametrize('name,dwell', [('response-surface', 1), ('response-surface', 2), ('natural', 1),
                                        ('natural', 2), ('ucb1', 1), ('exp3', 1),
                                        ('projection-free', 1)])
def test_mixer_tick_loop_reproduces_the_offline_runner(name, dwell):
    """The mixer's tick-by-tick play and the batched offline runner give the same theta, bit for bit."""
    T, seed, iterations = 40, 11, 40 if name == 'natural' else 12
    kw = dict(gamma=0.9, seed=seed, natural_episodes=2, theta0=np.log([0.8, 0.2]) if name == 'natural' else 0.0)
    offline = make_learner(2, name, **kw)
    mdp = chain_mdp(0.9)
    _, ctrls = chain_controllers()
    runner = OfflineRunner(mdp, ctrls, T, 0.9, seed=seed, dwell_ticks=dwell)
    reference = []
    for _ in range(iterations):
        runner.iterate([offline])
        reference.append(offline.theta.copy())
    online = play_like_the_mixer(make_learner(2, name, **kw), iterations, seed, T, dwell)
    np.testing.assert_array_equal(np.array(reference), online)
    assert not np.array_equal(reference[0], reference[-1])  # it did learn something
