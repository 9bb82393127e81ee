"""Statistical unit tests of the gradient estimators against exact gradients.

Two small MDPs: the paper's chain (gamma 0.9, at the non-uniform theta = (0.8, -0.4)) and a random
4-state MDP with 3 controllers (gamma 0.5). Episodes are long enough that the truncated tail
gamma^T V_max is below 1e-9 (chain: T = 200, and every episode reaches the terminal s_10 anyway;
random: T = 40, 0.5^40 * 2 = 2e-12), far below every standard error here.

* ScoreFunction (with reward-to-go, and with the whole return) is unbiased for grad V.
* GradEst (paper, two-sided, two-sided with common random numbers) is unbiased for the gradient
  of the *smoothed* value V_alpha(theta) = E_{v ~ Unif(ball)} V(theta + alpha v), because
  E[V(theta + alpha u) u] M / alpha = grad V_alpha(theta) for u ~ Unif(sphere) (Flaxman et al.).
  We compute grad V_alpha exactly by quadrature over the sphere of linear-solve values, and check
  each estimator's mean against it within 4 standard errors (the standard error of the mean of
  independent estimates, each from a fixed seed). With the paper's alpha = 1/sqrt(#runs) the
  smoothing bias |grad V_alpha - grad V| is ~2% of |grad V| here (printed).

The per-episode variance of an estimator is n * tr Cov(g_hat) for an estimate built from n
episodes (the variance of a one-episode budget if it scaled as 1/n); per env step it is
(mean env steps per estimate) * tr Cov(g_hat). Both are printed (run pytest with -s).
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from improper_mixer import estimators as est
from improper_mixer.exact import TabularController, value_and_gradient
from improper_mixer.plant import noise_stride
from improper_mixer.policy import softmax
from improper_mixer.rollout import rollout
from improper_mixer.streams import PLANT, SELECTION, BlockStream
from mdp_helpers import random_mdp
from sim_nodes.finite_mdps import chain_controllers, chain_mdp

ALPHA = 1.0 / np.sqrt(10)  # the paper's alpha = 1/sqrt(#runs) with #runs = 10




def problem(name):
    if name == 'chain':
        mdp = chain_mdp(0.9)
        K, controllers = chain_controllers()
        return mdp, K, controllers, np.array([0.8, -0.4]), 200
    mdp, K = random_mdp(7, 4, 3, 3, gamma=0.5)
    controllers = [TabularController(f'K{m}', K[m]) for m in range(3)]
    return mdp, K, controllers, np.array([0.5, -0.3, 0.2]), 40


def values_batch(mdp, K, probs):
    """V^{pi_p}(mu) for many mixtures p at once (batched linear solves)."""
    pi = np.einsum('nm,msa->nsa', probs, K)
    p_pi = np.einsum('nsa,sat->nst', pi, mdp.P)
    r_pi = np.einsum('nsa,sa->ns', pi, mdp.r)
    v = np.linalg.solve(np.eye(mdp.n_states) - mdp.gamma * p_pi, r_pi[..., None])[..., 0]
    return v @ mdp.mu


def sphere_quadrature(M, n=256):
    """Nodes and weights of the uniform measure on S^{M-1}: exact for trigonometric polynomials
    of high degree (M = 2: n equispaced angles; M = 3: Gauss-Legendre in z times n angles)."""
    phi = 2 * np.pi * np.arange(n) / n
    if M == 2:
        return np.stack([np.cos(phi), np.sin(phi)], axis=1), np.full(n, 1.0 / n)
    if M == 3:
        z, wz = np.polynomial.legendre.leggauss(n // 2)
        zz, pp = np.repeat(z, n), np.tile(phi, n // 2)
        rr = np.sqrt(1 - zz ** 2)
        return np.stack([rr * np.cos(pp), rr * np.sin(pp), zz], axis=1), np.repeat(wz / 2, n) / n
    raise NotImplementedError(M)


def smoothed_gradient(mdp, K, theta, alpha):
    """grad V_alpha(theta) = (M / alpha) E_u[V(theta + alpha u) u], u uniform on the sphere."""
    u, w = sphere_quadrature(len(theta))
    v = values_batch(mdp, K, softmax(theta + alpha * u))
    return len(theta) / alpha * (w * v) @ u


def play(mdp, controllers, thetas, keys, T, seed, crn):
    """Roll out the planned episodes: selection block = key; plant block = key (CRN) or index."""
    sel = BlockStream(seed, SELECTION, T).blocks(keys)
    pn = BlockStream(seed, PLANT, noise_stride(mdp, T)).blocks(keys if crn else np.arange(len(keys)))
    return rollout(mdp, controllers, softmax(thetas), T, mdp.gamma, pn, sel)


def run_gradest(name, n_estimates, crn_plant, seed, **kwargs):
    """n independent GradEst estimates at theta (one estimator object each, one batched rollout)."""
    mdp, K, controllers, theta, T = problem(name)
    rng = np.random.default_rng(seed)
    estimators = [est.GradEst(runs=10, rollouts=10, alpha=ALPHA, **kwargs) for _ in range(n_estimates)]
    plans = [e.plan(theta, rng) for e in estimators]
    per = len(plans[0][0])
    span = max(int(k.max()) + 1 for _, k in plans)
    thetas = np.concatenate([t for t, _ in plans])
    keys = np.concatenate([k + i * span for i, (_, k) in enumerate(plans)])
    batch = play(mdp, controllers, thetas, keys, T, seed, crn_plant)
    grads = np.array([e.gradient(theta, est.EpisodeResults(batch.returns[i * per:(i + 1) * per]), mdp.gamma)
                      for i, e in enumerate(estimators)])
    return grads, per, batch.steps / n_estimates


def run_score(name, n_estimates, episodes, seed):
    """n independent ScoreFunction estimates, with reward-to-go and with the whole return."""
    mdp, K, controllers, theta, T = problem(name)
    e = est.ScoreFunction(episodes=episodes)
    thetas, keys = e.plan(theta, np.random.default_rng(seed))
    assert keys.tolist() == list(range(episodes))
    all_keys = np.concatenate([keys + i * episodes for i in range(n_estimates)])
    batch = play(mdp, controllers, np.tile(thetas, (n_estimates, 1)), all_keys, T, seed, False)
    with_rewards, whole_return = [], []
    for i in range(n_estimates):
        sl = slice(i * episodes, (i + 1) * episodes)
        res = est.EpisodeResults(batch.returns[sl], batch.selections[sl], batch.rewards[sl], batch.sampled[sl])
        with_rewards.append(e.gradient(theta, res, mdp.gamma))
        whole_return.append(e.gradient(theta, dataclasses.replace(res, rewards=None), mdp.gamma))
    return np.array(with_rewards), np.array(whole_return), episodes, batch.steps / n_estimates


# Budgets: episodes per estimator and problem (chain episodes last ~15 ticks, random ones 40).
SCORE_ESTIMATES, SCORE_EPISODES = 600, 10           # 6000 episodes, shared by both score variants
GRADEST_ESTIMATES = {'paper': 100, 'two-sided': 50, 'two-sided-crn': 50}  # 10000 episodes each
VARIANCES: dict = {}


def report(name, label, grads, per, steps, target, what):
    mean = grads.mean(axis=0)
    se = grads.std(axis=0, ddof=1) / np.sqrt(len(grads))
    cov_trace = float(np.trace(np.atleast_2d(np.cov(grads.T))))
    VARIANCES[(name, label)] = (per * cov_trace, steps * cov_trace)
    print(f'\n[{name}] {label:>16}: mean {np.round(mean, 5)} vs {what} {np.round(target, 5)}, '
          f'se {np.round(se, 5)}, z {np.round((mean - target) / se, 2)}; '
          f'per-episode variance {per * cov_trace:.4g}, per env step {steps * cov_trace:.4g} '
          f'({per} episodes, {steps:.0f} steps per estimate)')
    return mean, se


@pytest.fixture(scope='module', params=['chain', 'random'])
def name(request):
    return request.param


def test_problem_setup_is_as_documented(name):
    mdp, K, _, theta, T = problem(name)
    v, g = value_and_gradient(mdp, K, theta)
    assert mdp.gamma ** T * (1 / (1 - mdp.gamma)) < 1e-8      # truncation is negligible
    assert np.linalg.norm(g) > 0.03                           # a gradient worth estimating
    # the quadrature reproduces grad V as alpha -> 0 (checks the identity and the quadrature)
    np.testing.assert_allclose(smoothed_gradient(mdp, K, theta, 1e-3), g, rtol=1e-5, atol=1e-9)
    # and two quadrature resolutions agree for the paper's alpha
    u, w = sphere_quadrature(len(theta), 128)
    coarse = len(theta) / ALPHA * (w * values_batch(mdp, K, softmax(theta + ALPHA * u))) @ u
    np.testing.assert_allclose(smoothed_gradient(mdp, K, theta, ALPHA), coarse, rtol=1e-10, atol=1e-12)
    bias = np.linalg.norm(smoothed_gradient(mdp, K, theta, ALPHA) - g) / np.linalg.norm(g)
    print(f'\n[{name}] grad V = {g}, relative smoothing bias at alpha = {ALPHA:.3f}: {bias:.3%}')
    assert bias < 0.05


def test_score_function_is_unbiased(name):
    mdp, K, _, theta, _ = problem(name)
    _, g = value_and_gradient(mdp, K, theta)
    with_rewards, whole_return, per, steps = run_score(name, SCORE_ESTIMATES, SCORE_EPISODES, seed=21)
    for label, grads in (('score (to-go)', with_rewards), ('score (return)', whole_return)):
        mean, se = report(name, label, grads, per, steps, g, 'grad V')
        assert np.all(np.abs(mean - g) < 4 * se), label
        assert np.all(se < 0.5 * np.abs(g).max())  # the test has power: the gradient is resolved
    # reward-to-go removes the past rewards' noise: strictly smaller variance
    assert np.trace(np.cov(with_rewards.T)) < np.trace(np.cov(whole_return.T))


@pytest.mark.parametrize('label', ['paper', 'two-sided', 'two-sided-crn'])
def test_gradest_is_unbiased_for_the_smoothed_gradient(name, label):
    mdp, K, _, theta, _ = problem(name)
    target = smoothed_gradient(mdp, K, theta, ALPHA)
    kwargs = {'paper': {}, 'two-sided': {'two_sided': True},
              'two-sided-crn': {'two_sided': True, 'common_random_numbers': True}}[label]
    grads, per, steps = run_gradest(name, GRADEST_ESTIMATES[label], label == 'two-sided-crn', seed=33, **kwargs)
    mean, se = report(name, label, grads, per, steps, target, 'grad V_alpha')
    assert np.all(np.abs(mean - target) < 4 * se)
    assert np.all(np.isfinite(se)) and np.all(se > 0)


def test_variance_ranking(name):
    """The ordering the project claims: score < two-sided CRN < two-sided < paper (per episode).

    Runs after the estimator tests of the same problem (pytest keeps file order) and reuses their
    measured variances; all inputs are seeded, so the ranking is reproducible.
    """
    labels = ['score (to-go)', 'two-sided-crn', 'two-sided', 'paper']
    missing = [lab for lab in labels if (name, lab) not in VARIANCES]
    if missing:
        pytest.skip(f'needs the estimator tests of {name} to run first: {missing}')
    per_episode = [VARIANCES[(name, lab)][0] for lab in labels]
    print(f'\n[{name}] per-episode variance: ' + ', '.join(f'{l} {v:.4g}' for l, v in zip(labels, per_episode)))
    assert per_episode == sorted(per_episode)
    assert per_episode[-1] > 10 * per_episode[0]


# -- deterministic properties of the estimators ----------------------------------------------------

def test_unit_sphere_directions():
    u = est.unit_sphere(np.random.default_rng(0), 50_000, 3)
    np.testing.assert_allclose(np.linalg.norm(u, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(u.mean(axis=0), 0.0, atol=4 / np.sqrt(3 * 50_000))
    np.testing.assert_allclose(u.T @ u / 50_000, np.eye(3) / 3, atol=0.01)


def test_gradest_plan_layout_and_keys():
    theta = np.array([0.1, -0.2, 0.3])
    e = est.GradEst(runs=3, rollouts=2, alpha=0.5, two_sided=True, common_random_numbers=True)
    thetas, keys = e.plan(theta, np.random.default_rng(1))
    assert thetas.shape == (12, 3)
    d = (thetas - theta).reshape(3, 2, 2, 3)  # (run, sign, rollout, M)
    np.testing.assert_allclose(d[:, 0], -d[:, 1])
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 0.5)
    np.testing.assert_array_equal(keys.reshape(3, 2, 2)[:, 0], keys.reshape(3, 2, 2)[:, 1])  # +u and -u share
    assert len(set(keys.tolist())) == 6
    e2 = est.GradEst(runs=3, rollouts=2, alpha=0.5, two_sided=True)
    assert len(set(e2.plan(theta, np.random.default_rng(1))[1].tolist())) == 12  # no CRN: all distinct


def test_gradest_formula_and_rescale():
    theta = np.zeros(2)
    e = est.GradEst(runs=2, rollouts=2, alpha=0.1, rescale=10.0)
    e.plan(theta, np.random.default_rng(0))
    u = e._state[0]  # the directions plan() drew
    returns = [1.0, 3.0, -1.0, 0.0]
    e_plain = est.GradEst(runs=2, rollouts=2, alpha=0.1)
    e_plain.plan(theta, np.random.default_rng(0))  # same rng seed: the same directions
    np.testing.assert_array_equal(e_plain._state[0], u)
    g = e_plain.gradient(theta, est.EpisodeResults(np.array(returns)), 0.9)
    expected = (2.0 * u[0] + (-0.5) * u[1]) / 2 * 2 / 0.1  # mean_i mr(i) u_i * M / alpha
    np.testing.assert_allclose(g, expected, rtol=1e-12)
    g_scaled = e.gradient(theta, est.EpisodeResults(np.array(returns)), 0.9)
    np.testing.assert_allclose(g_scaled, 10 * expected / np.linalg.norm(expected), rtol=1e-12)


def test_score_function_masking_and_dwell():
    theta = np.array([0.0, np.log(3.0)])  # pi = (0.25, 0.75)
    e = est.ScoreFunction(episodes=2, baseline=False)
    first = est.EpisodeResults(np.array([1.0]), selections=np.array([[1, 1, -1]]),
                               sampled=np.array([[True, False, False]]))
    second = est.EpisodeResults(np.array([2.0]), selections=np.array([[0, 1, 1]]),
                                sampled=np.array([[True, True, True]]))
    g = e.gradient(theta, est.EpisodeResults.concatenate([first, second]), 0.9)
    s0, s1 = np.array([1 - 0.25, -0.75]), np.array([-0.25, 1 - 0.75])
    expected = (1.0 * s1 + 2.0 * (s0 + 2 * s1)) / 2  # held ticks carry no score
    np.testing.assert_allclose(g, expected, rtol=1e-12)
    # a controller unavailable at a tick is removed from the softmax at that tick
    avail = np.ones((1, 3, 2), dtype=bool)
    avail[0, 1, 0] = False
    # the first episode is told without a mask: every controller was available to it
    masked = est.EpisodeResults.concatenate([first, dataclasses.replace(second, available=avail)])
    assert masked.available.shape == (2, 3, 2) and masked.available[0].all()
    g_mask = e.gradient(theta, masked, 0.9)
    expected_mask = (1.0 * s1 + 2.0 * (s0 + 0 * s1 + s1)) / 2  # pi restricted to {1}: score 0
    np.testing.assert_allclose(g_mask, expected_mask, rtol=1e-12)


def test_estimator_validation():
    with pytest.raises(ValueError, match='runs'):
        est.GradEst(runs=0)
    with pytest.raises(ValueError, match='rollouts'):
        est.GradEst(rollouts=1.5)
    with pytest.raises(ValueError, match='alpha'):
        est.GradEst(alpha=0.0)
    with pytest.raises(ValueError, match='rescale'):
        est.GradEst(rescale=-1.0)
    with pytest.raises(ValueError, match='episodes'):
        est.ScoreFunction(episodes=0)
    with pytest.raises(ValueError, match='gradient_fn'):
        est.ExactGradient(None)
    with pytest.raises(ValueError, match='selected controllers'):
        est.ScoreFunction(2).gradient(np.zeros(2), est.EpisodeResults(np.array([1.0, 0.0])), 0.9)


def test_episode_results_concatenate_fills_what_absence_means():
    """Parts told separately (the mixer tells one episode at a time) stack into one result set."""
    a = est.EpisodeResults(np.array([1.0]), selections=np.array([[0, 1, -1]]), rewards=np.array([[1.0, 2.0, 0.0]]))
    b = est.EpisodeResults(np.array([2.0, 3.0]), selections=np.array([[1, 1, 0], [0, 0, 0]]),
                           sampled=np.array([[True, False, True], [True, True, True]]),
                           available=np.ones((2, 3, 2), dtype=bool))
    both = est.EpisodeResults.concatenate([a, b])
    assert len(both) == 3 and both.returns.tolist() == [1.0, 2.0, 3.0]
    assert both.rewards is None                                  # b was told without rewards
    assert both.sampled.tolist()[0] == [True, True, False]       # a: every played tick was a draw
    assert both.available.shape == (3, 3, 2) and both.available.all()
    assert est.EpisodeResults.concatenate([a]) is a              # one part is used as it is
    assert est.EpisodeResults.concatenate([a, est.EpisodeResults(np.array([0.0]))]).selections is None


def test_score_gradient_does_not_depend_on_memory_layout():
    """The offline runner tells views of its tick-major records (Fortran-ordered), the mixer node
    stacked rows (C-ordered): with >= 8 episodes numpy's pairwise sums would differ by layout."""
    rng = np.random.default_rng(0)
    n, horizon, m = 10, 30, 3
    e = est.ScoreFunction(episodes=n)
    for _ in range(20):
        rewards_tick_major = rng.standard_normal((horizon, 40))
        as_views = rewards_tick_major.T[5:5 + n]
        sel, ret, theta = rng.integers(0, m, (n, horizon)), rng.standard_normal(n), rng.standard_normal(m)
        g_views = e.gradient(theta, est.EpisodeResults(ret, sel, as_views), 0.9)
        g_rows = e.gradient(theta, est.EpisodeResults(ret, sel, np.ascontiguousarray(as_views)), 0.9)
        assert g_views.tobytes() == g_rows.tobytes()
