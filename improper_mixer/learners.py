"""Learners of the mixture weights, with one ask/tell interface.

``ask()`` gives the parameters to roll out next (a :class:`RolloutPlan`), ``tell(...)`` takes each
finished episode's return (and, for the score estimator, the controller indices sampled in it);
the learner decides when it has enough episodes to update theta. ``ask_batch()`` gives the rest
of the iteration as one :class:`PlanBatch` of stacked arrays and ``tell`` takes stacked arrays
back, so the offline path handles thousands of episodes per iteration without a Python object per
episode; the mixer node asks and tells one episode at a time through the same calls. The learner owns neither the
plant nor the loop, so the offline batch runner and the ROS mixer node drive the *same* object.

* :class:`SoftmaxPG`: softmax policy gradient ascent theta <- theta + eta * g (Algorithm 1 with
  an exact gradient oracle; Algorithm 3, SPGE, with the GradEst estimate of Algorithm 4; and the
  score-function estimator we add). The gradient estimators live in
  :mod:`improper_mixer.estimators`.
* :class:`ProjectionFreePG`: Algorithm 2 for bandits-over-bandits, on the simplex directly.
* :class:`NaturalPG`: natural policy gradient with per-tick credit, a learned baseline and an
  SNR-gated step (the ``natural`` estimator), one update per episode.
* :class:`ResponseSurface` (``response-surface``, the default): the mixture as an experiment with
  mixtures, a Scheffé quadratic fitted to episode returns on simplex-lattice designs, one episode
  per update; its recommendation is the fitted maximiser, tested against the best single controller.
* :class:`Exp3`, :class:`UCB1`: bandits over the controllers as arms, one controller per episode.

An update whose gradient or new theta is not finite is refused (:class:`DivergenceError`) and
theta is kept, so the mixture never holds NaN probabilities.
"""
from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from . import estimators as est
from .policy import softmax, validate_probabilities, validate_theta
from .streams import LEARNER, seed_sequence

__all__ = ['RolloutPlan', 'PlanBatch', 'SoftmaxPG', 'LearnerSettings', 'ask_together', 'tell_together', 'ProjectionFreePG',
           'NaturalPG', 'ResponseSurface', 'Exp3', 'UCB1', 'DivergenceError', 'theorem_5_1_step_size', 'make_learner']


class DivergenceError(ValueError, FloatingPointError):
    """An update was refused because its gradient or the new theta is not finite.

    The learner keeps the theta it had (and the episodes of the refused update may be told again);
    a ValueError so that command lines report it as a bad setting (e.g. a learning rate of 1e308),
    a FloatingPointError for callers that catch numerical failures.
    """


def theorem_5_1_step_size(gamma: float) -> float:
    """eta = (1-gamma)^2 / (7 gamma^2 + 4 gamma + 5), the step size of Theorem 5.1."""
    _check_gamma(gamma)
    return (1.0 - gamma) ** 2 / (7.0 * gamma ** 2 + 4.0 * gamma + 5.0)


def _check_gamma(gamma):
    if not (0.0 < float(gamma) < 1.0):
        raise ValueError(f'gamma must lie in (0, 1), got {gamma}')


@dataclass(frozen=True)
class RolloutPlan:
    """One episode to play: the parameters, the mixture they induce, and its noise key.

    ``noise_key`` indexes the episode's block of the selection stream (and of the plant stream
    when the runner uses common random numbers); episodes sharing a key see the same uniforms.
    """

    theta: np.ndarray
    probabilities: np.ndarray
    noise_key: int
    index: int  # position within the current iteration


@dataclass(frozen=True, eq=False)
class PlanBatch(Sequence):
    """Episodes of one iteration as stacked arrays; a sequence of :class:`RolloutPlan` rows.

    Attributes
    ----------
    thetas, probabilities : ndarray, shape (n, M)
    noise_keys : ndarray of int64, shape (n,)
    start : int
        Position of the first row within the iteration.
    """

    thetas: np.ndarray
    probabilities: np.ndarray
    noise_keys: np.ndarray
    start: int = 0

    def __len__(self) -> int:
        return len(self.noise_keys)

    def __getitem__(self, i):
        if isinstance(i, slice):
            lo, _, _ = i.indices(len(self))
            if i.step not in (None, 1):
                raise ValueError('PlanBatch slices must be contiguous')
            return PlanBatch(self.thetas[i], self.probabilities[i], self.noise_keys[i], self.start + lo)
        i = range(len(self))[i]  # negative indices and bounds, as for a list
        return RolloutPlan(self.thetas[i], self.probabilities[i], int(self.noise_keys[i]), self.start + i)


@dataclass
class UpdateRecord:
    iteration: int
    theta: np.ndarray
    probabilities: np.ndarray
    gradient: np.ndarray
    mean_return: float
    episodes: int


