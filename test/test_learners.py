"""Unit tests of improper_mixer.learners: convergence with exact gradients (Theorem 5.1),
ask/tell bookkeeping, determinism, checkpoints, Algorithm 2 and argument validation."""
from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from improper_mixer import estimators as est
from improper_mixer.exact import FiniteMDP, TabularController, evaluate, value, value_and_gradient
from improper_mixer.learners import (ProjectionFreePG, SoftmaxPG, ask_together, make_learner, tell_together,
                                     theorem_5_1_step_size)
from improper_mixer.policy import softmax
from improper_mixer.rollout import OfflineRunner
from mdp_helpers import random_mdp
from sim_nodes.finite_mdps import chain_controllers, chain_mdp




def bandit(gamma=0.5):
    """Bandits-over-bandits with exact values: S = 1, arms with mean rewards (0.9, 0.5, 0.2); the
    best controller (index 2, mean reward 0.79) is the last one, so ties do not favour it."""
    means = np.array([0.9, 0.5, 0.2])
    mdp = FiniteMDP(np.ones((1, 3, 1)), means[None], np.ones(1), gamma)
    K = np.array([[0.1, 0.8, 0.1], [0.1, 0.1, 0.8], [0.8, 0.1, 0.1]])[:, None, :]
    v_star = float(K[2, 0] @ means) / (1 - gamma)
    return mdp, K, np.eye(3)[2], v_star


def run_exact_pg(mdp, K, eta, iterations, theta0):
    """Softmax PG (Algorithm 1) through the learner API; returns V(theta_t), probabilities, gradients."""
    values, grads = [], []

    def oracle(theta):
        v, g = value_and_gradient(mdp, K, theta)
        values.append(v)
        grads.append(g)
        return g

    lr = SoftmaxPG(len(K), est.ExactGradient(oracle), learning_rate=eta, gamma=mdp.gamma, theta0=theta0)
    probs = [lr.probabilities]
    for _ in range(iterations):
        assert len(lr.ask_batch()) == 0
        rec = lr.tell([])
        assert rec is not None
        probs.append(rec.probabilities)
    return np.array(values), np.array(probs[:-1]), np.array(grads), lr


def theorem_5_1_bound(mdp, K, p_star, probs, t):
    """(1/t) M (7g^2+4g+5) / (c^2 (1-g)^3) ||d_mu^{pi*}/mu||_inf^2 ||1/mu||_inf, rho = mu, with c the
    smallest probability the run put on a controller in the support of pi* (over the run)."""
    g, M = mdp.gamma, len(K)
    _, _, d_star = evaluate(mdp, K, p_star)
    with np.errstate(divide='ignore'):
        ratio = np.max(np.where(d_star > 0, d_star / mdp.mu, 0.0))
        inv_mu = np.max(1.0 / mdp.mu)
    c = probs[:, p_star > 0].min()
    return M * (7 * g * g + 4 * g + 5) / (c ** 2 * (1 - g) ** 3) * ratio ** 2 * inv_mu / t, c


def loglog_slope(t, gap):
    return float(np.polyfit(np.log(t), np.log(gap), 1)[0])


# -- Theorem 5.1 ------------------------------------------------------------------------------------

def test_theorem_5_1_step_size():
    assert theorem_5_1_step_size(0.9) == pytest.approx(0.01 / 14.27, rel=1e-12)
    assert theorem_5_1_step_size(0.5) == pytest.approx(0.25 / 8.75, rel=1e-12)
    lr = SoftmaxPG(2, est.ScoreFunction(2), gamma=0.9)
    assert lr.learning_rate == theorem_5_1_step_size(0.9)  # the default
    for bad in (0.0, 1.0, -0.5, 1.5):
        with pytest.raises(ValueError, match='gamma'):
            theorem_5_1_step_size(bad)


