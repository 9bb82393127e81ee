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
"""
from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from . import estimators as est
from .policy import softmax, validate_probabilities, validate_theta
from .streams import LEARNER, seed_sequence

__all__ = ['RolloutPlan', 'PlanBatch', 'SoftmaxPG', 'LearnerSettings', 'ask_together', 'tell_together', 'ProjectionFreePG', 'theorem_5_1_step_size', 'make_learner']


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
            raise FloatingPointError(f'gradient estimate is not finite: {g[k]}'
                                     + (f' (trial {learners[k].trial})' if len(learners) > 1 else ''))
        rates = np.array([lr.learning_rate for lr in learners])[:, None]
        new_thetas = thetas + rates * g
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

    def __init__(self, n_controllers, alpha=0.1, seed=0, trial=0):
        super().__init__(n_controllers, seed, trial)
        if not (0.0 < alpha < 1.0):
            raise ValueError(f'alpha must lie in (0, 1), got {alpha}')
        self.alpha = float(alpha)
        self.pi = np.full(self.n_controllers, 1.0 / self.n_controllers)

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
        return PlanBatch(self.pi[None].copy(), self.pi[None].copy(), np.array([key], dtype=np.int64))

    def _update(self):
        results = self._told_results()
        if results.selections is None:
            raise ValueError('ProjectionFreePG.tell needs the selected controller (selections)')
        m_t = int(np.asarray(results.selections[0]).ravel()[0])
        reward = float(results.returns[0])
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
        return {'pi': self.pi.tolist()}

    def _load_params(self, params):
        self.pi = validate_probabilities(np.asarray(params['pi']), 'checkpoint pi')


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
                 common_random_numbers: bool = True, gradient_fn=None) -> SoftmaxPG:
    """Build a :class:`SoftmaxPG` from the names used in config files and on the command line.

    ``estimator`` is one of ``exact`` (needs ``gradient_fn``), ``paper`` (GradEst, Algorithm 4),
    ``two-sided`` (antithetic GradEst with common random numbers) or ``score``.
    """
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
    """

    estimator: str = 'paper'
    learning_rate: float | None = 1e-4
    gamma: float = 0.9
    seed: int = 0
    runs: int = 10
    rollouts: int = 10
    alpha: float | None = None
    rescale: float | None = None
    episodes: int = 10
    theta0: float | tuple = 1.0

    def build(self, n_controllers: int, trial: int = 0, gradient_fn=None,
              common_random_numbers: bool = True) -> SoftmaxPG:
        """The learner these settings describe, for ``n_controllers`` base controllers."""
        return make_learner(n_controllers, self.estimator, gamma=self.gamma, learning_rate=self.learning_rate,
                            seed=self.seed, trial=trial, runs=self.runs, rollouts=self.rollouts,
                            alpha=self.alpha, rescale=self.rescale, episodes=self.episodes,
                            theta0=self.theta0, common_random_numbers=common_random_numbers,
                            gradient_fn=gradient_fn)