class _PlannedLearner:
    """Shared ask/tell bookkeeping: a plan of episodes per iteration, results collected in order."""

    def __init__(self, n_controllers: int, seed: int = 0, trial: int = 0):
        if int(n_controllers) != n_controllers or n_controllers < 1:
            raise ValueError(f'n_controllers must be a positive integer, got {n_controllers}')
        self.n_controllers = int(n_controllers)
        self.seed = int(seed)
        self.trial = int(trial)
        self.rng = np.random.default_rng(seed_sequence(seed, LEARNER, trial))
        self.iteration = 0
        self.next_key = 0
        self.history: list[UpdateRecord] = []
        self.episodes_done = 0   # episodes of every completed update (the sum over history, kept)
        self._plan: PlanBatch | None = None
        self._plan_start = None  # (rng state, next_key) before the current plan was drawn
        self._asked = 0
        self._told = 0
        self._results: list[est.EpisodeResults] = []  # the parts told so far, in order
        self._initial = None  # (theta, probabilities) before the first update

    # -- planning -------------------------------------------------------------------------------
    def _make_plan(self) -> PlanBatch:  # pragma: no cover - abstract
        raise NotImplementedError

    def _ensure_plan(self):
        if self._plan is None:
            self._mark_plan_start()
            self._install_plan(self._make_plan())

    def _mark_plan_start(self):
        # Drawing the plan advances rng and next_key; a checkpoint taken while the plan is in
        # progress must hold the state before it, so that resuming replays the same plan.
        self._plan_start = (self.rng.bit_generator.state, self.next_key)  # a fresh dict
        if self._initial is None and self.iteration == 0:
            # the parameters before any update: the first entry of theta_history()
            self._initial = (np.array(self.theta, dtype=np.float64), np.array(self.probabilities, dtype=np.float64))

    def _install_plan(self, plan: PlanBatch):
        self._plan = plan
        self._asked = 0
        self._told = 0
        self._results = []

    def _ready_to_update(self, n: int) -> bool:
        """Every episode of the iteration was asked for (n of them) and none told yet."""
        return self._plan is not None and len(self._plan) == n > 0 and self._asked == n and self._told == 0

    @property
    def episodes_per_update(self) -> int:
        self._ensure_plan()
        return len(self._plan)

    def ask(self) -> RolloutPlan:
        """The next episode to roll out in the current iteration."""
        self._ensure_plan()
        if self._asked >= len(self._plan):
            raise RuntimeError('all episodes of this iteration were asked for; tell() their results first')
        plan = self._plan[self._asked]
        self._asked += 1
        return plan

    def ask_batch(self) -> PlanBatch:
        """Every episode of the current iteration not yet asked for (the offline batch path)."""
        self._ensure_plan()
        plans = self._plan[self._asked:] if self._asked else self._plan
        self._asked = len(self._plan)
        return plans

    def tell(self, returns, selections=None, rewards=None, sampled=None, available=None):
        """Record finished episodes, in the order they were asked for; update when complete.

        Parameters
        ----------
        returns : array_like, shape (n,)
            Discounted return of each episode.
        selections : array_like of int, shape (n, T), optional
            Controller applied at each tick (-1 after the episode ended).
        rewards : array_like, shape (n, T), optional
            Per-tick rewards (0 after the episode ended), for reward-to-go in the score estimator.
        sampled : array_like of bool, shape (n, T), optional
            Ticks where the controller was drawn afresh (False while a dwell holds it).
        available : array_like of bool, shape (n, T, M), optional
            Controllers that could be drawn at each tick (a masked controller is not).

        Returns
        -------
        UpdateRecord or None
            The update made, if these episodes completed the iteration.
        """
        self._ensure_plan()
        returns = np.atleast_1d(np.asarray(returns, dtype=np.float64))
        n = returns.shape[0]
        if not np.all(np.isfinite(returns)):
            raise ValueError(f'returns must be finite, got {returns}')
        if self._told + n > self._asked:
            raise ValueError(f'told {self._told + n} episodes but only {self._asked} were asked for')
        extras = {'selections': selections, 'rewards': rewards, 'sampled': sampled, 'available': available}
        for key, value in extras.items():
            if value is not None:
                value = np.asarray(value)
                if value.ndim == (2 if key != 'available' else 3) - 1:
                    value = value[None]
                if value.shape[0] != n:
                    raise ValueError(f'{key} has {value.shape[0]} episodes but returns has {n}')
                extras[key] = value
        if n:
            self._results.append(est.EpisodeResults(returns, **extras))
            self._told += n
        if self._told == len(self._plan):
            try:
                return self._update()
            except Exception:
                # A refused update leaves the learner as it was, so the episodes can be told again.
                if n:
                    self._results.pop()
                    self._told -= n
                raise
        return None

    def _told_results(self) -> est.EpisodeResults:
        """Every episode told in this iteration, stacked (one part is used as it is: no copy)."""
        return est.EpisodeResults.concatenate(self._results)

    def _finish_iteration(self, gradient, new_theta_probs, theta, mean_return, episodes):
        record = UpdateRecord(self.iteration + 1, np.array(theta), np.array(new_theta_probs),
                              np.asarray(gradient, dtype=np.float64), float(mean_return), int(episodes))
        self.history.append(record)
        self.episodes_done += record.episodes
        self.iteration += 1
        self._plan = None
        self._asked = 0
        self._told = 0
        self._results = []
        return record

    # -- history ---------------------------------------------------------------------------------
    def theta_history(self) -> list:
        """theta before the first update, then after each update (arrays)."""
        first = [self._initial[0]] if self._initial is not None else [np.array(self.theta, dtype=np.float64)]
        return first + [r.theta for r in self.history]

    def probability_history(self) -> list:
        """The mixture before the first update, then after each update (arrays)."""
        first = [self._initial[1]] if self._initial is not None else [np.array(self.probabilities, dtype=np.float64)]
        return first + [r.probabilities for r in self.history]

    # -- checkpoints -----------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """Everything needed to resume after the last completed update (JSON-serialisable)."""
        if self._plan is not None:
            rng_state, next_key = self._plan_start
        else:
            rng_state, next_key = self.rng.bit_generator.state, self.next_key
        return {
            'class': type(self).__name__,
            'iteration': self.iteration,
            'next_key': next_key,
            'rng': copy.deepcopy(rng_state),
            'params': self._params_state(),
            'initial': None if self._initial is None else [a.tolist() for a in self._initial],
            'history': [{'iteration': r.iteration, 'theta': r.theta.tolist(), 'probabilities': r.probabilities.tolist(),
                         'gradient': r.gradient.tolist(), 'mean_return': r.mean_return, 'episodes': r.episodes}
                        for r in self.history],
        }

    def load_state_dict(self, state: dict) -> None:
        if state.get('class') != type(self).__name__:
            raise ValueError(f"checkpoint is for {state.get('class')}, not {type(self).__name__}")
        self.iteration = int(state['iteration'])
        self.next_key = int(state['next_key'])
        self.rng.bit_generator.state = state['rng']
        self._load_params(state['params'])
        initial = state.get('initial')
        self._initial = None if initial is None else tuple(np.asarray(a, dtype=np.float64) for a in initial)
        self.history = [UpdateRecord(int(r['iteration']), np.asarray(r['theta'], dtype=np.float64),
                                     np.asarray(r['probabilities'], dtype=np.float64),
                                     np.asarray(r['gradient'], dtype=np.float64), float(r['mean_return']),
                                     int(r['episodes'])) for r in state.get('history', [])]
        self.episodes_done = sum(r.episodes for r in self.history)
        self._plan = None
        self._asked = 0
        self._told = 0
        self._results = []


class SoftmaxPG(_PlannedLearner):
    """Softmax policy gradient over the mixture weights theta (Algorithms 1 and 3).

    Parameters
    ----------
    n_controllers : int
        Number M of base controllers.
    estimator : GradientEstimator
        :class:`~improper_mixer.estimators.ExactGradient`, :class:`~improper_mixer.estimators.GradEst`
        (paper, optionally two-sided with common random numbers) or
        :class:`~improper_mixer.estimators.ScoreFunction`.
    learning_rate : float, optional
        Step size eta (> 0). Constant, which also lets the learner track a drifting plant. Default:
        Theorem 5.1's (1-gamma)^2/(7 gamma^2+4 gamma+5).
    gamma : float
        Discount factor in (0, 1).
    theta0 : float or array_like
        Initial weights; the paper initialises every theta_m = 1.
    seed, trial : int
        Seed of the learner's own stream (the perturbation directions u).
    """

    def __init__(self, n_controllers, estimator, learning_rate=None, gamma=0.9, theta0=1.0,
                 seed=0, trial=0):
        super().__init__(n_controllers, seed, trial)
        _check_gamma(gamma)
        self.gamma = float(gamma)
        if learning_rate is None:
            learning_rate = theorem_5_1_step_size(gamma)
        if not (np.isfinite(learning_rate) and learning_rate > 0):
            raise ValueError(f'learning_rate must be a positive finite number, got {learning_rate}')
        self.learning_rate = float(learning_rate)
        if not isinstance(estimator, est.GradientEstimator):
            raise ValueError(f'estimator must be a GradientEstimator, got {estimator!r}')
        self.estimator = estimator
        theta = np.broadcast_to(np.asarray(theta0, dtype=np.float64), (self.n_controllers,)).copy()
        self.theta = validate_theta(theta, 'theta0')
        self._plan_state = None  # what the estimator drew with the plan, for its gradient

    @property
    def probabilities(self) -> np.ndarray:
        return softmax(self.theta)

    def _make_plan(self):
        return SoftmaxPG._plans_together([self])[0]

    def _update(self):
        return SoftmaxPG._update_together([self], self._told_results().stacked())[0]

    def _same_settings(self) -> tuple:
        """Learners with equal keys can be planned and updated together (see ask_together): the
        estimator's settings also fix the number of episodes per iteration."""
        return (SoftmaxPG, self.estimator.settings(), self.gamma, self.n_controllers)

    @staticmethod
    def _plans_together(learners) -> list[PlanBatch]:
        """The next plan of each learner (same settings), drawn in one pass of their estimator.

        Each learner draws from its own rng, in learner order; the arithmetic runs once on the
        stacked (K, ...) arrays and gives every learner the floats it would get alone.
        """
        estimator = learners[0].estimator
        planned, keys, state = estimator.plan_many(np.stack([lr.theta for lr in learners]),
                                                   [lr.rng for lr in learners])
        # every episode of every learner in one call; softmax works row by row, so computing it
        # once per distinct theta and repeating the rows gives the same floats at a fraction of
        # the cost (a softmax over a short last axis is numpy's slow path)
        r = estimator.episodes_per_theta
        if r > 1 and planned.shape[1] % r == 0:
            probs = softmax(planned[:, ::r]).repeat(r, axis=1)
        else:
            probs = softmax(planned)
        keys = np.asarray(keys, dtype=np.int64)
        span = int(keys.max()) + 1 if keys.size else 0
        plans = []
        for k, lr in enumerate(learners):
            lr._plan_state = None if state is None else state[k]
            plans.append(PlanBatch(planned[k], probs[k], lr.next_key + keys))
            lr.next_key += span
        return plans

    @staticmethod
    def _update_together(learners, results: est.EpisodeResults) -> list[UpdateRecord]:
        """theta <- theta + eta g for each learner (same settings), from results (K, n, ...).

        Nothing changes if any learner's gradient is refused.
        """
        thetas = np.stack([lr.theta for lr in learners])
        states = None if learners[0]._plan_state is None else np.stack([lr._plan_state for lr in learners])
        g = np.asarray(learners[0].estimator.gradient_many(thetas, results, learners[0].gamma, states),
                       dtype=np.float64)
        finite = np.isfinite(g).all(axis=-1)
        if not finite.all():
            k = int(np.argmin(finite))
            raise DivergenceError(f'gradient estimate is not finite: {g[k]}'
                                  + (f' (trial {learners[k].trial})' if len(learners) > 1 else '')
                                  + '; update refused, theta kept')
        rates = np.array([lr.learning_rate for lr in learners])[:, None]
        with np.errstate(over='ignore', invalid='ignore'):
            new_thetas = thetas + rates * g
        finite = np.isfinite(new_thetas).all(axis=-1)
        if not finite.all():
            k = int(np.argmin(finite))
            raise DivergenceError(f'the update diverged: theta + {learners[k].learning_rate:g} * gradient '
                                  f'{g[k]} is not finite' + (f' (trial {learners[k].trial})' if len(learners) > 1 else '')
                                  + '; update refused, theta kept (lower the learning rate)')
        probs = softmax(new_thetas)
        n = results.returns.shape[-1]
        means = results.returns.mean(axis=-1) if n else np.full(len(learners), np.nan)
        records = []
        for k, lr in enumerate(learners):
            lr.theta = new_thetas[k]
            records.append(lr._finish_iteration(g[k], probs[k], new_thetas[k], means[k], n))
        return records

    def _params_state(self):
        return {'theta': self.theta.tolist()}

    def _load_params(self, params):
        self.theta = validate_theta(np.asarray(params['theta']), 'checkpoint theta')


