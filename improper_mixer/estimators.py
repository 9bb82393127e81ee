"""Gradient estimators for :class:`improper_mixer.learners.SoftmaxPG`.

Each estimator answers two questions for one iteration, for K learners at once (independent
trials with the same settings; the mixer node's single learner is K = 1):

``plan_many(thetas (K, M), rngs) -> (thetas (K, n, M), keys (n,), state)``
    which parameters to roll out, which episodes share random numbers (same key), and what the
    gradient will need of the draws (``state``, leading axis K, or None);
``gradient_many(thetas (K, M), results, gamma, state) -> g (K, M)``
    the estimate of grad_theta V^{pi_theta}(mu) from the finished episodes, given as one
    :class:`EpisodeResults` of stacked arrays with a leading learner axis (K, n, ...).

One implementation serves both: the K axis only broadcasts, and every reduction runs along the
same axis whatever K is, so a learner planned and updated alone gets the same floats as in a
batch of trials. ``plan(theta, rng)`` and ``gradient(theta, results, gamma)`` are the K = 1 forms
(``plan`` keeps its state for the following ``gradient``).

* :class:`ExactGradient`: the oracle of Algorithm 1 (finite MDPs, :mod:`improper_mixer.exact`).
* :class:`GradEst`: Algorithm 4 as written (u uniform on the unit sphere, #runs perturbations,
  #rollouts episodes each, g = (1/#runs) sum_i mr(i) u_i M / alpha, eq. (7)); optionally the
  cartpole appendix's rescaling g <- c g / ||g||; optionally two-sided (antithetic
  theta +- alpha u with common random numbers), whose difference cancels the noise the two
  rollouts share.
* :class:`ScoreFunction`: likelihood-ratio estimator using the controller indices actually
  sampled: grad log P(trajectory) = sum_t (e_{m_t} - pi) because only the controller draws depend
  on theta. With reward-to-go and a leave-one-out baseline it is unbiased for the gradient of the
  truncated return and needs no perturbation at all.

Building blocks of the natural-gradient learner (:class:`improper_mixer.learners.NaturalPG`,
estimator name ``natural``), each usable one episode at a time or on a stacked batch:
:func:`tick_probabilities` (the masked per-tick draw distribution), :func:`reward_to_go`,
:func:`baseline_features` / :func:`fit_baseline` / :func:`solve_baseline` (a least-squares
baseline from what is known before each draw and the other ticks' centred draws),
:func:`natural_gradient` (F^+ g with the exact Fisher information of the per-tick draws),
:func:`controller_advantages` (its self-normalised, bounded counterpart) and
:func:`importance_weights` (trajectory likelihood ratios for reusing earlier episodes).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .policy import softmax

__all__ = ['GradientEstimator', 'ExactGradient', 'GradEst', 'ScoreFunction', 'ESTIMATORS', 'ROLLOUT_ESTIMATORS',
           'SOFTMAX_ESTIMATORS', 'BANDIT_LEARNERS', 'EpisodeResults', 'unit_sphere', 'tick_probabilities',
           'reward_to_go', 'baseline_features', 'fit_baseline', 'solve_baseline', 'controller_advantages', 'natural_gradient', 'importance_weights',
           'scheffe_features', 'simplex_lattice', 'quadratic_form', 'maximise_on_simplex', 'project_to_simplex',
           'fit_response_surface']

# The names of the ``estimator`` setting, in one place. ``exact`` needs a gradient oracle (finite
# MDPs only); every other one learns from rollouts, so a mixer on a plant can run it.
# ``natural`` is the natural policy gradient learner (:class:`improper_mixer.learners.NaturalPG`),
# ``response-surface`` the mixture response-surface learner (:class:`improper_mixer.learners.ResponseSurface`,
# the default), ``exp3``, ``ucb1`` and ``projection-free`` are bandits over the controllers as arms (one
# controller per episode; :class:`~improper_mixer.learners.Exp3`, :class:`~improper_mixer.learners.UCB1`,
# :class:`~improper_mixer.learners.ProjectionFreePG`, Algorithm 2).
SOFTMAX_ESTIMATORS = ('exact', 'paper', 'two-sided', 'score')
BANDIT_LEARNERS = ('exp3', 'ucb1', 'projection-free')
ESTIMATORS = SOFTMAX_ESTIMATORS + ('natural', 'response-surface') + BANDIT_LEARNERS
ROLLOUT_ESTIMATORS = tuple(e for e in ESTIMATORS if e != 'exact')


@dataclass(frozen=True)
class EpisodeResults:
    """Finished episodes of one iteration as stacked arrays (what a learner tells its estimator).

    Arrays, not a record per episode: the offline path tells thousands of episodes per
    iteration, and stacking them once is what keeps the learner at numpy speed.

    Attributes
    ----------
    returns : ndarray, shape (n,)
        Discounted return of each episode.
    selections : ndarray of int, shape (n, T), or None
        Controller applied at each tick, -1 after the episode ended.
    rewards : ndarray, shape (n, T), or None
        Per-tick rewards (0 after the end); None if any episode was told without them.
    sampled : ndarray of bool, shape (n, T), or None
        Ticks where the controller was drawn afresh; None means every played tick
        (``selections >= 0``).
    available : ndarray of bool, shape (n, T, M), or None
        Controllers that could be drawn at each tick; None means all of them.
    """

    returns: np.ndarray
    selections: np.ndarray | None = None
    rewards: np.ndarray | None = None
    sampled: np.ndarray | None = None
    available: np.ndarray | None = None

    def __post_init__(self):
        # Stored C-contiguous: numpy's reductions add in an order that depends on the memory
        # layout (pairwise along a contiguous axis), and the mixer node (which stacks episodes)
        # and the offline runner (views of its tick-major records) must get the same floats.
        for name in ('returns', 'selections', 'rewards', 'sampled', 'available'):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, np.ascontiguousarray(value))

    def __len__(self) -> int:
        return len(self.returns)

    def stacked(self, learners: int = 1) -> 'EpisodeResults':
        """The same episodes with a leading learner axis: (learners, n / learners, ...) views.

        Consecutive blocks of episodes belong to consecutive learners (how the offline runner
        lays out the trials of a batch).
        """
        def split(value):
            return None if value is None else value.reshape((learners, -1) + value.shape[1:])
        return EpisodeResults(split(self.returns), split(self.selections), split(self.rewards),
                              split(self.sampled), split(self.available))

    @classmethod
    def concatenate(cls, parts) -> 'EpisodeResults':
        """One result set from parts told separately (e.g. one episode at a time by the mixer node).

        A field missing from some parts is filled with what its absence means (``sampled``:
        every played tick; ``available``: every controller) or, for ``selections`` and
        ``rewards``, dropped for the whole set.
        """
        parts = list(parts)
        if len(parts) == 1:
            return parts[0]
        if not parts:
            return cls(np.zeros(0))

        def joined(name, fill=None):
            values = [getattr(p, name) for p in parts]
            if all(v is None for v in values):
                return None
            if fill is None and any(v is None for v in values):
                return None
            return np.concatenate([fill(p) if v is None else v for p, v in zip(parts, values)])

        selections = joined('selections')
        sampled = available = None
        if selections is not None:
            sampled = joined('sampled', fill=lambda p: p.selections >= 0)
            m = next((p.available.shape[-1] for p in parts if p.available is not None), 0)
            available = joined('available', fill=lambda p: np.ones(p.selections.shape + (m,), dtype=bool))
        return cls(np.concatenate([p.returns for p in parts]), selections, joined('rewards'), sampled, available)


def unit_sphere(rngs, n: int, dim: int) -> np.ndarray:
    """n directions uniform on the unit sphere S^{dim-1} (normalised Gaussians).

    ``rngs`` is one Generator (result (n, dim)) or a sequence of K of them (result (K, n, dim),
    each learner's directions from its own generator, normalised in one pass).
    """
    if isinstance(rngs, np.random.Generator):
        return unit_sphere([rngs], n, dim)[0]
    u = np.stack([rng.standard_normal((n, dim)) for rng in rngs])
    return u / np.linalg.norm(u, axis=-1, keepdims=True)


def _positive_int(value, name):
    if int(value) != value or value < 1:
        raise ValueError(f'{name} must be a positive integer, got {value}')
    return int(value)


class GradientEstimator:
    """Base class; see the module docstring for the methods."""

    name = 'base'
    #: plan_many lays out each distinct theta as this many consecutive, identical rows (the
    #: learner computes their mixture once and repeats it)
    episodes_per_theta = 1
    #: gradient_many reads the episodes' selections / rewards / sampled / available, not only
    #: their returns (a batch that an estimator without them updates from need not carry them)
    uses_trajectories = True

    def plan_many(self, thetas, rngs):  # pragma: no cover - abstract
        raise NotImplementedError

    def gradient_many(self, thetas, results: EpisodeResults, gamma, state):  # pragma: no cover - abstract
        raise NotImplementedError

    def settings(self) -> tuple:
        """What must be equal for learners to be planned and updated together."""
        return (type(self),)

    def plan(self, theta, rng):
        """One learner's plan: ``(thetas (n, M), keys (n,))``."""
        thetas, keys, state = self.plan_many(np.asarray(theta, dtype=np.float64)[None], [rng])
        self._state = state
        return thetas[0], keys

    def gradient(self, theta, results: EpisodeResults, gamma):
        """One learner's gradient (M,) from its episodes (n, ...), after :meth:`plan`."""
        return self.gradient_many(np.asarray(theta, dtype=np.float64)[None], results.stacked(), gamma,
                                  getattr(self, '_state', None))[0]


class ExactGradient(GradientEstimator):
    """Exact value gradient from an oracle ``gradient_fn(theta) -> (M,)`` (Algorithm 1).

    It plans no rollouts: telling no episodes (``tell([])``) performs the update.
    """

    name = 'exact'
    uses_trajectories = False

    def __init__(self, gradient_fn):
        if not callable(gradient_fn):
            raise ValueError('gradient_fn must be callable: theta -> grad V(theta)')
        self.gradient_fn = gradient_fn

    def settings(self):
        return (type(self), self.gradient_fn)

    def plan_many(self, thetas, rngs):
        return np.zeros((len(thetas), 0, thetas.shape[-1])), np.zeros(0, dtype=np.int64), None

    def gradient_many(self, thetas, results, gamma, state):
        return np.stack([np.asarray(self.gradient_fn(theta), dtype=np.float64) for theta in thetas])


class GradEst(GradientEstimator):
    """Algorithm 4 (GradEst) and its two-sided, common-random-number variant.

    Parameters
    ----------
    runs : int
        #runs, the number of perturbation directions u_i.
    rollouts : int
        #rollouts, episodes per perturbed parameter.
    alpha : float, optional
        Perturbation radius; default 1/sqrt(#runs) as in the paper's appendix.
    rescale : float, optional
        If given, return rescale * g / ||g|| (the cartpole appendix uses 10).
    two_sided : bool
        Roll out theta + alpha u and theta - alpha u and use (mr+ - mr-)/2 instead of mr.
    common_random_numbers : bool
        With two_sided, rollout l of theta + alpha u and of theta - alpha u share their random
        numbers (same noise key), so their difference carries only the effect of the perturbation.
    """

    uses_trajectories = False  # eq. (7) needs only the returns

    def __init__(self, runs=10, rollouts=10, alpha=None, rescale=None, two_sided=False,
                 common_random_numbers=False):
        self.runs = _positive_int(runs, 'runs')
        self.rollouts = _positive_int(rollouts, 'rollouts')
        if alpha is None:
            alpha = 1.0 / np.sqrt(self.runs)
        if not (np.isfinite(alpha) and alpha > 0):
            raise ValueError(f'alpha (perturbation radius) must be positive, got {alpha}')
        self.alpha = float(alpha)
        if rescale is not None and not (np.isfinite(rescale) and rescale > 0):
            raise ValueError(f'rescale must be positive or None, got {rescale}')
        self.rescale = None if rescale is None else float(rescale)
        self.two_sided = bool(two_sided)
        self.common_random_numbers = bool(common_random_numbers)
        self.name = 'two-sided' if two_sided else 'paper'
        self._state = None  # what plan() drew, for the next gradient() (the K = 1 form)

    @property
    def episodes_per_theta(self):
        return self.rollouts  # each perturbed theta is rolled out #rollouts times

    def settings(self):
        return (type(self), self.runs, self.rollouts, self.alpha, self.rescale, self.two_sided,
                self.common_random_numbers)

    def plan_many(self, thetas, rngs):
        k, m = thetas.shape
        u = unit_sphere(rngs, self.runs, m)  # (K, runs, M): each learner's own
        signs = (1.0, -1.0) if self.two_sided else (1.0,)
        ns, r = len(signs), self.rollouts
        # run i, sign s, rollout l plays theta + s*alpha*u_i (episode order: run, sign, rollout)
        steps = (np.stack([s * self.alpha * u for s in signs], axis=2) if self.two_sided
                 else (1.0 * self.alpha * u)[:, :, None, :])  # (K, runs, signs, M); the same floats either way
        planned = (thetas[:, None, None, :] + steps)[:, :, :, None, :].repeat(r, axis=3).reshape(k, -1, m)
        if self.common_random_numbers:
            # rollout l of +u and -u share a key; keys differ across runs and rollouts
            keys = np.broadcast_to(np.arange(self.runs)[:, None, None] * r + np.arange(r)[None, None, :],
                                   (self.runs, ns, r)).reshape(-1).astype(np.int64)
        else:
            keys = np.arange(self.runs * ns * r, dtype=np.int64)
        return planned, keys, u

    def gradient_many(self, thetas, results, gamma, state):
        k, m = thetas.shape
        u = state  # (K, runs, M): the directions plan_many drew for this iteration
        per_run = results.returns.reshape(k, self.runs, 2 if self.two_sided else 1, self.rollouts).mean(axis=-1)
        mr = 0.5 * (per_run[..., 0] - per_run[..., 1]) if self.two_sided else per_run[..., 0]  # (K, runs)
        # eq. (7): grad V ~ E[V(theta + alpha u) u] M / alpha, averaged over the runs
        g = (mr[..., None] * u).mean(axis=-2) * m / self.alpha
        if self.rescale is not None:
            norm = np.linalg.norm(g, axis=-1, keepdims=True)
            g = np.divide(self.rescale * g, norm, out=g.copy(), where=norm > 0)
        return g


class ScoreFunction(GradientEstimator):
    """Likelihood-ratio (score-function) estimator with reward-to-go and a baseline.

    For episodes played at theta, grad_theta log P(trajectory) = sum_t (e_{m_t} - pi_t) over the
    ticks where a controller was drawn, where pi_t is softmax(theta) renormalised over the
    controllers available at that tick. The reward of tick t' only depends on draws at t <= t', so
    g = mean_episodes sum_t (e_{m_t} - pi_t) (G_t - b_t) with G_t = sum_{t'>=t} gamma^t' r_t'. The
    baseline b_t is the mean of G_t over the *other* episodes of the batch (leave-one-out), which
    keeps the estimate unbiased. Without per-tick rewards the whole return multiplies the summed
    score.

    Parameters
    ----------
    episodes : int
        Episodes per update (>= 2 for the leave-one-out baseline).
    baseline : bool
        Use the leave-one-out baseline.
    """

    name = 'score'

    def __init__(self, episodes=10, baseline=True):
        self.episodes = _positive_int(episodes, 'episodes')
        self.baseline = bool(baseline) and self.episodes >= 2

    @property
    def episodes_per_theta(self):
        return self.episodes  # every episode plays theta itself

    def settings(self):
        return (type(self), self.episodes, self.baseline)

    def plan_many(self, thetas, rngs):
        return np.repeat(thetas[:, None, :], self.episodes, axis=1), np.arange(self.episodes), None

    def gradient_many(self, thetas, results, gamma, state):
        p = softmax(thetas)[:, None, None, :]  # (K, 1, 1, M)
        m = thetas.shape[-1]
        if results.selections is None:
            raise ValueError('the score estimator needs the selected controllers of every episode')
        sel = np.asarray(results.selections, dtype=np.int64)  # (K, n, T)
        n, horizon = sel.shape[-2:]
        played = sel >= 0
        sampled = played if results.sampled is None else np.asarray(results.sampled, dtype=bool) & played
        # score of each tick: e_m - pi (renormalised over the available controllers)
        if results.available is not None:
            avail = np.asarray(results.available, dtype=bool)
            q = np.where(avail, p, 0.0)
            tot = q.sum(axis=-1, keepdims=True)
            q = np.divide(q, tot, out=np.zeros_like(q), where=tot > 0)
            # fully available ticks keep pi itself (no renormalising rounding)
            q = np.where(avail.all(axis=-1, keepdims=True), p, q)
        else:
            q = np.broadcast_to(p, sel.shape + (m,))
        onehot = np.zeros(sel.shape + (m,))
        np.put_along_axis(onehot, np.clip(sel, 0, m - 1)[..., None], 1.0, axis=-1)
        scores = (onehot - q) * sampled[..., None]
        if results.rewards is not None:
            rew = np.asarray(results.rewards, dtype=np.float64)
            disc = gamma ** np.arange(horizon)
            # reward-to-go G_t = sum_{t' >= t} gamma^t' r_t'
            togo = np.cumsum((rew * disc)[..., ::-1], axis=-1)[..., ::-1]
        else:
            togo = np.repeat(np.asarray(results.returns)[..., None], horizon, axis=-1)
        if self.baseline:
            togo = togo - (togo.sum(axis=-2, keepdims=True) - togo) / (n - 1)
        # sum over the ticks, mean over the episodes
        return (scores * togo[..., None]).sum(axis=-2).mean(axis=-2)


# -- natural policy gradient with per-tick credit (used by learners.NaturalPG) -------------------------

def tick_probabilities(probabilities, available=None) -> np.ndarray:
    """The distribution each tick's fresh draw came from: pi renormalised over the available controllers.

    ``probabilities`` (..., M) is the mixture an episode was planned with, ``available`` (..., T, M)
    the mask the mixer applied (None: every controller at every tick). Returns (..., T, M); a tick
    with nothing available gets zeros. The same rule as the mixer's draw
    (:class:`improper_mixer.mixer.EpisodePlayer`), so the score of a masked tick is exact.
    """
    p = np.asarray(probabilities, dtype=np.float64)[..., None, :]
    if available is None:
        return p
    avail = np.asarray(available, dtype=bool)
    q = np.where(avail, p, 0.0)
    tot = q.sum(axis=-1, keepdims=True)
    q = np.divide(q, tot, out=np.zeros_like(q), where=tot > 0)
    return np.where(avail.all(axis=-1, keepdims=True), p, q)


def reward_to_go(rewards, gamma) -> np.ndarray:
    """G_t = sum_{t' >= t} gamma^t' r_t' of per-tick rewards (..., T) (discounted from tick 0)."""
    rew = np.asarray(rewards, dtype=np.float64)
    disc = float(gamma) ** np.arange(rew.shape[-1])
    return np.cumsum((rew * disc)[..., ::-1], axis=-1)[..., ::-1]


def baseline_features(selections, rewards, sampled, q, gamma) -> np.ndarray:
    """Features of tick t that do not depend on the controller drawn at t: (..., T, 3 + 2 (M - 1)).

    A baseline b_t built from them keeps the score estimator unbiased (Williams 1992, Sec. 4; the
    control variates of Greensmith, Bartlett & Baxter 2004), because each is either known before the
    draw at t or has conditional mean zero given it:

    * h_t = sum_{t' >= t} gamma^t' (the discount mass left) and h_t * t / T (a linear trend);
    * r_{t-1} h_t, the reward-to-go if the last reward persisted (0 at t = 0): the plant's state
      before t, as far as the rewards reveal it;
    * the centred discounted counts of the *other* fresh draws,
      sum_{t' != t} sampled_t' gamma^t' (1{m_t' = m} - q_t'(m)) for m < M - 1, split into the past
      (t' < t) and the future (t' > t). A future draw is independent of the draw at t and of
      everything before it, so its centred indicator has mean zero whatever happened at t
      (also when the episode may end earlier because of m_t): a martingale-difference control
      variate for the noise the other ticks' choices add to G_t.
    """
    sel = np.asarray(selections, dtype=np.int64)
    horizon = sel.shape[-1]
    m = q.shape[-1]
    played = sel >= 0
    fresh = (played if sampled is None else np.asarray(sampled, dtype=bool) & played).astype(np.float64)
    disc = float(gamma) ** np.arange(horizon)
    h = np.cumsum(disc[::-1])[::-1]
    rew = np.asarray(rewards, dtype=np.float64)
    last = np.concatenate([np.zeros(rew.shape[:-1] + (1,)), rew[..., :-1]], axis=-1)
    onehot = np.zeros(sel.shape + (m,))
    np.put_along_axis(onehot, np.clip(sel, 0, m - 1)[..., None], 1.0, axis=-1)
    centred = (onehot - np.broadcast_to(q, onehot.shape)) * (fresh * disc)[..., None]  # (..., T, M)
    centred = centred[..., :m - 1]
    total = centred.sum(axis=-2, keepdims=True)
    past = np.cumsum(centred, axis=-2) - centred
    future = total - past - centred
    shape = sel.shape
    trend = np.broadcast_to(h * np.arange(horizon) / horizon, shape)
    feats = [np.broadcast_to(h, shape), trend, last * h]
    return np.concatenate([np.stack(feats, axis=-1), past, future], axis=-1)


def fit_baseline(features, targets, mask, ridge: float = 1e-3) -> np.ndarray:
    """Least-squares coefficients of the baseline b_t = features_t . beta on the masked ticks
    (:func:`solve_baseline` of their X'X and X'y)."""
    x = np.asarray(features, dtype=np.float64).reshape(-1, np.shape(features)[-1])
    y = np.asarray(targets, dtype=np.float64).reshape(-1)
    keep = np.asarray(mask, dtype=bool).reshape(-1)
    x, y = x[keep], y[keep]
    if len(y) < 2:
        return np.zeros(x.shape[1])
    return solve_baseline(x.T @ x, x.T @ y, ridge)


def solve_baseline(xtx, xty, ridge: float = 1e-3) -> np.ndarray:
    """beta = (X'X + D)^-1 X'y, ridge-regularised (``ridge`` times each feature's own X'X diagonal)
    so that a feature that never varies (the counts with a single controller) gets a zero
    coefficient. Zeros if the solve fails."""
    xtx = np.asarray(xtx, dtype=np.float64)
    reg = ridge * np.maximum(np.diag(xtx), 1e-12) + 1e-12
    try:
        beta = np.linalg.solve(xtx + np.diag(reg), np.asarray(xty, dtype=np.float64))
    except np.linalg.LinAlgError:
        return np.zeros(len(xty))
    return beta if np.all(np.isfinite(beta)) else np.zeros(len(xty))


def importance_weights(selections, sampled, q_behaviour, q_target, clip=None) -> np.ndarray:
    """Per-episode likelihood ratios prod_t q_target,t(m_t) / q_behaviour,t(m_t) over the fresh draws.

    Importance sampling of whole trajectories (Precup, Sutton & Singh 2000): only the controller
    draws depend on theta, so the ratio of the trajectory probabilities under two mixtures is the
    product over the ticks where a controller was drawn, each with its own (masked) distribution.
    ``clip`` truncates the ratios at ``clip`` (biased, bounded variance; None: ordinary IS).
    """
    sel = np.asarray(selections, dtype=np.int64)
    played = sel >= 0
    fresh = played if sampled is None else np.asarray(sampled, dtype=bool) & played
    idx = np.clip(sel, 0, q_target.shape[-1] - 1)[..., None]
    qt = np.take_along_axis(np.broadcast_to(q_target, sel.shape + q_target.shape[-1:]), idx, -1)[..., 0]
    qb = np.take_along_axis(np.broadcast_to(q_behaviour, sel.shape + q_behaviour.shape[-1:]), idx, -1)[..., 0]
    with np.errstate(divide='ignore', invalid='ignore'):
        logr = np.where(fresh, np.log(qt) - np.log(qb), 0.0)
    w = np.exp(np.sum(logr, axis=-1))
    w = np.where(np.isfinite(w), w, 0.0)
    return w if clip is None else np.minimum(w, float(clip))


def natural_gradient(selections, sampled, q, credit, weights=None, damping: float = 1e-3):
    """Natural gradient F^+ g of the softmax mixture from per-tick credit (Kakade 2001).

    g = sum_j w_j sum_t sampled (e_{m_t} - q_t) c_t / sum_j w_j is the score-function estimate
    of grad_theta V (Williams 1992) with the per-tick credit c_t = G_t - b_t, and
    F = sum_j w_j sum_t sampled (diag q_t - q_t q_t^T) / sum_j w_j the Fisher information of the
    same draws, known exactly from the probabilities (for i.i.d. per-tick draws at pi it is
    T (diag pi - pi pi^T)). F is singular along the all-ones direction (softmax is invariant to
    adding a constant), so the solve is damped by ``damping`` * tr(F) / M on the complement of 1
    and the result is centred. For unmasked ticks F^+ g is the mean per-tick advantage of each
    controller, sum_t 1{m_t = m} c_t / (pi_m N) centred: it does not vanish as pi_m -> 0,
    unlike the plain gradient. Returns (direction (M,), g (M,), F (M, M)).
    """
    sel = np.asarray(selections, dtype=np.int64)
    m = q.shape[-1]
    played = sel >= 0
    fresh = (played if sampled is None else np.asarray(sampled, dtype=bool) & played).astype(np.float64)
    w = np.ones(sel.shape[0]) if weights is None else np.asarray(weights, dtype=np.float64)
    total = w.sum()
    if total <= 0:
        return np.zeros(m), np.zeros(m), np.zeros((m, m))
    onehot = np.zeros(sel.shape + (m,))
    np.put_along_axis(onehot, np.clip(sel, 0, m - 1)[..., None], 1.0, axis=-1)
    qq = np.broadcast_to(q, onehot.shape)
    tick_w = fresh * w[:, None]
    g = np.einsum('nt,ntm->m', tick_w * np.asarray(credit, dtype=np.float64), onehot - qq) / total
    fisher = (np.einsum('nt,ntm->m', tick_w, qq)[:, None] * np.eye(m)
              - np.einsum('nt,ntm,ntk->mk', tick_w, qq, qq)) / total
    centre = np.eye(m) - 1.0 / m
    lam = damping * max(np.trace(fisher), 1e-12) / m
    direction = np.linalg.pinv(fisher + lam * centre) @ g
    direction = centre @ direction
    return direction, g, fisher


def controller_advantages(selections, sampled, q, credit, probabilities, prior: float = 1.0) -> np.ndarray:
    """Each controller's mean per-tick credit, centred under the mixture: a bounded natural direction.

    A_m = sum_t sampled 1{m_t = m} c_t / (n_m + prior), n_m the fresh draws of m, then
    A - sum_m pi_m A_m. The self-normalised counterpart of :func:`natural_gradient`'s
    sum_t 1{m_t = m} c_t / (pi_m N): the same limit (the per-tick advantage of each controller) as
    the draws grow, without its 1 / pi_m heavy tail when a rare controller is drawn once
    (weighted importance sampling, Precup, Sutton & Singh 2000; Mahmood et al. 2014). ``prior``
    pseudo-draws of zero advantage shrink a controller seen on few ticks towards the mixture.
    Consistent, not unbiased for a fixed number of draws.
    """
    sel = np.asarray(selections, dtype=np.int64)
    m = q.shape[-1]
    played = sel >= 0
    fresh = (played if sampled is None else np.asarray(sampled, dtype=bool) & played).astype(np.float64)
    onehot = np.zeros(sel.shape + (m,))
    np.put_along_axis(onehot, np.clip(sel, 0, m - 1)[..., None], 1.0, axis=-1)
    onehot *= fresh[..., None]
    onehot = onehot.reshape(-1, m)
    counts = onehot.sum(axis=0)
    sums = np.asarray(credit, dtype=np.float64).reshape(-1) @ onehot
    adv = sums / (counts + float(prior))
    return adv - float(np.asarray(probabilities) @ adv)


# -- the mixture response surface (used by learners.ResponseSurface) ------------------------------------

def scheffe_features(probabilities) -> np.ndarray:
    """Terms of Scheffé's canonical quadratic mixture polynomial: (..., M) -> (..., M (M + 1) / 2).

    V(p) = sum_m b_m p_m + sum_{m < k} b_mk p_m p_k (Scheffé 1958, "Experiments with mixtures"):
    every quadratic function of p restricted to the simplex has exactly one such form (the
    constant and the squares are absorbed through sum_m p_m = 1), so the model has no redundant
    coefficient. Columns: the M linear terms, then the products in ``itertools.combinations`` order.
    """
    p = np.asarray(probabilities, dtype=np.float64)
    m = p.shape[-1]
    i, k = np.triu_indices(m, 1)
    return np.concatenate([p, p[..., i] * p[..., k]], axis=-1)


def simplex_lattice(m: int) -> np.ndarray:
    """Scheffé's {M, 2} simplex-lattice design: the M vertices, then the M (M - 1) / 2 edge midpoints.

    Exactly as many points as :func:`scheffe_features` has terms, and the design matrix is
    invertible, so one pass identifies the quadratic (Scheffé 1958).
    """
    m = _positive_int(m, 'm')
    eye = np.eye(m)
    i, k = np.triu_indices(m, 1)
    return np.concatenate([eye, 0.5 * (eye[i] + eye[k])], axis=0)


def quadratic_form(coefficients, m: int):
    """(b (M,), Q (M, M)) with V(p) = b . p + p^T Q p / 2 for Scheffé coefficients (Q: zero diagonal)."""
    c = np.asarray(coefficients, dtype=np.float64)
    b = c[:m].copy()
    q = np.zeros((m, m))
    i, k = np.triu_indices(m, 1)
    q[i, k] = q[k, i] = c[m:]
    return b, q


def maximise_on_simplex(b, q, max_faces_dim: int = 8) -> np.ndarray:
    """The maximiser over the probability simplex of b . p + p^T Q p / 2 (Q symmetric, any sign).

    The maximum of a quadratic over a polytope lies in the relative interior of one of its faces
    (a vertex is a face), where it is a stationary point of the quadratic restricted to that face:
    for each support S the KKT system [Q_SS 1; 1^T 0] [x; -lambda] = [-b_S; 1] gives the
    candidate, kept if x >= 0. Enumerating the 2^M - 1 faces finds the global maximum also of an
    indefinite fitted model. Above ``max_faces_dim`` controllers (2^M solves) a projected-gradient
    ascent from every vertex and the centroid is used instead.
    """
    b = np.asarray(b, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    m = len(b)

    def val(p):
        return float(b @ p + 0.5 * p @ q @ p)

    candidates = [np.eye(m)[j] for j in range(m)]
    if m <= max_faces_dim:
        for size in range(2, m + 1):
            for support in _combinations(m, size):
                s = list(support)
                a = np.zeros((size + 1, size + 1))
                a[:size, :size] = q[np.ix_(s, s)]
                a[:size, size] = 1.0
                a[size, :size] = 1.0
                try:
                    sol = np.linalg.solve(a, np.concatenate([-b[s], [1.0]]))
                except np.linalg.LinAlgError:
                    continue
                x = sol[:size]
                if not np.all(np.isfinite(x)) or np.any(x < -1e-12):
                    continue
                p = np.zeros(m)
                p[s] = np.clip(x, 0.0, None)
                candidates.append(p / p.sum())
    else:
        step = 1.0 / max(1e-12, np.abs(q).sum(axis=1).max() + 1e-12)
        for start in candidates[:m] + [np.full(m, 1.0 / m)]:
            p = start.copy()
            for _ in range(500):
                p = project_to_simplex(p + step * (b + q @ p))
            candidates.append(p)
    values = [val(p) for p in candidates]
    return candidates[int(np.argmax(values))]


def _combinations(m, size):
    import itertools
    return itertools.combinations(range(m), size)


def project_to_simplex(v) -> np.ndarray:
    """Euclidean projection of v (M,) onto the probability simplex (Held, Wolfe & Crowder 1974)."""
    v = np.asarray(v, dtype=np.float64)
    u = np.sort(v)[::-1]
    css = np.cumsum(u) - 1.0
    idx = np.arange(1, len(v) + 1)
    rho = np.nonzero(u - css / idx > 0)[0][-1]
    return np.maximum(v - css[rho] / (rho + 1.0), 0.0)


def fit_response_surface(mixtures, returns, ridge: float = 1e-9, variance_floor: float = 0.05):
    """Scheffé quadratic V(p) fitted to episode returns by feasible generalised least squares.

    Each episode's return is an unbiased sample of V at the mixture it was played with (the
    selections are i.i.d. per tick given p), with a variance that depends on p (an unstable
    controller's returns spread far more than a stabilising mixture's). Ordinary least squares
    first; then the squared residuals are regressed on the same terms (a variance function,
    Carroll & Ruppert 1988, Ch. 3), floored at ``variance_floor`` times their mean, and the
    returns are refitted with weights 1/variance. With fewer than twice as many episodes as terms
    the OLS fit is kept. Returns (coefficients (F,), covariance (F, F)) of the coefficients: the
    weighted fit's (X' W X)^-1 times its residual mean square (the spread of the returns when the
    design is saturated and no residual is left).
    """
    x = scheffe_features(np.asarray(mixtures, dtype=np.float64))
    y = np.asarray(returns, dtype=np.float64)
    n, f = x.shape

    def solve(w):
        a = x.T @ (w[:, None] * x)
        a = a + (ridge * max(np.trace(a), 1e-300) / f) * np.eye(f)
        inv = np.linalg.pinv(a)
        return inv @ (x.T @ (w * y)), inv

    w = np.ones(n)
    coef, inv = solve(w)
    if n >= 2 * f:
        res2 = (y - x @ coef) ** 2
        vcoef = np.linalg.lstsq(x, res2, rcond=None)[0]
        var = np.maximum(x @ vcoef, variance_floor * res2.mean() + 1e-300)
        w = 1.0 / var
        coef, inv = solve(w)
    if n > f:
        s2 = float(np.sum(w * (y - x @ coef) ** 2) / (n - f))
    else:
        s2 = float(np.var(y)) * (1.0 if n < 2 else n / (n - 1))
    return coef, inv * s2