@pytest.mark.parametrize('rule', ['theorem-5.1', 'mab-theorem'])
def test_exact_pg_gap_falls_like_one_over_t_at_a_corner_optimum(rule):
    """Bandits-over-bandits: pi* is a corner (theta -> infinity), where softmax PG's gap decays
    as Theta(1/t). We fit log(V* - V_t) against log t over t in [2000, 10000] and check
    t (V* - V_t) settles; and the bounds of Theorem 5.1 and of the bandit Theorem D.1
    (5 M^2 / ((1-gamma) t) for eta = 2(1-gamma)/5 and theta_1 = 1/M) hold at every t."""
    mdp, K, p_star, v_star = bandit(gamma=0.5)
    eta = theorem_5_1_step_size(0.5) if rule == 'theorem-5.1' else 2 * (1 - 0.5) / 5
    T = 10000
    values, probs, _, lr = run_exact_pg(mdp, K, eta, T, theta0=1.0 / 3)
    t = np.arange(1, T + 1)
    gap = v_star - values
    assert np.all(gap > 0) and np.all(np.diff(values) >= -1e-15)  # monotone ascent
    slope = loglog_slope(t[1999:], gap[1999:])
    scaled = t * gap
    print(f'\n[{rule}] eta = {eta:.4g}: log-log slope over t in [2000, 10000] = {slope:.3f}; '
          f't*(V*-V_t) at t=1000, 5000, 10000: {scaled[999]:.3f}, {scaled[4999]:.3f}, {scaled[-1]:.3f}; '
          f'max {scaled.max():.2f}')
    assert -1.15 < slope < -0.9
    assert abs(scaled[-1] / scaled[4999] - 1) < 0.1  # t * gap converges to a constant
    bound, c = theorem_5_1_bound(mdp, K, p_star, probs, t)
    print(f'[{rule}] Theorem 5.1: c = {c:.4f}, max_t gap/bound = {np.max(gap / bound):.3g}')
    assert np.all(gap <= bound)
    if rule == 'mab-theorem':
        assert np.all(gap <= 5 * 3 ** 2 / ((1 - 0.5) * t))
    np.testing.assert_allclose(softmax(lr.theta)[2], 1.0, atol=0.05)


def test_exact_pg_theorem_5_1_on_a_random_mdp():
    """Full-support mu, so the bound is finite; the optimum of this instance is controller 0
    (checked on a simplex grid). Both the bound and the per-step inequality of the proof,
    delta_{t+1} <= delta_t - (1-g)^2 c^2 delta_t^2 / (2 beta M ||d*/mu||^2), hold."""
    mdp, K = random_mdp(0, 4, 2, 3, gamma=0.5)
    grid = [(a, b, 1 - a - b) for a in np.linspace(0, 1, 21) for b in np.linspace(0, 1, 21) if a + b <= 1 + 1e-12]
    v_grid = [value(mdp, K, probabilities=np.clip(p, 0, 1)) for p in grid]
    v_star = value(mdp, K, probabilities=[1, 0, 0])
    assert v_star >= max(v_grid) - 1e-12
    p_star = np.array([1.0, 0, 0])
    T = 3000
    eta = theorem_5_1_step_size(0.5)
    values, probs, _, _ = run_exact_pg(mdp, K, eta, T, theta0=(0.0, 1.0, 0.5))  # starts away from pi*
    t = np.arange(1, T + 1)
    gap = v_star - values
    bound, c = theorem_5_1_bound(mdp, K, p_star, probs, t)
    print(f'\nrandom MDP: c = {c:.4f}, max gap/bound = {np.max(gap / bound):.3g}, '
          f'slope over [300, 3000] = {loglog_slope(t[299:], gap[299:]):.3f}')
    assert np.all(gap <= bound)
    beta = (7 * 0.25 + 4 * 0.5 + 5) / (1 - 0.5) ** 2
    _, _, d_star = evaluate(mdp, K, p_star)
    k = (1 - 0.5) ** 2 * c ** 2 / (2 * beta * 3 * np.max(d_star / mdp.mu) ** 2)
    assert np.all(gap[1:] <= gap[:-1] - k * gap[:-1] ** 2 + 1e-15)


def test_exact_pg_on_the_chain_with_the_theorem_step():
    """Chain MDP, eta of Theorem 5.1 (7.0e-4 at gamma 0.9), theta_0 = (2, -2). The bound is vacuous
    here (mu = e_{s_1}, so ||1/mu||_inf = inf); what the proof's smoothness step predicts does hold:
    every step increases V by at least (eta/2) ||grad V||^2. The gap barely moves in 2000 steps
    (a plateau: t (V* - V_t) grows), so no 1/t decay is visible at this horizon."""
    mdp = chain_mdp(0.9)
    K, _ = chain_controllers()
    eta = theorem_5_1_step_size(0.9)
    values, probs, grads, _ = run_exact_pg(mdp, K, eta, 2000, theta0=(2.0, -2.0))
    v_star = value(mdp, K, probabilities=[0.5, 0.5])
    gain = np.diff(values)
    assert np.all(gain >= 0.5 * eta * np.sum(grads[:-1] ** 2, axis=1) * (1 - 1e-9))
    gap = v_star - values
    print(f'\nchain, eta = {eta:.3g}: gap at t = 1, 2000: {gap[0]:.5f}, {gap[-1]:.5f}')
    assert 0.12 < gap[-1] < gap[0]
    bound, _ = theorem_5_1_bound(mdp, K, np.array([0.5, 0.5]), probs, np.arange(1, 2001))
    assert np.all(np.isinf(bound))