class ProjectionFreePG(_PlannedLearner):
    """Projection-free policy gradient for bandits-over-bandits (Algorithm 2).

    The mixture is parameterised directly by pi on the simplex. Each round plays one controller
    m_t ~ pi_t and receives a reward R in [0, 1]; every m other than the current leader
    m_* = argmax pi_t gets the importance-weighted step with the per-controller rate
    alpha * pi_t(m)^2 (Sec. 5.2), which keeps pi inside the simplex, and the leader takes the
    remaining mass.

    Parameters
    ----------
    n_controllers : int
    alpha : float in (0, 1)
        The rate constant; Theorem 5.2 needs it small compared with the reward gaps.
    """

    def __init__(self, n_controllers, alpha=0.1, seed=0, trial=0, arm_per_episode=False, scale_returns=False):
        super().__init__(n_controllers, seed, trial)
        if not (0.0 < alpha < 1.0):
            raise ValueError(f'alpha must lie in (0, 1), got {alpha}')
        self.alpha = float(alpha)
        self.pi = np.full(self.n_controllers, 1.0 / self.n_controllers)
        self.arm_per_episode = bool(arm_per_episode)
        self.scale_returns = bool(scale_returns)
        self.low = self.high = None  # range of the returns seen (scale_returns)

    @property
    def probabilities(self) -> np.ndarray:
        return self.pi.copy()

    @property
    def theta(self) -> np.ndarray:
        # The direct parameterisation: theta is pi itself.
        return self.pi.copy()

    def _make_plan(self):
        key = self.next_key
        self.next_key += 1
        if self.arm_per_episode:
            # m_t ~ pi_t, played for the whole episode: a one-hot plan (a round of Algorithm 2)
            onehot = np.zeros(self.n_controllers)
            onehot[int(self.rng.choice(self.n_controllers, p=self.pi / self.pi.sum()))] = 1.0
            return PlanBatch(self.pi[None].copy(), onehot[None], np.array([key], dtype=np.int64))
        return PlanBatch(self.pi[None].copy(), self.pi[None].copy(), np.array([key], dtype=np.int64))

    def _update(self):
        results = self._told_results()
        if self.arm_per_episode:
            m_t = int(np.argmax(self._plan.probabilities[0]))
        else:
            if results.selections is None:
                raise ValueError('ProjectionFreePG.tell needs the selected controller (selections)')
            m_t = int(np.asarray(results.selections[0]).ravel()[0])
        reward = float(results.returns[0])
        if self.scale_returns:
            # the return mapped to [0, 1] by the range seen so far (Algorithm 2 needs R in [0, 1])
            self.low = reward if self.low is None else min(self.low, reward)
            self.high = reward if self.high is None else max(self.high, reward)
            reward = 0.5 if self.high <= self.low else (reward - self.low) / (self.high - self.low)
        if not (0.0 <= reward <= 1.0):
            raise ValueError(f'Algorithm 2 needs rewards in [0, 1], got {reward}')
        pi = self.pi
        leader = int(np.argmax(pi))
        # Importance-weighted reward estimates R 1{m_t = m} / pi(m) (eq. (8)).
        hat = np.zeros_like(pi)
        hat[m_t] = reward / pi[m_t]
        step = self.alpha * pi ** 2 * (hat - hat[leader])
        new = pi + step
        new[leader] = 0.0
        new[leader] = 1.0 - new.sum()
        self.pi = validate_probabilities(np.clip(new, 0.0, 1.0) / np.clip(new, 0.0, 1.0).sum(), 'pi')
        return self._finish_iteration(step, self.pi, self.pi, results.returns.mean(), len(results))

    def _params_state(self):
        return {'pi': self.pi.tolist(), 'low': self.low, 'high': self.high}

    def _load_params(self, params):
        self.pi = validate_probabilities(np.asarray(params['pi']), 'checkpoint pi')
        self.low, self.high = params.get('low'), params.get('high')


def _check_positive(value, name, integer=False, zero_ok=False):
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f'{name} must be a number, got {value!r}') from None
    if not np.isfinite(v) or v < 0 or (v == 0 and not zero_ok) or (integer and v != int(v)):
        what = 'integer' if integer else 'number'
        raise ValueError(f'{name} must be a {"non-negative" if zero_ok else "positive"} finite {what}, got {value!r}')
    return int(v) if integer else v


def _episode_arrays(results: est.EpisodeResults, who: str):
    """(selections, rewards, sampled, available) of told episodes; rewards default to the return
    on the first tick (then the credit of every tick is the whole return)."""
    if results.selections is None:
        raise ValueError(f'{who}.tell needs the selected controllers of every episode (selections)')
    sel = np.asarray(results.selections, dtype=np.int64)
    if sel.ndim != 2:
        raise ValueError(f'{who}.tell: selections must have shape (episodes, ticks), got {sel.shape}')
    if results.rewards is not None:
        rew = np.asarray(results.rewards, dtype=np.float64)
        if rew.shape != sel.shape:
            raise ValueError(f'{who}.tell: rewards have shape {rew.shape}, selections {sel.shape}')
        if not np.all(np.isfinite(rew)):
            raise ValueError(f'{who}.tell: rewards must be finite')
    else:
        rew = np.zeros(sel.shape)
        rew[:, 0] = results.returns
    sampled = None if results.sampled is None else np.asarray(results.sampled, dtype=bool)
    avail = None if results.available is None else np.asarray(results.available, dtype=bool)
    return sel, rew, sampled, avail


