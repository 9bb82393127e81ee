"""Exact evaluation of improper mixtures on finite MDPs (paper Sec. 3 and the MDP appendix).

A finite MDP is (P[s, a, s'], r[s, a], mu, gamma); a base controller is a row-stochastic matrix
K_m[s, a]. The mixture with weights p plays pi_p(a|s) = sum_m p_m K_m(s, a) (eq. (6)), so

* V^pi = (I - gamma P_pi)^{-1} r_pi, a linear solve, and V^pi(mu) = mu . V^pi;
* the gradient lemma (Lemma D.2): dV(mu)/dtheta_m = 1/(1-gamma) sum_s d_mu(s) pi_m A~(s, m),
  with A~(s, m) = sum_a K_m(s, a) Q(s, a) - V(s) and d_mu = (1-gamma) mu^T (I - gamma P_pi)^{-1}
  the discounted state-visitation measure.

:class:`FiniteMDP` is also a :class:`~improper_mixer.plant.BatchPlant`, so the estimators can be
checked by rollouts against these exact values.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import optimize

from .policy import softmax

__all__ = ['FiniteMDP', 'TabularController', 'mixture_policy', 'evaluate', 'value',
           'value_and_gradient', 'best_mixture']


def _rows_stochastic(x, name, axis=-1):
    if np.any(x < -1e-12) or not np.allclose(x.sum(axis=axis), 1.0, atol=1e-9):
        raise ValueError(f'{name} must be non-negative and sum to 1 along its last axis')


class FiniteMDP:
    """A finite MDP; also a batch plant whose state is the state index.

    Parameters
    ----------
    P : array_like, shape (S, A, S)
        Transition probabilities P[s, a, s'].
    r : array_like, shape (S, A)
        Expected one-step reward of taking a in s.
    mu : array_like, shape (S,)
        Start distribution.
    gamma : float in (0, 1)
    terminal : sequence of int, optional
        Absorbing zero-reward states; a rollout entering one ends its episode.
    """

    step_noise_dim = 2   # one uniform for the action, one for the next state
    start_noise_dim = 1  # one uniform for s_0 ~ mu
    state_dim = 1

    def __init__(self, P, r, mu, gamma, terminal=()):
        self.P = np.asarray(P, dtype=np.float64)
        self.r = np.asarray(r, dtype=np.float64)
        self.mu = np.asarray(mu, dtype=np.float64)
        s, a = self.r.shape
        if self.P.shape != (s, a, s):
            raise ValueError(f'P must have shape {(s, a, s)}, got {self.P.shape}')
        if self.mu.shape != (s,):
            raise ValueError(f'mu must have shape {(s,)}, got {self.mu.shape}')
        _rows_stochastic(self.P, 'P')
        _rows_stochastic(self.mu, 'mu')
        if not (0.0 < gamma < 1.0):
            raise ValueError(f'gamma must lie in (0, 1), got {gamma}')
        self.gamma = float(gamma)
        self.terminal = np.zeros(s, dtype=bool)
        self.terminal[list(terminal)] = True
        self.n_states, self.n_actions = s, a
        self.action_dim = a
        self.state_names = ('state',)
        self.neutral_action = np.full(a, 1.0 / a)
        self._cum_p = np.cumsum(self.P, axis=-1)
        self._cum_mu = np.cumsum(self.mu)
        self._s = np.zeros(0, dtype=np.int64)

    # -- BatchPlant --------------------------------------------------------------------------------
    def reset(self, noise, episodes=None):
        noise = np.asarray(noise, dtype=np.float64).reshape(-1, 1)
        self._s = np.minimum(np.sum(noise >= self._cum_mu[None, :-1], axis=1), self.n_states - 1)
        return self._s[:, None].astype(np.float64)

    def step(self, actions, noise):
        """``actions`` are action distributions (B, A) (see :class:`TabularController`)."""
        actions = np.asarray(actions, dtype=np.float64)
        noise = np.asarray(noise, dtype=np.float64)
        cum_a = np.cumsum(actions, axis=1)
        a = np.minimum(np.sum(noise[:, :1] >= cum_a[:, :-1], axis=1), self.n_actions - 1)
        s = self._s
        reward = self.r[s, a]
        nxt = np.sum(noise[:, 1:2] >= self._cum_p[s, a, :-1], axis=1)
        self._s = np.minimum(nxt, self.n_states - 1)
        return self._s[:, None].astype(np.float64), reward, self.terminal[self._s]


@dataclass
class TabularController:
    """K[s, a] as a controller: maps state indices to action distributions."""

    name: str
    K: np.ndarray

    def act(self, states):
        return np.asarray(self.K)[np.asarray(states, dtype=np.int64)[:, 0]]


def mixture_policy(K, probabilities) -> np.ndarray:
    """pi(a|s) = sum_m p_m K_m(s, a) (eq. (6)); K has shape (M, S, A)."""
    return np.tensordot(np.asarray(probabilities, dtype=np.float64), np.asarray(K, dtype=np.float64), axes=1)


def evaluate(mdp: FiniteMDP, K, probabilities):
    """State values V (S,), action values Q (S, A) and visitation d_mu (S,) of the mixture."""
    pi = mixture_policy(K, probabilities)
    p_pi = np.einsum('sa,sat->st', pi, mdp.P)
    r_pi = np.einsum('sa,sa->s', pi, mdp.r)
    lhs = np.eye(mdp.n_states) - mdp.gamma * p_pi
    v = np.linalg.solve(lhs, r_pi)
    q = mdp.r + mdp.gamma * mdp.P @ v
    d_mu = (1.0 - mdp.gamma) * np.linalg.solve(lhs.T, mdp.mu)
    return v, q, d_mu


def value(mdp: FiniteMDP, K, theta=None, probabilities=None) -> float:
    """V^{pi_theta}(mu) for softmax weights ``theta`` or a direct mixture ``probabilities``."""
    p = softmax(theta) if probabilities is None else np.asarray(probabilities, dtype=np.float64)
    v, _, _ = evaluate(mdp, K, p)
    return float(mdp.mu @ v)


def value_and_gradient(mdp: FiniteMDP, K, theta):
    """V^{pi_theta}(mu) and its exact gradient in theta (the gradient lemma, Lemma D.2)."""
    K = np.asarray(K, dtype=np.float64)
    p = softmax(theta)
    v, q, d_mu = evaluate(mdp, K, p)
    a_tilde = np.einsum('msa,sa->sm', K, q) - v[:, None]  # A~(s, m)
    grad = (d_mu @ a_tilde) * p / (1.0 - mdp.gamma)
    return float(mdp.mu @ v), grad


def best_mixture(mdp: FiniteMDP, K, n_starts: int = 8, seed: int = 0):
    """The best mixture pi* over the simplex and V*(mu), by multi-start L-BFGS on theta.

    V is non-concave in theta (Lemma 4.1), hence the restarts; the corners are always tried.
    """
    K = np.asarray(K, dtype=np.float64)
    m = K.shape[0]
    rng = np.random.default_rng(seed)
    starts = [np.zeros(m)] + [8.0 * np.eye(m)[i] for i in range(m)]
    starts += [rng.normal(0, 2, m) for _ in range(n_starts)]
    best_p, best_v = None, -np.inf
    for x0 in starts:
        res = optimize.minimize(lambda th: tuple(-x for x in _vg(mdp, K, th)), x0, jac=True,
                                method='L-BFGS-B', options={'maxiter': 500, 'gtol': 1e-12})
        v = value(mdp, K, res.x)
        if v > best_v:
            best_p, best_v = softmax(res.x), v
    for i in range(m):  # exact corners
        v = value(mdp, K, probabilities=np.eye(m)[i])
        if v > best_v:
            best_p, best_v = np.eye(m)[i], v
    return best_p, best_v


def _vg(mdp, K, theta):
    v, g = value_and_gradient(mdp, K, theta)
    return v, g