@pytest.mark.parametrize('eta', [1.0, 10.0])
def test_exact_pg_on_the_chain_converges_to_the_middle(eta):
    """Larger steps: the interior optimum (0.5, 0.5) is reached geometrically, faster than 1/t
    (the log-log slope is far below -1), so t (V* - V_t) is bounded and tends to 0."""
    mdp = chain_mdp(0.9)
    K, _ = chain_controllers()
    T = 600
    values, probs, _, lr = run_exact_pg(mdp, K, eta, T, theta0=(2.0, -2.0))
    v_star = value(mdp, K, probabilities=[0.5, 0.5])
    gap = v_star - values
    t = np.arange(1, T + 1)
    assert np.all(gap >= -1e-15)
    np.testing.assert_allclose(softmax(lr.theta), [0.5, 0.5], atol=1e-6)
    assert gap[-1] < 1e-13
    decaying = (gap > 1e-12) & (gap < 1e-3)
    slope = loglog_slope(t[decaying], gap[decaying])
    scaled = t * gap
    print(f'\nchain, eta = {eta}: log-log slope where 1e-12 < gap < 1e-3: {slope:.2f}; '
          f'max t*(V*-V_t) = {scaled.max():.3f} at t = {t[np.argmax(scaled)]}')
    assert slope < -3
    assert scaled.max() < 50 and scaled[-1] < 1e-9


# -- ask / tell -------------------------------------------------------------------------------------

def test_ask_tell_bookkeeping():
    lr = make_learner(2, 'paper', gamma=0.9, runs=2, rollouts=3, seed=0, learning_rate=0.1)
    n = lr.episodes_per_update
    assert n == 6
    first, second = lr.ask(), lr.ask()
    assert (first.index, second.index) == (0, 1)
    rest = lr.ask_batch()
    assert [p.index for p in rest] == [2, 3, 4, 5]
    assert len(lr.ask_batch()) == 0
    with pytest.raises(RuntimeError, match='tell'):
        lr.ask()
    theta0 = lr.theta.copy()
    assert lr.tell([1.0, 2.0]) is None
    assert lr.tell([0.5]) is None and lr.iteration == 0
    np.testing.assert_array_equal(lr.theta, theta0)       # no update before the iteration is complete
    with pytest.raises(ValueError, match='only 6 were asked'):
        lr.tell([0.0, 0.0, 0.0, 0.0])                      # 3 + 4 > 6
    rec = lr.tell([0.1, 0.2, 0.3])
    assert rec is not None and rec.iteration == 1 and rec.episodes == 6 and lr.iteration == 1
    assert rec.mean_return == pytest.approx(np.mean([1.0, 2.0, 0.5, 0.1, 0.2, 0.3]))
    assert not np.array_equal(lr.theta, theta0)
    np.testing.assert_array_equal(lr.theta, theta0 + 0.1 * rec.gradient)
    assert lr.history == [rec]
    # the next iteration has fresh keys and an empty result list
    plans = lr.ask_batch()
    assert min(p.noise_key for p in plans) > max(p.noise_key for p in [first, second, *rest])
    with pytest.raises(ValueError, match='finite'):
        lr.tell([np.nan])
    with pytest.raises(ValueError, match='episodes'):
        lr.tell([1.0, 2.0], selections=np.zeros((3, 4), dtype=int))


def test_tell_before_ask_and_partial_tells():
    lr = make_learner(3, 'score', episodes=3, gamma=0.9, seed=1)
    with pytest.raises(ValueError, match='asked'):
        lr.tell([1.0], selections=np.zeros((1, 2), dtype=int))
    plan = lr.ask()
    assert plan.noise_key == 0 and plan.probabilities.sum() == pytest.approx(1.0)
    sel = np.array([0, 1])
    assert lr.tell(1.0, selections=sel, rewards=[1.0, 0.0], sampled=[True, True]) is None
    lr.ask_batch()
    rec = lr.tell([0.0, 2.0], selections=np.array([[2, 2], [1, 0]]), rewards=[[0, 0], [1, 1]],
                  sampled=np.ones((2, 2), bool))
    assert rec is not None and rec.episodes == 3