class NaturalPG(_PlannedLearner):
    """Natural policy gradient of the softmax mixture, per-tick credit, learned baseline, gated steps.

    Each update plays ``episodes`` episodes at theta and moves theta along the natural gradient
    F^+ g, where

    * g = sum_t (e_{m_t} - pi_t) (G_t - b_t) is the score-function gradient with reward-to-go
      G_t (Williams 1992), pi_t the (masked) distribution of the draw at t;
    * F = sum_t (diag pi_t - pi_t pi_t^T) is the Fisher information of the per-tick draws, known
      exactly from the probabilities (T (diag pi - pi pi^T) for i.i.d. draws; Kakade 2001,
      Amari 1998), pseudo-inverted with damping because it is singular along the all-ones
      direction (:func:`improper_mixer.estimators.natural_gradient`). F^+ g is the mean per-tick
      advantage of each controller: unlike the plain gradient pi_m (A_m - mean) it does not vanish
      near a corner of the simplex;
    * b_t = features_t . beta is a baseline fitted by least squares on the ``window`` episodes told
      before this iteration (:func:`improper_mixer.estimators.baseline_features`: discount mass
      left, the last reward times it, centred counts of the other ticks' draws), independent of
      this iteration's draws, so g stays unbiased (Greensmith, Bartlett & Baxter 2004).

    Step rule: the direction is expressed in standard errors of its own estimate (divided by the
    running RMS s of the credit G_t - b_t, times sqrt(ticks per update)), so one ``step_size``
    fits a queue cost of 40 and a chain reward of 0.3; it is averaged with ``momentum`` (Polyak
    1964) and the step is gated by the averaged direction's signal fraction
    rho = |mean|^2 / E|d|^2: (1 - b)/(1 + b) for pure noise, 1 for a steady direction, the step
    scaled by (rho - noise)/(1 - noise) clipped to [0, 1]. Far from an optimum the direction is
    steady and the steps are full; at an interior optimum it is noise and the steps shrink, which
    keeps the mixture in place without a decaying schedule (an SNR-adaptive step size in the
    spirit of Kesten 1958's sign-change rule). A step is capped so that the second-order KL
    divergence between the per-tick mixtures before and after it is at most ``max_kl`` (a trust
    region, Schulman et al. 2015). With ``reuse``, the kept episodes also enter g and F,
    weighted by their trajectory likelihood ratios under the current mixture, truncated at
    ``reuse_clip`` and self-normalised (Precup, Sutton & Singh 2000).

    Parameters
    ----------
    n_controllers : int
    gamma : float in (0, 1)
    step_size : float
        eta (> 0), in standard errors of the direction per update.
    episodes : int
        Episodes per update (1: an update after every episode, as the mixer node tells them).
    window : int
        Earlier episodes kept for the baseline (and for reuse); 0: b_t = 0.
    max_kl : float or None
        Trust region on KL(pi_old || pi_new) per update; None: no cap.
    momentum : float in [0, 1)
        b, the averaging of the direction and of its squared norm; 0: no averaging and no gate.
    reuse : bool
        Also use the kept episodes in the gradient, importance-weighted.
    reuse_clip : float
        Truncation of the importance weights of reused episodes.
    scale_decay : float in (0, 1]
        Weight of the newest update in the running RMS s.
    damping : float
        Relative damping of F on the complement of the all-ones direction.
    gate : {'signal', 'james-stein'}
        How the averaged direction opens the step: its signal fraction (default) or positive-part
        James-Stein shrinkage with threshold ``gate_width`` (opens faster on a strong signal,
        holds an interior optimum less tightly).
    gate_width : float
        The James-Stein threshold, in noise variances of the average.
    gate_power : float
        The gate is raised to this power (0: no gate).
    follow_mean : bool
        Step along the averaged direction (True) or the current one, gated (False).
    per_tick_se : bool
        Express the direction in standard errors (True) or in credit RMS units per tick (False).
    self_normalised : bool
        Use each controller's mean credit (:func:`improper_mixer.estimators.controller_advantages`,
        consistent, bounded) instead of the unbiased F^+ g.
    prior : float
        Pseudo-draws of the self-normalised estimate.
    theta0, seed, trial : as :class:`SoftmaxPG`.
    """

    def __init__(self, n_controllers, gamma=0.9, step_size=0.05, episodes=1, window=20, max_kl=0.2,
                 momentum=0.9, reuse=False, reuse_clip=2.0, scale_decay=0.05, damping=1e-3, gate_power=1.0,
                 gate='signal', gate_width=4.0, follow_mean=True, per_tick_se=True, self_normalised=False, prior=1.0, theta0=1.0, seed=0, trial=0):
        super().__init__(n_controllers, seed, trial)
        _check_gamma(gamma)
        self.gamma = float(gamma)
        self.step_size = _check_positive(step_size, 'step_size')
        self.episodes = _check_positive(episodes, 'episodes', integer=True)
        self.window = _check_positive(window, 'window', integer=True, zero_ok=True)
        self.max_kl = None if max_kl is None else _check_positive(max_kl, 'max_kl')
        self.reuse = bool(reuse)
        self.reuse_clip = _check_positive(reuse_clip, 'reuse_clip')
        self.scale_decay = _check_positive(scale_decay, 'scale_decay')
        if self.scale_decay > 1:
            raise ValueError(f'scale_decay must lie in (0, 1], got {scale_decay}')
        self.damping = _check_positive(damping, 'damping', zero_ok=True)
        theta = np.broadcast_to(np.asarray(theta0, dtype=np.float64), (self.n_controllers,)).copy()
        self.theta = validate_theta(theta, 'theta0')
        self.momentum = float(momentum)
        if not (0.0 <= self.momentum < 1.0):
            raise ValueError(f'momentum must lie in [0, 1), got {momentum}')
        self.gate_power = _check_positive(gate_power, 'gate_power', zero_ok=True)
        if gate not in ('signal', 'james-stein'):
            raise ValueError(f"gate must be 'signal' or 'james-stein', got {gate!r}")
        self.gate = gate
        self.gate_width = _check_positive(gate_width, 'gate_width', zero_ok=True)
        self.per_tick_se = bool(per_tick_se)
        self.follow_mean = bool(follow_mean)
        self.self_normalised = bool(self_normalised)
        self.prior = _check_positive(prior, 'prior', zero_ok=True)
        self.mean = None        # running mean of the normalised direction (momentum)
        self.second = None      # running mean of its squared norm
        self.scale2 = None      # running mean square of the credit
        self.buffer = []        # earlier episodes: dicts of lists (JSON-serialisable)

    @property
    def probabilities(self) -> np.ndarray:
        return softmax(self.theta)

    def _make_plan(self):
        n = self.episodes
        keys = self.next_key + np.arange(n, dtype=np.int64)
        self.next_key += n
        probs = softmax(self.theta)
        return PlanBatch(np.repeat(self.theta[None], n, axis=0), np.repeat(probs[None], n, axis=0), keys)

    # -- the estimate ---------------------------------------------------------------------------
    def _stack_buffer(self, horizon):
        """The kept raw episodes (``reuse``) as arrays padded to ``horizon`` ticks, or None."""
        raw = [ep for ep in self.buffer if 'selections' in ep]
        if not raw:
            return None
        n, m = len(raw), self.n_controllers
        sel = np.full((n, horizon), -1, dtype=np.int64)
        rew = np.zeros((n, horizon))
        smp = np.zeros((n, horizon), dtype=bool)
        avail = np.ones((n, horizon, m), dtype=bool)
        probs = np.empty((n, m))
        for j, ep in enumerate(raw):
            k = min(horizon, len(ep['selections']))
            sel[j, :k] = ep['selections'][:k]
            rew[j, :k] = ep['rewards'][:k]
            smp[j, :k] = ep['sampled'][:k]
            if ep.get('available') is not None:
                avail[j, :k] = np.asarray(ep['available'], dtype=bool)[:k]
            probs[j] = ep['probabilities']
        return sel, rew, smp, avail, probs

    def _baseline_coefficients(self, n_features):
        """beta of the least-squares baseline over the kept episodes (their summed X'X and X'y)."""
        if not self.buffer or not self.window:
            return np.zeros(n_features)
        if sum(ep['ticks'] for ep in self.buffer) < 2:
            return np.zeros(n_features)
        xtx = np.stack([ep['xtx'] for ep in self.buffer]).sum(axis=0)
        xty = np.stack([ep['xty'] for ep in self.buffer]).sum(axis=0)
        return est.solve_baseline(xtx, xty)

    def estimate(self, results: est.EpisodeResults):
        """(natural direction, plain gradient g, credit mean square, per-episode X'X, X'y) from this
        iteration's episodes."""
        sel, rew, sampled, avail = _episode_arrays(results, type(self).__name__)
        horizon = sel.shape[1]
        p = softmax(self.theta)
        played = sel >= 0
        fresh = played if sampled is None else sampled & played
        q = np.broadcast_to(est.tick_probabilities(p, avail), sel.shape + (self.n_controllers,))
        togo = est.reward_to_go(rew, self.gamma)
        feats = est.baseline_features(sel, rew, fresh, q, self.gamma)
        beta = self._baseline_coefficients(feats.shape[-1])
        credit = togo - feats @ beta
        c_sel, c_fresh, c_q, c_credit, weights = sel, fresh, q, credit, None
        old = self._stack_buffer(horizon) if self.reuse else None
        if old is not None:
            osel, orew, osmp, oav, oprobs = old
            oq_beh = est.tick_probabilities(oprobs, oav)
            oq_now = np.broadcast_to(est.tick_probabilities(p, oav), osel.shape + (self.n_controllers,))
            ofresh = osmp & (osel >= 0)
            w_old = est.importance_weights(osel, ofresh, oq_beh, oq_now, clip=self.reuse_clip)
            # a kept episode's credit under the current mixture's centring and baseline
            ofeats = est.baseline_features(osel, orew, ofresh, oq_now, self.gamma)
            ocredit = est.reward_to_go(orew, self.gamma) - ofeats @ beta
            c_sel = np.concatenate([sel, osel])
            c_fresh = np.concatenate([fresh, ofresh])
            c_q = np.concatenate([q, oq_now])
            c_credit = np.concatenate([credit, ocredit])
            weights = np.concatenate([np.ones(len(sel)), w_old])
        direction, g, _ = est.natural_gradient(c_sel, c_fresh, c_q, c_credit, weights, self.damping)
        if self.self_normalised:
            direction = est.controller_advantages(sel, fresh, q, credit, p, self.prior)
        with np.errstate(over='ignore', invalid='ignore'):
            ms = float(np.sum(np.where(played, credit, 0.0) ** 2) / max(1, played.sum()))
        x = np.where(played[..., None], feats, 0.0)
        y = np.where(played, togo, 0.0)
        stats = (np.einsum('ntf,ntg->nfg', x, x), np.einsum('ntf,nt->nf', x, y), played.sum(axis=1))
        return direction, g, ms, stats

    def _update(self):
        results = self._told_results()
        direction, g, ms, stats = self.estimate(results)
        if not (np.all(np.isfinite(direction)) and np.isfinite(ms)):
            raise DivergenceError(f'natural gradient estimate is not finite: {direction}; update refused, theta kept')
        scale2 = ms if self.scale2 is None else (1 - self.scale_decay) * self.scale2 + self.scale_decay * ms
        scale = np.sqrt(scale2) if scale2 > 0 else 1.0
        with np.errstate(over='ignore', invalid='ignore'):
            unit = direction / scale
            if self.per_tick_se:
                # in standard errors of this update's estimate: the credit's RMS over sqrt(ticks)
                unit = unit * np.sqrt(max(1.0, float(stats[2].sum())))
            mean, second, gate = unit, float(unit @ unit), 1.0
            if self.momentum:
                b = self.momentum
                mean = unit if self.mean is None else b * self.mean + (1 - b) * unit
                second = float(unit @ unit) if self.second is None else b * self.second + (1 - b) * float(unit @ unit)
                noise = (1 - b) / (1 + b)  # |mean|^2 / E|d|^2 of an exponential average of pure noise
                size = float(mean @ mean)
                if self.gate == 'signal':
                    # signal fraction rho = |mean|^2 / E|d|^2: `noise` for pure noise, 1 for a
                    # steady direction; the step opens linearly between the two
                    rho = size / second if second > 0 else 0.0
                    gate = float(np.clip((rho - noise) / (1 - noise), 0.0, 1.0))
                else:
                    # positive-part James-Stein shrinkage: the step opens when |mean|^2 stands
                    # ``gate_width`` times above the average's own noise variance
                    spread = max(second - size, 0.0) * noise
                    gate = float(np.clip(1.0 - self.gate_width * spread / size, 0.0, 1.0)) if size > 0 else 0.0
                gate = gate ** self.gate_power
                if self.iteration + 1 < round(1.0 / (1.0 - b)):
                    gate = 0.0  # the averages need about 1 / (1 - b) updates to mean anything
            if self.window and not self.buffer:
                gate = 0.0  # no baseline yet: the first episodes only fit it
            step = self.step_size * gate * (mean if self.follow_mean else unit)
            p = softmax(self.theta)
            if self.max_kl is not None:
                # second-order KL of the per-tick mixture: 0.5 d^T (diag pi - pi pi^T) d
                kl = 0.5 * float(step @ (p * step) - (p @ step) ** 2)
                if kl > self.max_kl:
                    step = step * np.sqrt(self.max_kl / kl)
            new_theta = self.theta + step
        if not np.all(np.isfinite(new_theta)):
            raise DivergenceError(f'the update diverged: theta + step {step} is not finite; update refused, theta kept')
        # centred (softmax is invariant to a constant): theta stays bounded however long the run
        new_theta = new_theta - new_theta.mean() + self.theta.mean()
        self.theta = new_theta
        self.scale2 = scale2
        if self.momentum:
            self.mean, self.second = mean, second
        self._remember(results, stats)
        return self._finish_iteration(direction, softmax(new_theta), new_theta, results.returns.mean(), len(results))

    def _remember(self, results, stats):
        if not self.window:
            return
        xtx, xty, ticks = stats
        sel, rew, sampled, avail = _episode_arrays(results, type(self).__name__) if self.reuse else (None,) * 4
        p = self._plan.probabilities
        for j in range(len(xtx)):
            ep = {'xtx': xtx[j], 'xty': xty[j], 'ticks': int(ticks[j])}
            if self.reuse:
                played = sel[j] >= 0
                fresh = played if sampled is None else sampled[j] & played
                k = max(1, int(played.sum()))  # the played ticks are a prefix of the episode
                ep.update(selections=sel[j, :k].tolist(), rewards=rew[j, :k].tolist(), sampled=fresh[:k].tolist(),
                          available=None if avail is None else avail[j, :k].tolist(), probabilities=p[j].tolist())
            self.buffer.append(ep)
        del self.buffer[:-self.window]

    def _params_state(self):
        buffer = [{k: (v.tolist() if isinstance(v, np.ndarray) else copy.deepcopy(v)) for k, v in ep.items()}
                  for ep in self.buffer]
        return {'theta': self.theta.tolist(), 'scale2': self.scale2, 'buffer': buffer,
                'mean': None if self.mean is None else self.mean.tolist(), 'second': self.second}

    def _load_params(self, params):
        self.theta = validate_theta(np.asarray(params['theta']), 'checkpoint theta')
        self.scale2 = None if params.get('scale2') is None else float(params['scale2'])
        self.mean = None if params.get('mean') is None else np.asarray(params['mean'], dtype=np.float64)
        self.second = None if params.get('second') is None else float(params['second'])
        buffer = []
        for ep in params.get('buffer', []):
            ep = copy.deepcopy(dict(ep))
            ep['xtx'] = np.asarray(ep['xtx'], dtype=np.float64)
            ep['xty'] = np.asarray(ep['xty'], dtype=np.float64)
            buffer.append(ep)
        self.buffer = buffer


