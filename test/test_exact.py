"""Unit tests of improper_mixer.exact: linear-solve values, the gradient lemma, best_mixture."""
from __future__ import annotations

import numpy as np
import pytest

from improper_mixer.exact import (FiniteMDP, TabularController, best_mixture, evaluate,
                                  mixture_policy, value, value_and_gradient)
from improper_mixer.plant import BatchPlant, noise_stride
from improper_mixer.rollout import rollout
from improper_mixer.streams import PLANT, SELECTION, BlockStream
from mdp_helpers import random_mdp
from sim_nodes.finite_mdps import chain_controllers, chain_mdp




def mc_returns(mdp, K, p, episodes, T, seed=0, dwell=1):
    controllers = [TabularController(f'K{m}', K[m]) for m in range(len(K))]
    pn = BlockStream(seed, PLANT, noise_stride(mdp, T)).blocks(np.arange(episodes))
    un = BlockStream(seed, SELECTION, T).blocks(np.arange(episodes))
    probs = np.broadcast_to(p, (episodes, len(K)))
    return rollout(mdp, controllers, probs, T, mdp.gamma, pn, un, dwell_ticks=dwell)


def test_finite_mdp_is_a_batch_plant():
    mdp, _ = random_mdp(0, 3, 2, 2)
    assert isinstance(mdp, BatchPlant)
    assert (mdp.state_dim, mdp.action_dim, mdp.start_noise_dim, mdp.step_noise_dim) == (1, 2, 1, 2)


def test_value_is_the_bellman_fixed_point():
    mdp, K = random_mdp(1, 5, 3, 3, gamma=0.9)
    p = np.array([0.2, 0.5, 0.3])
    v, q, d = evaluate(mdp, K, p)
    pi = mixture_policy(K, p)
    np.testing.assert_allclose(pi.sum(axis=1), 1.0)
    np.testing.assert_allclose(v, (pi * q).sum(axis=1), atol=1e-12)          # V = sum_a pi Q
    np.testing.assert_allclose(q, mdp.r + mdp.gamma * mdp.P @ v, atol=1e-12)  # Bellman
    # d_mu is a distribution: (1-gamma) sum_t gamma^t Pr(s_t = s)
    assert abs(d.sum() - 1.0) < 1e-12 and np.all(d >= 0)
    p_pi = np.einsum('sa,sat->st', pi, mdp.P)
    series = sum((1 - mdp.gamma) * mdp.gamma ** t * mdp.mu @ np.linalg.matrix_power(p_pi, t) for t in range(400))
    np.testing.assert_allclose(d, series, atol=1e-12)
    assert value(mdp, K, probabilities=p) == pytest.approx(mdp.mu @ v, abs=1e-14)
    assert value(mdp, K, theta=np.log(p)) == pytest.approx(mdp.mu @ v, abs=1e-12)


@pytest.mark.parametrize('case', ['random', 'chain'])
def test_value_matches_monte_carlo_rollouts(case):
    if case == 'random':
        mdp, K = random_mdp(2, 4, 3, 3, gamma=0.8)
        p, T, n = np.array([0.5, 0.2, 0.3]), 120, 10_000   # 0.8^120 * max V < 1e-11
    else:
        mdp = chain_mdp(0.9)
        K, _ = chain_controllers()
        p, T, n = np.array([0.3, 0.7]), 200, 10_000         # episodes end at s_10 long before T
    batch = mc_returns(mdp, K, p, n, T, seed=5)
    exact = value(mdp, K, probabilities=p)
    mean, se = batch.returns.mean(), batch.returns.std(ddof=1) / np.sqrt(n)
    print(f'{case}: exact V = {exact:.6f}, Monte-Carlo {mean:.6f} +- {se:.6f}')
    assert abs(mean - exact) < 4 * se
    assert se < 0.02 * exact  # the comparison is sharp enough to mean something
    if case == 'chain':
        assert batch.terminated.all()