# -- determinism and checkpoints --------------------------------------------------------------------

def chain_setup():
    mdp = chain_mdp(0.9)
    K, controllers = chain_controllers()
    return mdp, controllers


def run_offline(estimator, seed, iterations, crn=False, learners=None, runner=None):
    mdp, controllers = chain_setup()
    if learners is None:
        learners = [make_learner(2, estimator, gamma=0.9, learning_rate=2.0, runs=3, rollouts=2, episodes=4,
                                 seed=seed, theta0=(0.8, -0.4))]
    if runner is None:
        runner = OfflineRunner(mdp, controllers, 80, 0.9, seed=seed, common_random_numbers=crn)
    for _ in range(iterations):
        runner.iterate(learners)
    return learners, runner


def thetas(learner):
    return np.array([r.theta for r in learner.history])


@pytest.mark.parametrize('estimator', ['score', 'paper', 'two-sided'])
def test_same_seed_same_history(estimator):
    a, ra = run_offline(estimator, 4, 5)
    b, rb = run_offline(estimator, 4, 5)
    assert thetas(a[0]).tobytes() == thetas(b[0]).tobytes()
    assert [r.gradient.tobytes() for r in a[0].history] == [r.gradient.tobytes() for r in b[0].history]
    assert ra.env_steps == rb.env_steps
    c, _ = run_offline(estimator, 5, 5)
    assert not np.array_equal(thetas(a[0]), thetas(c[0]))


@pytest.mark.parametrize('estimator,crn', [('two-sided', True), ('score', False), ('paper', True)])
def test_checkpoint_round_trip_resumes_identically(estimator, crn):
    mdp, controllers = chain_setup()
    reference, _ = run_offline(estimator, 7, 6, crn=crn)
    first, runner = run_offline(estimator, 7, 3, crn=crn)
    state = json.loads(json.dumps(first[0].state_dict()))
    resumed = make_learner(2, estimator, gamma=0.9, learning_rate=2.0, runs=3, rollouts=2, episodes=4,
                           seed=123, theta0=0.0)  # a different seed and theta: the checkpoint decides
    resumed.load_state_dict(state)
    assert resumed.iteration == 3
    # a restarted runner: with common random numbers the plant blocks follow the keys; without,
    # they follow the episode count, which the driver of the runs restores
    runner2 = OfflineRunner(mdp, controllers, 80, 0.9, seed=7, common_random_numbers=crn)
    runner2.episodes_done[:] = runner.episodes_done
    run_offline(estimator, 7, 3, learners=[resumed], runner=runner2)
    # the history is checkpointed with the learner: the resumed one holds all six updates
    assert thetas(resumed).tobytes() == thetas(reference[0]).tobytes()
    assert [t.tobytes() for t in resumed.theta_history()] == [t.tobytes() for t in reference[0].theta_history()]
    assert resumed.theta.tobytes() == reference[0].theta.tobytes()


def test_checkpoint_taken_mid_iteration_replays_the_same_plan():
    """A checkpoint holds the state after the last completed update even when the next plan was
    already drawn (e.g. by asking for episodes_per_update or the first episode)."""
    lr = make_learner(3, 'two-sided', gamma=0.9, runs=2, rollouts=2, seed=3, learning_rate=0.1)
    assert lr.episodes_per_update == 8          # draws the plan (directions u, keys)
    lr.ask()
    state = json.loads(json.dumps(lr.state_dict()))
    resumed = make_learner(3, 'two-sided', gamma=0.9, runs=2, rollouts=2, seed=3, learning_rate=0.1)
    resumed.load_state_dict(state)
    original = [lr.ask(), *lr.ask_batch()]
    replayed = resumed.ask_batch()
    assert len(replayed) == 8 and replayed[0].index == 0
    for p, q in zip(original, replayed[1:]):
        assert p.noise_key == q.noise_key and p.theta.tobytes() == q.theta.tobytes()
    # and told the same returns, the two make the same update
    returns = np.linspace(0.0, 1.0, 8)
    rec_a, rec_b = lr.tell(returns), resumed.tell(returns)
    assert rec_a.theta.tobytes() == rec_b.theta.tobytes()
    assert rec_a.iteration == rec_b.iteration == 1