class ResponseSurface(_PlannedLearner):
    """The mixture as an experiment with mixtures: a fitted quadratic response surface, one episode per update.

    The value of a mixture, V(p), is what the episodes measure directly: the controller of every
    tick is drawn i.i.d. from p, so an episode's return is an unbiased sample of V(p). Across the
    simplex V changes far more than within the noise of one return (queues-equal: V(0) = -40,
    V(0.5) = -25, returns spread by ~8), so comparing whole episodes at well-separated mixtures
    locates the optimum in far fewer ticks than estimating a local gradient from the per-tick
    credit. The learner treats it as response-surface methodology (Box & Wilson 1951) for
    mixtures (Scheffé 1958):

    * design: Scheffé's {M, 2} simplex lattice (the M controllers alone, then every 50/50 pair;
      :func:`~improper_mixer.estimators.simplex_lattice`), first the vertices; then passes of the
      same lattice shrunk around the current recommendation c, c + ``radius`` (L - c), which
      refine the model where it is used; the whole lattice again at passes 1, 2, 4, 8, ... (its
      share of the episodes falls like log n / n, so the bad controllers are played alone less
      and less often);
    * model: the canonical quadratic V(p) = sum b_m p_m + sum_{m<k} b_mk p_m p_k over the last
      ``memory`` episodes, by feasible generalised least squares (per-episode variance modelled by
      the same terms; :func:`~improper_mixer.estimators.fit_response_surface`), refitted when a
      lattice pass ends;
    * recommendation (``probabilities``): the maximiser of the fitted surface over the simplex
      (:func:`~improper_mixer.estimators.maximise_on_simplex`, exact by enumerating faces), unless
      it is not significantly better than the best single controller: the learner leaves the
      vertex with the highest lower confidence bound only if the model's predicted gain exceeds
      ``confidence`` standard errors of that difference (a one-sided z-test on the fitted
      coefficients' covariance). A quadratic is a biased model near a corner optimum (it bends
      where the true V flattens); the test keeps such optima at their corner, while interior
      optima (gains of many standard errors) pass it at once. Before the first lattice pass is
      complete the recommendation is softmax(theta0), then, once every controller was played
      alone, the best of them.

    The plans are deterministic (no random numbers besides the selection stream's), so a
    checkpoint replays the same design; ``theta`` is log p of the recommendation (floored at
    1e-12, finite). Nothing here needs the per-tick records: only each episode's return, the
    mixture it was planned with and, if the mixer masked controllers, the mixture the ticks
    really drew from (the average of the masked per-tick distributions).

    Parameters
    ----------
    n_controllers : int
    gamma : float in (0, 1)
        Only recorded (the returns arrive discounted).
    radius : float in (0, 1]
        Size of the local lattice around the recommendation (1: the whole simplex again).
    confidence : float >= 0
        z of the test that moves the recommendation off the best single controller.
    memory : int
        Episodes the model is fitted on (the newest; bounds the state and lets it follow a slowly
        changing plant).
    theta0, seed, trial : as :class:`SoftmaxPG`.
    """

    def __init__(self, n_controllers, gamma=0.9, radius=0.5, confidence=2.0, memory=3000, theta0=1.0,
                 seed=0, trial=0):
        super().__init__(n_controllers, seed, trial)
        _check_gamma(gamma)
        self.gamma = float(gamma)
        self.radius = _check_positive(radius, 'radius')
        if self.radius > 1:
            raise ValueError(f'radius must lie in (0, 1], got {radius}')
        self.confidence = _check_positive(confidence, 'confidence', zero_ok=True)
        self.memory = _check_positive(memory, 'memory', integer=True)
        self.lattice = est.simplex_lattice(self.n_controllers)
        if self.memory < len(self.lattice):
            raise ValueError(f'memory must hold at least one lattice pass ({len(self.lattice)} episodes), '
                             f'got {memory}')
        theta = np.broadcast_to(np.asarray(theta0, dtype=np.float64), (self.n_controllers,)).copy()
        self.recommendation = softmax(validate_theta(theta, 'theta0'))
        self.mixtures = np.zeros((0, self.n_controllers))  # played mixture of each kept episode
        self.returns = np.zeros(0)
        self.passes = 0     # lattice passes completed
        self.position = 0   # episodes played of the current pass

    @property
    def probabilities(self) -> np.ndarray:
        return self.recommendation.copy()

    @property
    def theta(self) -> np.ndarray:
        return np.log(np.maximum(self.recommendation, 1e-12))

    def _pass_is_global(self, index):
        # pass 0 and the passes 1, 2, 4, 8, ... play the whole lattice before the local one
        return index == 0 or (index & (index - 1)) == 0

    def _current_pass(self):
        """The mixtures of the pass in progress: (the whole lattice and) the local one."""
        g = self.lattice
        if self.passes == 0:
            return g
        local = self.recommendation + self.radius * (g - self.recommendation)
        return np.concatenate([g, local]) if self._pass_is_global(self.passes) else local

    def _make_plan(self):
        p = self._current_pass()[self.position]
        key = self.next_key
        self.next_key += 1
        return PlanBatch(np.log(np.maximum(p, 1e-12))[None], p[None].copy(), np.array([key], dtype=np.int64))

    def _played_mixture(self, results):
        p = self._plan.probabilities[0]
        if results.available is None:
            return p
        sel = results.selections
        played = np.ones(results.available.shape[1], dtype=bool) if sel is None else np.asarray(sel)[0] >= 0
        fresh = played if results.sampled is None else np.asarray(results.sampled, dtype=bool)[0] & played
        q = est.tick_probabilities(p, results.available[0])
        fresh = fresh & (q.sum(axis=-1) > 0)  # a tick with nothing drawable available draws nothing
        return q[fresh].mean(axis=0) if fresh.any() else p

    def _update(self):
        results = self._told_results()
        ret = float(results.returns[0])
        # everything is computed before anything changes: a refused fit leaves the learner as it was
        mixtures = np.concatenate([self.mixtures, self._played_mixture(results)[None]])[-self.memory:]
        returns = np.append(self.returns, ret)[-self.memory:]
        position = self.position + 1
        size = len(self._current_pass())
        m = self.n_controllers
        recommendation = self.recommendation
        if self.passes == 0 and position == m:
            # every controller played alone once: the best of them (the linear model's maximiser)
            recommendation = np.eye(m)[int(np.argmax(returns[-m:]))]
        block_end = position == size or (position == len(self.lattice) and self.passes > 0
                                         and self._pass_is_global(self.passes))
        if block_end:
            recommendation = self._recommend(mixtures, returns)
        self.mixtures, self.returns, self.recommendation = mixtures, returns, recommendation
        self.passes, self.position = (self.passes + 1, 0) if position == size else (self.passes, position)
        step = np.asarray(self.recommendation) - np.asarray(self._plan.probabilities[0])
        return self._finish_iteration(step, self.recommendation, self.theta, ret, 1)

    def _recommend(self, mixtures, returns):
        """The maximiser of the surface fitted to these episodes, or the best single controller if
        it is not significantly better (see the class notes)."""
        m = self.n_controllers
        with np.errstate(over='ignore', invalid='ignore'):
            try:
                coef, cov = est.fit_response_surface(mixtures, returns)
            except np.linalg.LinAlgError:
                coef = cov = np.array([np.nan])
        if not (np.all(np.isfinite(coef)) and np.all(np.isfinite(cov))):
            raise DivergenceError('the response surface fit is not finite; update refused, mixture kept')
        best = est.maximise_on_simplex(*est.quadratic_form(coef, m))
        x_vertices = est.scheffe_features(np.eye(m))
        pred = x_vertices @ coef
        se = np.sqrt(np.maximum(np.einsum('if,fg,ig->i', x_vertices, cov, x_vertices), 0.0))
        v = int(np.argmax(pred - self.confidence * se))
        diff = est.scheffe_features(best) - x_vertices[v]
        gain = float(diff @ coef)
        sd = float(np.sqrt(max(diff @ cov @ diff, 0.0)))
        return best if gain > self.confidence * sd else np.eye(m)[v]

    def _params_state(self):
        return {'recommendation': self.recommendation.tolist(), 'mixtures': self.mixtures.tolist(),
                'returns': self.returns.tolist(), 'passes': self.passes, 'position': self.position}

    def _load_params(self, params):
        self.recommendation = validate_probabilities(np.asarray(params['recommendation'], dtype=np.float64),
                                                     'checkpoint recommendation')
        mixtures = np.asarray(params['mixtures'], dtype=np.float64).reshape(-1, self.n_controllers)
        returns = np.asarray(params['returns'], dtype=np.float64).reshape(-1)
        if len(mixtures) != len(returns) or not (np.all(np.isfinite(mixtures)) and np.all(np.isfinite(returns))):
            raise ValueError('checkpoint mixtures and returns do not match or are not finite')
        self.mixtures, self.returns = mixtures, returns
        self.passes, self.position = int(params['passes']), int(params['position'])