@pytest.mark.parametrize('seed', range(6))
def test_gradient_lemma_matches_finite_differences(seed):
    rng = np.random.default_rng(100 + seed)
    S, A, M = int(rng.integers(2, 7)), int(rng.integers(2, 4)), int(rng.integers(2, 5))
    gamma = float(rng.choice([0.5, 0.9, 0.95]))
    mdp, K = random_mdp(seed, S, A, M, gamma=gamma)
    h = 1e-5
    for _ in range(3):
        theta = rng.normal(0, 1.5, M)
        v, g = value_and_gradient(mdp, K, theta)
        assert v == pytest.approx(value(mdp, K, theta), abs=1e-13)
        fd = np.array([(value(mdp, K, theta + h * e) - value(mdp, K, theta - h * e)) / (2 * h)
                       for e in np.eye(M)])
        rel = np.linalg.norm(g - fd) / np.linalg.norm(g)
        assert rel < 1e-6, (S, A, M, gamma, rel)
        assert abs(g.sum()) < 1e-12 * max(1.0, np.abs(g).max())  # softmax: invariant to theta + c


def test_gradient_lemma_on_the_chain_with_a_terminal_state():
    mdp = chain_mdp(0.9)
    K, _ = chain_controllers()
    theta = np.array([0.8, -0.4])
    _, g = value_and_gradient(mdp, K, theta)
    h = 1e-5
    fd = np.array([(value(mdp, K, theta + h * e) - value(mdp, K, theta - h * e)) / (2 * h) for e in np.eye(2)])
    assert np.linalg.norm(g - fd) / np.linalg.norm(g) < 1e-6
    assert g[0] < 0 < g[1]  # theta favours K1 too much: the gradient points back to the middle


def test_best_mixture_on_the_chain():
    mdp = chain_mdp(0.9)
    K, _ = chain_controllers()
    p_star, v_star = best_mixture(mdp, K)
    np.testing.assert_allclose(p_star, [0.5, 0.5], atol=1e-6)
    assert v_star == pytest.approx(value(mdp, K, probabilities=[0.5, 0.5]), abs=1e-12)
    grid = np.linspace(0, 1, 201)
    values = np.array([value(mdp, K, probabilities=[q, 1 - q]) for q in grid])
    assert v_star >= values.max() - 1e-12
    assert v_star > value(mdp, K, probabilities=[1, 0]) + 0.1


def test_best_mixture_finds_a_corner_when_one_controller_dominates():
    # Bandit-over-bandits (S = 1): V is linear in the mixture, the best arm's controller wins.
    means = np.array([0.9, 0.5, 0.2])
    mdp = FiniteMDP(np.ones((1, 3, 1)), means[None], np.ones(1), 0.9)
    K = np.array([[0.1, 0.8, 0.1], [0.8, 0.1, 0.1], [0.1, 0.1, 0.8]])[:, None, :]
    p_star, v_star = best_mixture(mdp, K, n_starts=1)
    np.testing.assert_allclose(p_star, [0, 1, 0], atol=1e-9)
    assert v_star == pytest.approx((0.8 * 0.9 + 0.1 * 0.5 + 0.1 * 0.2) / 0.1, rel=1e-12)


def test_finite_mdp_validation():
    with pytest.raises(ValueError, match='P'):
        FiniteMDP(np.ones((2, 2, 3)), np.zeros((2, 2)), [1, 0], 0.9)
    with pytest.raises(ValueError, match='mu'):
        FiniteMDP(np.full((2, 2, 2), 0.5), np.zeros((2, 2)), [0.5, 0.6], 0.9)
    with pytest.raises(ValueError, match='gamma'):
        FiniteMDP(np.full((2, 2, 2), 0.5), np.zeros((2, 2)), [0.5, 0.5], 1.0)


def test_finite_mdp_sampling_frequencies():
    """The plant's own inverse-CDF draws of s_0, a and s' follow mu, K and P."""
    mdp, K = random_mdp(3, 3, 2, 1)
    n = 100_000
    rng = np.random.default_rng(0)
    s0 = mdp.reset(rng.random((n, 1)))[:, 0].astype(int)
    freq = np.bincount(s0, minlength=3) / n
    assert np.all(np.abs(freq - mdp.mu) < 4 * np.sqrt(mdp.mu * (1 - mdp.mu) / n))
    mdp.reset(np.zeros((n, 1)))  # every episode starts in state 0
    actions = np.broadcast_to(K[0][0], (n, 2))
    s1, rew, _ = mdp.step(actions, rng.random((n, 2)))
    expected = K[0][0] @ mdp.P[0]  # Pr(s_1 = s')
    freq = np.bincount(s1[:, 0].astype(int), minlength=3) / n
    assert np.all(np.abs(freq - expected) < 4 * np.sqrt(expected * (1 - expected) / n))
    assert rew.mean() == pytest.approx(K[0][0] @ mdp.r[0], abs=4 * rew.std() / np.sqrt(n))