def test_checkpoint_of_the_wrong_learner_is_refused():
    pg = make_learner(2, 'score', gamma=0.9)
    pf = ProjectionFreePG(2)
    with pytest.raises(ValueError, match='checkpoint'):
        pf.load_state_dict(pg.state_dict())
    state = json.loads(json.dumps(pf.state_dict()))
    other = ProjectionFreePG(2, seed=5)
    other.load_state_dict(state)
    np.testing.assert_array_equal(other.pi, pf.pi)


# -- Algorithm 2 (bandits-over-bandits) -------------------------------------------------------------

class BernoulliBandit:
    """S = 1 plant: the action is a distribution over arms; arm a pays Bernoulli(means[a])."""

    state_dim, start_noise_dim, step_noise_dim = 1, 0, 2
    state_names = ('bandit',)

    def __init__(self, means):
        self.means = np.asarray(means, dtype=np.float64)
        self.action_dim = len(self.means)
        self.neutral_action = np.full(self.action_dim, 1.0 / self.action_dim)

    def reset(self, noise, episodes=None):
        return np.zeros((np.asarray(noise).shape[0], 1))

    def step(self, actions, noise):
        cum = np.cumsum(actions, axis=1)
        arm = np.minimum(np.sum(noise[:, :1] >= cum[:, :-1], axis=1), self.action_dim - 1)
        reward = (noise[:, 1] < self.means[arm]).astype(np.float64)
        return np.zeros((len(arm), 1)), reward, np.zeros(len(arm), dtype=bool)


def test_projection_free_pg_single_update_is_algorithm_2():
    lr = ProjectionFreePG(3, alpha=0.1)
    lr.pi = np.array([0.5, 0.3, 0.2])
    lr.ask()
    rec = lr.tell([1.0], selections=[[1]])
    # m_t = 1 (not the leader 0): pi(1) += alpha pi(1)^2 * R / pi(1); leader takes the rest
    np.testing.assert_allclose(lr.pi, [0.47, 0.33, 0.2], rtol=1e-12)
    assert rec.iteration == 1
    lr.ask()
    lr.tell([1.0], selections=[[0]])  # the leader was played: the others shrink
    p = np.array([0.47, 0.33, 0.2])
    expected = p - 0.1 * p ** 2 / 0.47
    expected[0] = 1 - expected[1:].sum()
    np.testing.assert_allclose(lr.pi, expected, rtol=1e-12)
    lr.ask()
    with pytest.raises(ValueError, match='selections'):
        lr.tell([0.5])
    with pytest.raises(ValueError, match=r'\[0, 1\]'):
        lr.tell([1.5], selections=[[0]])


def test_projection_free_pg_finds_the_best_controller():
    means = np.array([0.9, 0.5, 0.2])
    Ks = np.array([[0.1, 0.8, 0.1], [0.1, 0.1, 0.8], [0.8, 0.1, 0.1]])  # mean rewards 0.51, 0.30, 0.79
    controllers = [TabularController(f'K{m}', Ks[m][None]) for m in range(3)]
    trials, rounds = 4, 1500
    runner = OfflineRunner(BernoulliBandit(means), controllers, 1, 0.9, seed=11, n_trials=trials)
    learners = [ProjectionFreePG(3, alpha=0.2, seed=11, trial=t) for t in range(trials)]
    for _ in range(rounds):
        runner.iterate(learners)
    for lr in learners:
        pis = np.array([r.probabilities for r in lr.history])
        assert len(pis) == rounds
        assert np.all(pis >= 0) and np.all(np.abs(pis.sum(axis=1) - 1) < 1e-12)  # on the simplex
        print(f'\nAlgorithm 2 after {rounds} rounds: pi = {np.round(lr.pi, 4)}')
        assert lr.pi[2] > 0.9
        assert pis[-300:, 2].min() > 0.9  # and it stayed there over the last 300 rounds
    # the rewards it saw were Bernoulli with the controller's mean
    assert runner.env_steps == trials * rounds


# -- validation -------------------------------------------------------------------------------------