class _ArmBandit(_PlannedLearner):
    """Bandits over the controllers as arms: one controller plays a whole episode.

    The plan of an episode is one-hot (the mixer and the offline runner play it unchanged: every
    tick draws the planned controller), its return is the arm's reward. Returns are mapped to [0, 1]
    by the range of the returns seen so far (the bandit algorithms assume bounded rewards; the
    range is learnt because a plant's return scale is not known in advance).
    """

    def __init__(self, n_controllers, seed=0, trial=0):
        super().__init__(n_controllers, seed, trial)
        self.counts = np.zeros(self.n_controllers)
        self.sums = np.zeros(self.n_controllers)  # of the raw returns
        self.low = None
        self.high = None

    def _choose(self) -> int:  # pragma: no cover - abstract
        raise NotImplementedError

    def _make_plan(self):
        arm = self._choose()
        key = self.next_key
        self.next_key += 1
        onehot = np.zeros(self.n_controllers)
        onehot[arm] = 1.0
        return PlanBatch(self.theta[None].copy(), onehot[None], np.array([key], dtype=np.int64))

    def _scaled(self, value):
        lo, hi = self.low, self.high
        return 0.5 if hi is None or hi <= lo else (value - lo) / (hi - lo)

    def _update(self):
        results = self._told_results()
        ret = float(results.returns[0])
        self.low = ret if self.low is None else min(self.low, ret)
        self.high = ret if self.high is None else max(self.high, ret)
        arm = int(np.argmax(self._plan.probabilities[0]))
        self._learn(arm, ret)
        self.counts[arm] += 1
        self.sums[arm] += ret
        step = np.zeros(self.n_controllers)
        step[arm] = ret
        return self._finish_iteration(step, self.probabilities, self.theta, ret, 1)

    def _learn(self, arm, ret):
        pass

    def _bandit_state(self):
        return {'counts': self.counts.tolist(), 'sums': self.sums.tolist(), 'low': self.low, 'high': self.high}

    def _load_bandit_state(self, params):
        self.counts = np.asarray(params['counts'], dtype=np.float64)
        self.sums = np.asarray(params['sums'], dtype=np.float64)
        self.low, self.high = params['low'], params['high']


class Exp3(_ArmBandit):
    """Exp3 over the controllers as arms, one arm per episode (Auer, Cesa-Bianchi, Freund & Schapire 2002).

    Plays arm m with probability p_m = (1 - gamma_x) w_m / sum w + gamma_x / M and updates
    w_m <- w_m exp(gamma_x x_hat / M) with the importance-weighted reward x_hat = x / p_m of the
    played arm (x: the return mapped to [0, 1]). ``probabilities`` is p, the arm distribution.

    Parameters
    ----------
    exploration : float in (0, 1]
        gamma_x, the uniform exploration mixed into p.
    """

    def __init__(self, n_controllers, exploration=0.1, seed=0, trial=0):
        super().__init__(n_controllers, seed, trial)
        if not (0.0 < float(exploration) <= 1.0):
            raise ValueError(f'exploration must lie in (0, 1], got {exploration}')
        self.exploration = float(exploration)
        self.log_weights = np.zeros(self.n_controllers)

    @property
    def theta(self):
        return self.log_weights.copy()

    @property
    def probabilities(self):
        w = softmax(self.log_weights)
        return (1 - self.exploration) * w + self.exploration / self.n_controllers

    def _choose(self):
        return int(self.rng.choice(self.n_controllers, p=self.probabilities))

    def _learn(self, arm, ret):
        p = self.probabilities[arm]
        x = self._scaled(ret)
        self.log_weights[arm] += self.exploration * x / (p * self.n_controllers)
        self.log_weights -= self.log_weights.max()

    def _params_state(self):
        return {'log_weights': self.log_weights.tolist(), **self._bandit_state()}

    def _load_params(self, params):
        self.log_weights = validate_theta(np.asarray(params['log_weights']), 'checkpoint log_weights')
        self._load_bandit_state(params)


class UCB1(_ArmBandit):
    """UCB1 over the controllers as arms, one arm per episode (Auer, Cesa-Bianchi & Fischer 2002).

    Plays every arm once, then argmax_m xbar_m + c sqrt(2 ln n / n_m), with xbar the mean return
    of arm m mapped to [0, 1] by the range of the returns seen. ``probabilities`` is the one-hot of
    the arm with the highest mean (what it would recommend now); ``theta`` the mean returns.

    Parameters
    ----------
    exploration : float
        c, the width of the confidence bonus (1: UCB1 as published).
    """

    def __init__(self, n_controllers, exploration=1.0, seed=0, trial=0):
        super().__init__(n_controllers, seed, trial)
        self.exploration = _check_positive(exploration, 'exploration', zero_ok=True)

    @property
    def theta(self):
        return np.divide(self.sums, self.counts, out=np.zeros(self.n_controllers), where=self.counts > 0)

    @property
    def probabilities(self):
        out = np.zeros(self.n_controllers)
        if self.counts.min() == 0:
            out[:] = 1.0 / self.n_controllers
            return out
        out[int(np.argmax(self.theta))] = 1.0
        return out

    def _choose(self):
        if self.counts.min() == 0:
            return int(np.argmin(self.counts))
        means = np.array([self._scaled(x) for x in self.theta])
        n = self.counts.sum()
        return int(np.argmax(means + self.exploration * np.sqrt(2.0 * np.log(n) / self.counts)))

    def _params_state(self):
        return self._bandit_state()

    def _load_params(self, params):
        self._load_bandit_state(params)


def _runs_of_same_settings(learners, eligible):
    """Consecutive runs [i, j) of eligible learners that share their settings (see SoftmaxPG)."""
    runs, start, key = [], None, None
    for i, lr in enumerate(list(learners) + [None]):
        k = lr._same_settings() if lr is not None and isinstance(lr, SoftmaxPG) and eligible(lr) else None
        if start is not None and (k is None or k != key):
            runs.append((start, i))
            start = None
        if k is not None and start is None:
            start, key = i, k
    return runs


def ask_together(learners) -> list[PlanBatch]:
    """``ask_batch()`` of every learner (one per trial, the offline runner's batch).

    Softmax learners with the same settings that start a new iteration are planned in one pass
    (:meth:`SoftmaxPG._plans_together`): the plans each would draw alone, without paying numpy's
    per-call overhead once per trial.
    """
    learners = list(learners)
    for i, j in _runs_of_same_settings(learners, lambda lr: lr._plan is None):
        group = learners[i:j]
        for lr in group:
            lr._mark_plan_start()
        for lr, plan in zip(group, SoftmaxPG._plans_together(group)):
            lr._install_plan(plan)
    return [lr.ask_batch() for lr in learners]


def tell_together(learners, bounds, returns, selections=None, rewards=None, sampled=None) -> list:
    """``tell(...)`` every learner its rows ``bounds[t]:bounds[t+1]`` of the batch arrays.

    Consecutive softmax learners with the same settings whose iteration is complete are updated in
    one pass (:meth:`SoftmaxPG._update_together`), with the floats each would get alone; the others
    are told one by one. Returns each learner's update record (or None).
    """
    learners = list(learners)
    records = [None] * len(learners)
    sizes = np.diff(np.asarray(bounds))
    eligible = {id(lr) for lr, n in zip(learners, sizes) if lr._ready_to_update(int(n))}
    done = set()
    for i, j in _runs_of_same_settings(learners, lambda lr: id(lr) in eligible):
        rows = slice(int(bounds[i]), int(bounds[j]))
        if learners[i].estimator.uses_trajectories:
            whole = est.EpisodeResults(returns[rows], *(None if a is None else a[rows]
                                                         for a in (selections, rewards, sampled)))
        else:  # only the returns: no contiguous copies of per-tick records it would not read
            whole = est.EpisodeResults(returns[rows])
        records[i:j] = SoftmaxPG._update_together(learners[i:j], whole.stacked(j - i))
        done.update(range(i, j))
    for t, lr in enumerate(learners):
        if t in done:
            continue
        rows = slice(int(bounds[t]), int(bounds[t + 1]))
        if rows.start == rows.stop:
            records[t] = lr.tell([])
        else:
            records[t] = lr.tell(returns[rows], *(None if a is None else a[rows]
                                                  for a in (selections, rewards, sampled)))
    return records