def test_validation_errors_name_the_parameter():
    score = est.ScoreFunction(2)
    for bad in (0.0, 1.0, -0.1, 2.0):
        with pytest.raises(ValueError, match='gamma'):
            SoftmaxPG(2, score, gamma=bad)
    for bad in (0.0, -1.0, np.inf, np.nan):
        with pytest.raises(ValueError, match='learning_rate'):
            SoftmaxPG(2, score, learning_rate=bad)
    with pytest.raises(ValueError, match='estimator'):
        make_learner(2, 'reinforce')
    with pytest.raises(ValueError, match='estimator'):
        SoftmaxPG(2, 'score')
    with pytest.raises(ValueError, match='gradient'):
        make_learner(2, 'exact')
    with pytest.raises(ValueError, match='n_controllers'):
        SoftmaxPG(0, score)
    with pytest.raises(ValueError, match='n_controllers'):
        ProjectionFreePG(2.5)
    with pytest.raises(ValueError, match='theta0'):
        SoftmaxPG(2, score, theta0=(0.0, np.inf))
    with pytest.raises(ValueError, match='alpha'):
        ProjectionFreePG(2, alpha=1.0)
    with pytest.raises(ValueError, match='controllers'):
        OfflineRunner(chain_mdp(), [], 10, 0.9)
    K, controllers = chain_controllers()
    with pytest.raises(ValueError, match='unique'):
        OfflineRunner(chain_mdp(), [controllers[0], controllers[0]], 10, 0.9)
    # gradient oracles that return non-finite values are refused at the update
    lr = SoftmaxPG(2, est.ExactGradient(lambda th: np.array([np.nan, 0.0])), learning_rate=0.1)
    with pytest.raises(FloatingPointError):
        lr.tell([])


def test_learners_planned_and_updated_together_match_one_by_one():
    """ask_together / tell_together (the offline runner's batch of trials) give every learner the
    plans and updates it gets alone, bit for bit, whatever mix of settings is in the batch."""
    # consecutive equal settings are batched (learning rates may differ), the others told alone
    settings = [dict(estimator='paper', runs=3, rollouts=4), dict(estimator='paper', runs=3, rollouts=4, learning_rate=0.2),
                dict(estimator='score', episodes=10), dict(estimator='paper', runs=3, rollouts=4, learning_rate=0.3),
                dict(estimator='two-sided', runs=2, rollouts=3), dict(estimator='two-sided', runs=2, rollouts=3)]
    together = [make_learner(3, gamma=0.9, seed=4, trial=t, **{'learning_rate': 0.1, **kw})
                for t, kw in enumerate(settings)]
    alone = copy.deepcopy(together)
    rng = np.random.default_rng(0)
    horizon = 7
    for _ in range(3):
        plans = ask_together(together)
        reference = [lr.ask_batch() for lr in alone]
        for p, q in zip(plans, reference):
            assert p.thetas.tobytes() == q.thetas.tobytes() and p.probabilities.tobytes() == q.probabilities.tobytes()
            assert p.noise_keys.tolist() == q.noise_keys.tolist()
        bounds = np.concatenate([[0], np.cumsum([len(p) for p in plans])])
        b = int(bounds[-1])
        returns, rewards = rng.standard_normal(b), rng.standard_normal((b, horizon))
        selections, sampled = rng.integers(0, 3, (b, horizon)), rng.random((b, horizon)) < 0.8
        records = tell_together(together, bounds, returns, selections, rewards, sampled)
        for t, lr in enumerate(alone):
            rows = slice(bounds[t], bounds[t + 1])
            ref = lr.tell(returns[rows], selections=selections[rows], rewards=rewards[rows], sampled=sampled[rows])
            assert records[t].theta.tobytes() == ref.theta.tobytes()
            assert records[t].gradient.tobytes() == ref.gradient.tobytes()
            assert records[t].mean_return == ref.mean_return and records[t].episodes == ref.episodes
    assert [lr.theta.tobytes() for lr in together] == [lr.theta.tobytes() for lr in alone]


@pytest.mark.parametrize('estimator', ['paper', 'two-sided', 'score'])
@pytest.mark.parametrize('m', [2, 5, 9])
def test_every_planned_episode_plays_the_softmax_of_its_own_theta(estimator, m):
    # the plan computes each distinct theta's mixture once and repeats it over its episodes;
    # every row must still be exactly softmax of that row's theta, for one learner or a batch
    learners = [make_learner(m, estimator, gamma=0.9, seed=2, trial=t, runs=4, rollouts=3, episodes=6,
                             theta0=np.linspace(-1.0, 2.0, m)) for t in range(3)]
    for plan in ask_together(learners) + [make_learner(m, estimator, seed=5, runs=4, rollouts=3).ask_batch()]:
        assert len(plan) > 1
        for row in plan:
            assert row.probabilities.tobytes() == softmax(row.theta).tobytes()