def make_learner(n_controllers: int, estimator: str = 'score', *, gamma: float = 0.9,
                 learning_rate: float | None = None, seed: int = 0, trial: int = 0,
                 runs: int = 10, rollouts: int = 10, alpha: float | None = None,
                 rescale: float | None = None, episodes: int = 10, theta0=1.0,
                 common_random_numbers: bool = True, gradient_fn=None,
                 step_size: float | None = None, natural_episodes: int | None = None,
                 window: int | None = None, max_kl: float | None = None, reuse: bool | None = None,
                 momentum: float | None = None, exploration: float | None = None,
                 surface_radius: float | None = None, surface_confidence: float | None = None,
                 surface_memory: int | None = None, **natural_options):
    """Build a learner from the names used in config files and on the command line.

    ``estimator`` is one of :data:`improper_mixer.estimators.ESTIMATORS`: ``exact`` (needs
    ``gradient_fn``), ``paper`` (GradEst, Algorithm 4), ``two-sided`` (antithetic GradEst with
    common random numbers) or ``score`` give a :class:`SoftmaxPG`; ``natural`` a :class:`NaturalPG`
    (``step_size``, ``natural_episodes``, ``window``, ``max_kl``, ``momentum``, ``reuse``, and any
    other :class:`NaturalPG` keyword; ``learning_rate`` is not used); ``response-surface`` a
    :class:`ResponseSurface` (``surface_radius``, ``surface_confidence``, ``surface_memory``; the
    default estimator); ``exp3``, ``ucb1`` a bandit over the controllers as arms (``exploration``);
    ``projection-free`` Algorithm 2 (:class:`ProjectionFreePG`, rate ``alpha``, default 0.1) with one
    arm per episode and returns mapped to [0, 1]. None means the default of :class:`LearnerSettings`.
    """
    d = LearnerSettings
    if estimator == 'response-surface':
        return ResponseSurface(n_controllers, gamma=gamma,
                               radius=d.surface_radius if surface_radius is None else surface_radius,
                               confidence=d.surface_confidence if surface_confidence is None else surface_confidence,
                               memory=d.surface_memory if surface_memory is None else surface_memory,
                               theta0=theta0, seed=seed, trial=trial)
    if estimator == 'natural':
        return NaturalPG(n_controllers, gamma=gamma,
                         step_size=d.step_size if step_size is None else step_size,
                         episodes=d.natural_episodes if natural_episodes is None else natural_episodes,
                         window=d.window if window is None else window,
                         max_kl=d.max_kl if max_kl is None else (max_kl or None),
                         reuse=d.reuse if reuse is None else reuse,
                         momentum=d.momentum if momentum is None else momentum, theta0=theta0, seed=seed,
                         trial=trial, **natural_options)
    if estimator == 'exp3':
        return Exp3(n_controllers, exploration=0.1 if exploration is None else exploration, seed=seed, trial=trial)
    if estimator == 'ucb1':
        return UCB1(n_controllers, exploration=1.0 if exploration is None else exploration, seed=seed, trial=trial)
    if estimator == 'projection-free':
        return ProjectionFreePG(n_controllers, alpha=0.1 if alpha is None else alpha, seed=seed, trial=trial,
                                arm_per_episode=True, scale_returns=True)
    if estimator == 'exact':
        if gradient_fn is None:
            raise ValueError("estimator 'exact' needs a gradient oracle (only finite MDPs have one)")
        e = est.ExactGradient(gradient_fn)
    elif estimator in ('paper', 'two-sided'):
        e = est.GradEst(runs=runs, rollouts=rollouts, alpha=alpha, rescale=rescale,
                        two_sided=(estimator == 'two-sided'),
                        common_random_numbers=common_random_numbers and estimator == 'two-sided')
    elif estimator == 'score':
        e = est.ScoreFunction(episodes=episodes)
    else:
        raise ValueError(f"estimator must be one of {list(est.ESTIMATORS)}, got {estimator!r}")
    return SoftmaxPG(n_controllers, e, learning_rate=learning_rate, gamma=gamma, theta0=theta0,
                     seed=seed, trial=trial)


@dataclass(frozen=True)
class LearnerSettings:
    """What a learner is built from: the one place its settings and their defaults are written.

    The mixer node's parameters, the scenario files and the experiment CLI all end here (see
    :mod:`improper_mixer.config` for the mapping from ROS parameters, where ``0`` stands for
    "not set"). ``None`` means the documented default of the method.

    Attributes
    ----------
    estimator : str
        One of :data:`improper_mixer.estimators.ESTIMATORS`.
    learning_rate : float or None
        Step size eta; None: Theorem 5.1's (1-gamma)^2/(7 gamma^2+4 gamma+5). The paper's
        experiments use 1e-4.
    gamma : float
        Discount factor in (0, 1).
    seed : int
        Seed of the learner's stream (and of the run's other streams).
    runs, rollouts : int
        GradEst's #runs perturbations and #rollouts episodes each (Algorithm 4).
    alpha : float or None
        GradEst's perturbation radius; None: the paper's 1/sqrt(#runs).
    rescale : float or None
        g <- rescale * g/||g|| (the cartpole appendix uses 10); None: off.
    episodes : int
        Episodes per update of the score estimator.
    theta0 : float or tuple of float
        Initial weight of every controller (the paper: 1), or one weight per controller.
    step_size : float
        ``natural``: eta, in standard errors of the natural direction per update (the one default
        for every scenario; ``learning_rate`` is not used by ``natural`` nor the bandits).
    natural_episodes : int
        ``natural``: episodes per update (1: after every episode).
    window : int
        ``natural``: earlier episodes the baseline is fitted on (0: no baseline).
    max_kl : float or None
        ``natural``: trust region, KL(pi_old || pi_new) per update at most this; None: off.
    momentum : float
        ``natural``: averaging of the direction that gates the step (0: plain natural gradient).
    reuse : bool
        ``natural``: importance-weighted reuse of the kept episodes in the gradient.
    exploration : float or None
        ``exp3``: the uniform exploration gamma (default 0.1); ``ucb1``: the bonus width c
        (default 1). ``projection-free`` uses ``alpha`` (default 0.1) as Algorithm 2's rate.
    surface_radius, surface_confidence, surface_memory
        ``response-surface`` (the default estimator, :class:`ResponseSurface`): size of the local
        lattice around the recommendation, z of the test that leaves the best single controller,
        episodes the surface is fitted on. One setting for every plant.
    """

    estimator: str = 'response-surface'
    learning_rate: float | None = 1e-4
    gamma: float = 0.9
    seed: int = 0
    runs: int = 10
    rollouts: int = 10
    alpha: float | None = None
    rescale: float | None = None
    episodes: int = 10
    theta0: float | tuple = 1.0
    step_size: float = 0.05
    natural_episodes: int = 1
    window: int = 20
    max_kl: float | None = 0.2
    momentum: float = 0.9
    reuse: bool = False
    exploration: float | None = None
    surface_radius: float = 0.5
    surface_confidence: float = 2.0
    surface_memory: int = 3000

    def build(self, n_controllers: int, trial: int = 0, gradient_fn=None,
              common_random_numbers: bool = True):
        """The learner these settings describe, for ``n_controllers`` base controllers."""
        return make_learner(n_controllers, self.estimator, gamma=self.gamma, learning_rate=self.learning_rate,
                            seed=self.seed, trial=trial, runs=self.runs, rollouts=self.rollouts,
                            alpha=self.alpha, rescale=self.rescale, episodes=self.episodes,
                            theta0=self.theta0, common_random_numbers=common_random_numbers,
                            gradient_fn=gradient_fn, step_size=self.step_size,
                            natural_episodes=self.natural_episodes, window=self.window,
                            max_kl=self.max_kl, reuse=self.reuse, momentum=self.momentum,
                            exploration=self.exploration, surface_radius=self.surface_radius,
                            surface_confidence=self.surface_confidence, surface_memory=self.surface_memory)
