"""Cart-pole (gymnasium CartPole-v1 physics) as a batch plant, with linear state-feedback gains.

Classic cart-pole system (Barto, Sutton and Anderson 1983), equations exactly as in gymnasium's
``classic_control/cartpole.py`` (CartPole-v1), batched over environments, with a *continuous*
force instead of gymnasium's two fixed pushes. This is the paper's inverted pendulum
(Sec. 3.1 and Sec. 6.1, "We use OpenAI gym to simulate this situation").

Physics
    A pole of mass ``masspole = 0.1`` and half-length ``length = 0.5`` is hinged on a cart of
    mass ``masscart = 1.0`` moving on a frictionless track under gravity ``gravity = 9.8``. With
    M = masscart + masspole and F the applied force::

        temp      = (F + masspole * length * theta_dot**2 * sin(theta)) / M
        theta_acc = (g sin(theta) - cos(theta) temp) / (length (4/3 - masspole cos(theta)**2 / M))
        x_acc     = temp - masspole * length * theta_acc * cos(theta) / M

    integrated with gymnasium's explicit Euler scheme (``kinematics_integrator = 'euler'``) with
    ``tau = 0.02`` s: positions are updated with the *old* velocities, then the velocities.
    The expressions are evaluated in gymnasium's order, so a trajectory is bit-for-bit the
    trajectory of ``gymnasium.make('CartPole-v1').unwrapped`` with ``force_mag = |u|`` (u after
    clipping) and ``action = 1 if u > 0 else 0``.

State
    ``(x, x_dot, theta, theta_dot)``: cart position [m], cart velocity [m/s], pole angle from
    upright [rad] and its rate [rad/s]; float64, shape (B, 4).

Action
    The horizontal force on the cart [N], shape (B, 1), clipped to ``[-force_mag, force_mag]``
    (``force_mag = 10`` by default, gymnasium's fixed push). The neutral action is 0 N.

Reward
    ``reward='quadratic'`` (default): per tick ``1 - min(1, (x'Qx + R u^2) / cost_scale)``, with x
    the state the step *starts* from and u the applied (clipped) force, i.e. one minus the
    normalised LQR stage cost of eq. (1), clipped to [0, 1]. Defaults Q = I, R = 1 (the same
    weights that define K_opt) and ``cost_scale = DEFAULT_COST_SCALE``. ``reward='alive'`` is
    gymnasium's +1 per step. In both cases the step that terminates the episode still earns its
    reward (gymnasium's 1.0 on the terminating step) and a frozen environment earns 0.

    Why the quadratic reward is the default: the unstable gains of the paper's pairs diverge
    slowly (spectral radius ~1.02, 150-200 ticks before a fall), so within an episode of a
    few hundred ticks the alive reward is the constant 1 for every mixture that does not
    fall, and over the paper's ``lt = 30`` it is constant for every mixture. The clipped
    quadratic reward separates the mixtures from the first tick, and a fall (cost beyond
    ``cost_scale``, then the frozen zeros) costs all the remaining reward. Use it with
    ``lt = 200``, ``gamma = 0.99`` (:data:`RECOMMENDED_EPISODE_LENGTH`,
    :data:`RECOMMENDED_GAMMA`); docs/measurements.md records the value curves behind the choice.

Termination
    ``|x| > 2.4`` or ``|theta| > 12 * 2 * pi / 360`` (12 degrees), tested on the new state, as in
    gymnasium. There is no truncation here: the episode length is the rollout's business.
    A terminated environment is frozen (its state is no longer updated, its reward is 0 and it
    keeps reporting ``terminated = True``) until the next :meth:`CartPole.reset`, so stepping a
    batch in which some environments have fallen never overflows.

Noise and seeding
    The plant owns no random generator. :meth:`CartPole.reset` takes ``start_noise_dim = 4``
    uniforms per environment and starts at ``low + (high - low) * u`` with low = -0.05,
    high = 0.05 (gymnasium's ``np_random.uniform(-0.05, 0.05, size=4)``); the dynamics are
    deterministic (``step_noise_dim = 0``).

Linearisation and gains
    :func:`linearization` differentiates the equations above at the upright equilibrium
    (analytically) and discretises them with the same Euler step, A = I + tau A_c, B = tau B_c.
    Note that the matrix A_open printed in the paper's Sec. 3.1 is *not* this linearisation:
    it has neither the identity nor tau of a discrete-time map, its x_acc entry repeats the
    theta_acc entry g / L instead of -m_p l g / (M L) (wrong sign and size), and its b is
    (0, 1/M, 0, 1/L) instead of B_c of :func:`linearization` (the appendix also lists l = 1 where gymnasium's
    half-length is 0.5). We use the derivation from the equations that are actually simulated,
    checked against finite differences of :meth:`CartPole.step` in the tests.
    :func:`lqr_gain` solves the discrete algebraic Riccati equation (Q = I, R = 1 by default) and
    :func:`cartpole_gain` builds the paper's controller pairs (Sec. 6.1): asymmetric
    {K_opt, K_opt + Delta} and symmetric {K_opt - Delta, K_opt + Delta}.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

__all__ = ['CartPole', 'LinearFeedback', 'linearization', 'lqr_gain', 'delta_matrix', 'cartpole_gain',
           'closed_loop', 'spectral_radius', 'lyapunov_exponent', 'falls_table', 'FallsRow',
           'GAIN_MODES', 'DELTA_STD', 'SYMMETRIC_DELTA_SEED', 'SYMMETRIC_DELTA_SCALE',
           'ASYMMETRIC_DELTA_SEED', 'ASYMMETRIC_DELTA_SCALE', 'DEFAULT_COST_SCALE',
           'RECOMMENDED_EPISODE_LENGTH', 'RECOMMENDED_GAMMA', 'PLANT', 'build_plant', 'build_controller',
           'falls_figures']

# gymnasium CartPole-v1 constants
GRAVITY = 9.8
MASSCART = 1.0
MASSPOLE = 0.1
TOTAL_MASS = MASSPOLE + MASSCART
LENGTH = 0.5  # half the pole's length
POLEMASS_LENGTH = MASSPOLE * LENGTH
FORCE_MAG = 10.0
TAU = 0.02
THETA_THRESHOLD = 12 * 2 * np.pi / 360
X_THRESHOLD = 2.4

GAIN_MODES = ('lqr', 'lqr_plus_delta', 'lqr_minus_delta', 'given')

#: The paper draws each entry of Delta "IID N(0, 0.1)"; we read 0.1 as the *standard deviation*
#: (numpy's ``normal(0, 0.1)`` convention), then multiply by ``delta_scale``: at scale 1 no seed
#: comes near destabilising K_opt +- Delta (docs/measurements.md).
DELTA_STD = 0.1
#: Symmetric pair {K_opt - Delta, K_opt + Delta} (Sec. 6.1, Fig. 3b, Table 1): a seed and scale
#: for which both gains are unstable alone and the 50/50 mixture is stable, with the cleanest
#: single-peaked value curve V(p) under the default reward (docs/measurements.md).
SYMMETRIC_DELTA_SEED = 102
SYMMETRIC_DELTA_SCALE = 20.0
#: Asymmetric pair {K_opt, K_opt + Delta} (Sec. 6.1, Fig. 3a): the same Delta, as in the paper
#: where "Delta is a random matrix" serves both settings; K_opt + Delta is worse than K_opt in
#: every sense, so the corner K_opt is optimal (docs/measurements.md). Kept as separate constants
#: so either can be changed.
ASYMMETRIC_DELTA_SEED = 102
ASYMMETRIC_DELTA_SCALE = 20.0

#: Default cost normalisation of the quadratic reward 1 - min(1, (x'Qx + R u^2) / cost_scale): the
#: scale whose value curve V(p) over the symmetric pair's mixtures has a single interior peak
#: (with lt = 200, gamma = 0.99; docs/measurements.md has the curves for other scales).
DEFAULT_COST_SCALE = 10.0
#: Episode length and discount with which the rewards above give a usable learning signal.
RECOMMENDED_EPISODE_LENGTH = 200
RECOMMENDED_GAMMA = 0.99

_REWARDS = ('quadratic', 'alive')


def _weights(Q, R):
    Q = np.eye(4) if Q is None else np.asarray(Q, dtype=np.float64)
    R = 1.0 if R is None else R
    R = np.asarray(R, dtype=np.float64).reshape(-1)
    if Q.shape != (4, 4) or not np.all(np.isfinite(Q)):
        raise ValueError(f'Q must be a finite 4x4 matrix, got shape {Q.shape}')
    if not np.allclose(Q, Q.T) or np.linalg.eigvalsh(0.5 * (Q + Q.T)).min() < -1e-12:
        raise ValueError('Q must be symmetric positive semi-definite')
    if R.shape != (1,) or not (np.isfinite(R[0]) and R[0] > 0):
        raise ValueError(f'R must be a positive scalar, got {R}')
    return Q, float(R[0])


class CartPole:
    """A batch of gymnasium CartPole-v1 plants driven by a continuous force.

    Parameters
    ----------
    force_mag : float
        Actions are clipped to [-force_mag, force_mag] newtons (gymnasium's push is 10 N).
    reward : {'quadratic', 'alive'}
        Per-tick reward, see the module docstring.
    Q : array_like (4, 4), optional
        State weight of the quadratic reward (default identity).
    R : float, optional
        Force weight of the quadratic reward (default 1).
    cost_scale : float
        The stage cost that maps to reward 0 (the reward is clipped there).
    start_low, start_high : float
        Start states are uniform on [start_low, start_high]^4 (gymnasium: -0.05, 0.05).
    """

    state_dim = 4
    action_dim = 1
    start_noise_dim = 4
    step_noise_dim = 0
    state_names = ('x', 'x_dot', 'theta', 'theta_dot')

    gravity = GRAVITY
    masscart = MASSCART
    masspole = MASSPOLE
    total_mass = TOTAL_MASS
    length = LENGTH
    polemass_length = POLEMASS_LENGTH
    tau = TAU
    theta_threshold_radians = THETA_THRESHOLD
    x_threshold = X_THRESHOLD

    def __init__(self, force_mag: float = FORCE_MAG, reward: str = 'quadratic', Q=None, R=None,
                 cost_scale: float = DEFAULT_COST_SCALE, start_low: float = -0.05,
                 start_high: float = 0.05):
        force_mag = float(force_mag)
        if not (np.isfinite(force_mag) and force_mag > 0):
            raise ValueError(f'force_mag must be a positive finite force in newtons, got {force_mag}')
        if reward not in _REWARDS:
            raise ValueError(f'reward must be one of {_REWARDS}, got {reward!r}')
        cost_scale = float(cost_scale)
        if not (np.isfinite(cost_scale) and cost_scale > 0):
            raise ValueError(f'cost_scale must be positive and finite, got {cost_scale}')
        if not (np.isfinite(start_low) and np.isfinite(start_high) and start_low <= start_high):
            raise ValueError(f'need finite start_low <= start_high, got {start_low}, {start_high}')
        self.force_mag = force_mag
        self.reward = reward
        self.Q, self.R = _weights(Q, R)
        self.cost_scale = cost_scale
        self.start_low = float(start_low)
        self.start_high = float(start_high)
        self.neutral_action = np.zeros(1)
        self._state = np.zeros((0, 4))
        self._done = np.zeros(0, dtype=bool)

    @property
    def states(self) -> np.ndarray:
        """A copy of the current states (B, 4)."""
        return self._state.copy()

    # -- BatchPlant --------------------------------------------------------------------------------
    def reset(self, noise, episodes=None) -> np.ndarray:
        """Start ``len(noise)`` episodes at ``low + (high - low) * noise``; noise shape (B, 4)."""
        noise = np.asarray(noise, dtype=np.float64)
        if noise.ndim != 2 or noise.shape[1] != self.start_noise_dim:
            raise ValueError(f'reset noise must have shape (B, {self.start_noise_dim}), got {noise.shape}')
        self._state = self.start_low + (self.start_high - self.start_low) * noise
        self._done = np.zeros(len(noise), dtype=bool)
        return self._state.copy()

    def reset_to(self, states) -> np.ndarray:
        """Start episodes at given states (B, 4) (tests and analysis; not part of the protocol)."""
        states = np.array(states, dtype=np.float64, ndmin=2)
        if states.shape[1] != 4 or not np.all(np.isfinite(states)):
            raise ValueError(f'states must be finite with shape (B, 4), got {states.shape}')
        self._state = states
        self._done = np.zeros(len(states), dtype=bool)
        return self._state.copy()

    def step(self, actions, noise=None):
        """Apply forces (B, 1); ``noise`` must be (B, 0) or None (deterministic dynamics)."""
        actions = np.asarray(actions, dtype=np.float64)
        b = len(self._state)
        if actions.shape != (b, 1):
            raise ValueError(f'actions must have shape ({b}, 1) (force in newtons), got {actions.shape}')
        if noise is not None and np.asarray(noise).size:
            raise ValueError(f'the cart-pole has step_noise_dim = 0, got noise of shape {np.shape(noise)}')
        alive = ~self._done
        if not np.all(np.isfinite(actions[alive])):
            raise ValueError('actions must be finite')
        force = np.clip(actions[:, 0], -self.force_mag, self.force_mag)
        old = self._state
        x, x_dot, theta, theta_dot = old[:, 0], old[:, 1], old[:, 2], old[:, 3]
        new = _euler_step(x, x_dot, theta, theta_dot, force)
        self._state = np.where(alive[:, None], new, old)
        x, theta = self._state[:, 0], self._state[:, 2]
        terminated = ((x < -self.x_threshold) | (x > self.x_threshold)
                      | (theta < -self.theta_threshold_radians) | (theta > self.theta_threshold_radians))
        if self.reward == 'alive':
            reward = np.ones(b)
        else:
            cost = _quadratic_form(self.Q, old) + self.R * force * force
            reward = 1.0 - np.minimum(1.0, cost / self.cost_scale)
        reward = np.where(alive, reward, 0.0)
        self._done = self._done | terminated
        return self._state.copy(), reward, self._done.copy()


def _euler_step(x, x_dot, theta, theta_dot, force):
    """One gymnasium CartPole step, same operations in the same order (vectorised)."""
    costheta = np.cos(theta)
    sintheta = np.sin(theta)
    temp = (force + POLEMASS_LENGTH * np.square(theta_dot) * sintheta) / TOTAL_MASS
    thetaacc = (GRAVITY * sintheta - costheta * temp) / (
        LENGTH * (4.0 / 3.0 - MASSPOLE * np.square(costheta) / TOTAL_MASS))
    xacc = temp - POLEMASS_LENGTH * thetaacc * costheta / TOTAL_MASS
    return np.stack([x + TAU * x_dot, x_dot + TAU * xacc, theta + TAU * theta_dot,
                     theta_dot + TAU * thetaacc], axis=1)


def _quadratic_form(Q, x):
    """x'Qx per row as an explicit sum (no BLAS, so rows do not depend on the batch size)."""
    acc = np.zeros(len(x))
    for i in range(4):
        for j in range(4):
            if Q[i, j] != 0.0:
                acc = acc + Q[i, j] * x[:, i] * x[:, j]
    return acc


# -- linear analysis ---------------------------------------------------------------------------------
def linearization(discrete: bool = True):
    """Jacobians of the cart-pole dynamics at the upright equilibrium (x = 0, u = 0).

    Differentiating the equations of the module docstring at theta = theta_dot = 0 (cos = 1,
    sin(theta) ~ theta, theta_dot^2 ~ 0), with M = m_c + m_p and L = l (4/3 - m_p / M)::

        theta_acc ~ (g theta - F / M) / L
        x_acc     ~ F / M - (m_p l / M) theta_acc

    so A_c has A_c[0,1] = A_c[2,3] = 1, A_c[1,2] = -m_p l g / (M L), A_c[3,2] = g / L, and
    B_c = (0, 1/M + m_p l / (M^2 L), 0, -1 / (M L)). The Euler step x + tau f(x, u) gives the
    discrete-time pair A = I + tau A_c, B = tau B_c, the exact Jacobian of one simulated step.

    Returns
    -------
    A : ndarray (4, 4), B : ndarray (4, 1)
        Discrete-time (default) or continuous-time (``discrete=False``) matrices.
    """
    m, mp, l, g = TOTAL_MASS, MASSPOLE, LENGTH, GRAVITY
    L = l * (4.0 / 3.0 - mp / m)
    Ac = np.zeros((4, 4))
    Ac[0, 1] = 1.0
    Ac[2, 3] = 1.0
    Ac[1, 2] = -mp * l * g / (m * L)
    Ac[3, 2] = g / L
    Bc = np.array([[0.0], [1.0 / m + mp * l / (m * m * L)], [0.0], [-1.0 / (m * L)]])
    if not discrete:
        return Ac, Bc
    return np.eye(4) + TAU * Ac, TAU * Bc


def lqr_gain(Q=None, R=None) -> np.ndarray:
    """K_opt (4,) of the discrete linearisation: u = -K x minimises sum x'Qx + R u^2 (DARE).

    Q defaults to the identity, R to 1. K = (R + B'PB)^{-1} B'PA with P from
    :func:`scipy.linalg.solve_discrete_are`.
    """
    Q, R = _weights(Q, R)
    A, B = linearization()
    P = scipy.linalg.solve_discrete_are(A, B, Q, np.array([[R]]))
    K = np.linalg.solve(np.array([[R]]) + B.T @ P @ B, B.T @ P @ A)
    return K.reshape(4)


def delta_matrix(seed: int, scale: float = 1.0) -> np.ndarray:
    """The perturbation Delta (4,): ``scale * default_rng(seed).normal(0, DELTA_STD, 4)``."""
    if seed is None or int(seed) != seed or seed < 0:
        raise ValueError(f'delta_seed must be a non-negative integer, got {seed!r}')
    scale = float(scale)
    if not np.isfinite(scale):
        raise ValueError(f'delta_scale must be finite, got {scale}')
    return scale * np.random.default_rng(int(seed)).normal(0.0, DELTA_STD, 4)


_DELTA_PRESETS = {'symmetric': (SYMMETRIC_DELTA_SEED, SYMMETRIC_DELTA_SCALE),
                  'asymmetric': (ASYMMETRIC_DELTA_SEED, ASYMMETRIC_DELTA_SCALE)}


def cartpole_gain(mode: str, gain=None, delta_seed=None, delta_scale=None, Q=None, R=None,
                  delta: str = 'symmetric') -> np.ndarray:
    """A feedback gain K (4,) for u = -K x.

    Parameters
    ----------
    mode : {'lqr', 'lqr_plus_delta', 'lqr_minus_delta', 'given'}
        K_opt, K_opt + Delta, K_opt - Delta, or ``gain`` as given.
    gain : array_like (4,), optional
        The gain for ``mode='given'`` (refused otherwise).
    delta_seed, delta_scale : optional
        Delta = delta_scale * N(0, 0.1^2)^4 from ``numpy.random.default_rng(delta_seed)``;
        None takes the documented preset named by ``delta``.
    Q, R : optional
        LQR weights of K_opt (default identity and 1).
    delta : {'symmetric', 'asymmetric'}
        Which preset fills a missing ``delta_seed`` / ``delta_scale``.
    """
    if mode not in GAIN_MODES:
        raise ValueError(f'gain mode must be one of {GAIN_MODES}, got {mode!r}')
    if mode == 'given':
        if gain is None:
            raise ValueError("gain_mode 'given' needs a gain (4 numbers)")
        k = np.asarray(gain, dtype=np.float64).reshape(-1)
        if k.shape != (4,) or not np.all(np.isfinite(k)):
            raise ValueError(f'gain must hold 4 finite numbers, got {gain!r}')
        return k
    if gain is not None and len(np.atleast_1d(gain)):
        raise ValueError(f"a gain is only accepted with gain_mode 'given', not {mode!r}")
    k = lqr_gain(Q, R)
    if mode == 'lqr':
        return k
    if delta not in _DELTA_PRESETS:
        raise ValueError(f'delta preset must be one of {tuple(_DELTA_PRESETS)}, got {delta!r}')
    seed0, scale0 = _DELTA_PRESETS[delta]
    d = delta_matrix(seed0 if delta_seed is None else delta_seed,
                     scale0 if delta_scale is None else delta_scale)
    return k + d if mode == 'lqr_plus_delta' else k - d


def closed_loop(gain) -> np.ndarray:
    """A - B K of the discrete linearisation for u = -K x."""
    A, B = linearization()
    return A - B @ np.asarray(gain, dtype=np.float64).reshape(1, 4)


def spectral_radius(gain) -> float:
    """max |eig(A - B K)|; the linearised closed loop is stable iff it is < 1."""
    return float(np.abs(np.linalg.eigvals(closed_loop(gain))).max())


def lyapunov_exponent(gains, probabilities, steps: int = 20000, seed: int = 0, burn_in: int = 200) -> float:
    """Top Lyapunov exponent (per tick) of x(t+1) = (A - B K_{r(t)}) x(t), r(t) i.i.d.

    Estimated as lim (1/t) log ||x(t)|| by multiplying a random unit vector by the random
    matrices and renormalising every step (accumulating log of the norms), after ``burn_in``
    steps to forget the start direction. Negative means exponentially almost-surely stable
    (the EPLS of Sec. 3.1).
    """
    gains = [np.asarray(g, dtype=np.float64).reshape(4) for g in gains]
    p = np.asarray(probabilities, dtype=np.float64)
    if p.shape != (len(gains),) or np.any(p < 0) or not np.isclose(p.sum(), 1.0):
        raise ValueError(f'probabilities must be a distribution over the {len(gains)} gains, got {p}')
    if steps < 1 or burn_in < 0:
        raise ValueError(f'need steps >= 1 and burn_in >= 0, got {steps}, {burn_in}')
    mats = np.stack([closed_loop(g) for g in gains])
    rng = np.random.default_rng(seed)
    idx = np.minimum(np.searchsorted(np.cumsum(p), rng.random(burn_in + steps), side='right'),
                     len(gains) - 1)
    x = rng.standard_normal(4)
    x /= np.linalg.norm(x)
    total = 0.0
    for t in range(burn_in + steps):
        x = mats[idx[t]] @ x
        n = np.linalg.norm(x)
        if t >= burn_in:
            total += np.log(n)
        x /= n
    return total / steps


class LinearFeedback:
    """u = -K x, written as an explicit sum over the four state entries.

    Parameters
    ----------
    name : str
        Controller name (its ROS node's name).
    gain : array_like (4,)
        K, for the state order (x, x_dot, theta, theta_dot).
    """

    def __init__(self, name: str, gain):
        k = np.asarray(gain, dtype=np.float64).reshape(-1)
        if k.shape != (4,) or not np.all(np.isfinite(k)):
            raise ValueError(f'gain must hold 4 finite numbers, got {gain!r}')
        if not isinstance(name, str) or not name:
            raise ValueError(f'name must be a non-empty string, got {name!r}')
        self.name = name
        self.gain = k

    def act(self, states) -> np.ndarray:
        s = np.asarray(states, dtype=np.float64)
        if s.ndim != 2 or s.shape[1] != 4:
            raise ValueError(f'states must have shape (B, 4), got {s.shape}')
        k = self.gain
        # elementwise products summed left to right: the same floats for any batch size
        u = -(k[0] * s[:, 0] + k[1] * s[:, 1] + k[2] * s[:, 2] + k[3] * s[:, 3])
        return u[:, None]

    def __repr__(self):
        return f'LinearFeedback({self.name!r}, {self.gain.tolist()})'


@dataclass
class FallsRow:
    """One row of Table 1: mean ticks upright (capped at the horizon) and the number of falls."""

    mean_rounds: float
    falls: int
    trials: int
    horizon: int


def _as_policy(spec, label):
    """(controllers, probabilities) from a gain, a controller or a (members, probabilities) pair."""
    if isinstance(spec, tuple) and len(spec) == 2 and not np.isscalar(spec[0]):
        members, probs = spec
        ctrls = [_as_controller(m, f'{label}[{i}]') for i, m in enumerate(members)]
        p = np.asarray(probs, dtype=np.float64)
        if p.shape != (len(ctrls),) or np.any(p < 0) or not np.isclose(p.sum(), 1.0):
            raise ValueError(f'{label}: probabilities must be a distribution over its {len(ctrls)} members')
        return ctrls, p
    return [_as_controller(spec, label)], np.ones(1)


def _as_controller(spec, label):
    if hasattr(spec, 'act'):
        return spec
    return LinearFeedback(label, spec)


def falls_table(rows, trials: int = 100, horizon: int = 500, seed: int = 0, plant: CartPole | None = None):
    """Table 1: how long the *nonlinear* cart-pole stays up under each gain or mixture.

    Parameters
    ----------
    rows : dict label -> spec, or a sequence of controllers
        A spec is a gain (4,), a controller, or ``(members, probabilities)`` for the i.i.d.
        per-tick mixture of the members (gains or controllers).
    trials : int
        Episodes per row; every row sees the same start states (common random numbers).
    horizon : int
        Ticks per episode (the paper: 500).
    seed : int
        Seed of the start states and of the controller selections
        (:class:`improper_mixer.streams.BlockStream` streams, as in the offline runner).
    plant : CartPole, optional
        Default ``CartPole()``.

    Returns
    -------
    dict label -> FallsRow
        ``mean_rounds`` is the mean number of ticks played (a fall on tick k counts k ticks,
        like gymnasium's episode length), ``falls`` the number of episodes that ended before
        the horizon.
    """
    from improper_mixer.rollout import rollout
    from improper_mixer.streams import PLANT, SELECTION, BlockStream

    if trials < 1 or horizon < 1:
        raise ValueError(f'trials and horizon must be positive, got {trials}, {horizon}')
    plant = CartPole() if plant is None else plant
    if not isinstance(rows, dict):
        rows = {c.name: c for c in rows}
    noise = BlockStream(seed, PLANT, plant.start_noise_dim + horizon * plant.step_noise_dim).blocks(np.arange(trials))
    unif = BlockStream(seed, SELECTION, horizon).blocks(np.arange(trials))
    out = {}
    for label, spec in rows.items():
        ctrls, p = _as_policy(spec, str(label))
        batch = rollout(plant, ctrls, np.broadcast_to(p, (trials, len(p))), horizon, 1.0, noise, unif)
        out[label] = FallsRow(float(batch.lengths.mean()), int(batch.terminated.sum()), trials, horizon)
    return out


# -- the plant's registry entry (improper_mixer.plants) --------------------------------------------
def build_plant(params: dict) -> CartPole:
    """The model for a ``plant`` node's parameters: ``force_mag``, ``reward``, ``cost_scale``."""
    kw = {k: params[k] for k in ('force_mag', 'reward', 'cost_scale') if k in params}
    return CartPole(**kw)


def build_controller(name: str, params: dict) -> LinearFeedback:
    """A ``linear_feedback`` controller node's gain: ``gain_mode`` (lqr | lqr_plus_delta |
    lqr_minus_delta | given), ``gain`` (given), ``delta`` (symmetric | asymmetric preset),
    ``delta_seed``, ``delta_scale``."""
    gain = cartpole_gain(params.get('gain_mode', 'lqr'), gain=params.get('gain'),
                         delta_seed=params.get('delta_seed'), delta_scale=params.get('delta_scale'),
                         delta=params.get('delta', 'symmetric'))
    return LinearFeedback(name, gain)


def falls_figures(experiment, probabilities, seed, *, falls_trials: int = 100, falls_horizon: int = 500,
                  **options) -> dict:
    """Table 1 for a mixture of the experiment's gains: falls and mean rounds of every base
    controller, of the mixture (``K_conv (learned)``) and of K_opt, plus the spectral radius and
    the Lyapunov exponent of each closed loop."""
    controllers = list(experiment.controllers)
    learned = np.asarray(probabilities, dtype=np.float64)
    rows = {c.name: c for c in controllers}
    rows['K_conv (learned)'] = (controllers, learned)
    if 'k_opt' not in rows:
        rows['k_opt (reference)'] = LinearFeedback('k_opt', cartpole_gain('lqr'))
    table = falls_table(rows, trials=falls_trials, horizon=falls_horizon, seed=seed, plant=experiment.plant)
    gains = [c.gain for c in controllers]
    out = {'trials': falls_trials, 'horizon': falls_horizon, 'rows': {}}
    for label, row in table.items():
        out['rows'][label] = {'mean_rounds': row.mean_rounds, 'falls': row.falls}
    out['spectral_radius'] = {c.name: spectral_radius(c.gain) for c in controllers}
    out['lyapunov_exponent'] = {c.name: lyapunov_exponent([c.gain], [1.0]) for c in controllers}
    out['lyapunov_exponent']['K_conv (learned)'] = lyapunov_exponent(gains, learned)
    out['gains'] = {c.name: c.gain.tolist() for c in controllers}
    return {'falls_table': out}


def _sample_states(rng, n, plant):
    """States around upright, within the termination bounds (x, theta) and typical rates."""
    scale = np.array([X_THRESHOLD, 1.0, THETA_THRESHOLD, 1.0])
    return rng.uniform(-1.0, 1.0, size=(n, 4)) * scale


def _example_controllers():
    return [build_controller('k_minus', {'gain_mode': 'lqr_minus_delta'}),
            build_controller('k_given', {'gain_mode': 'given', 'gain': [0.3, -1.7, 25.1, 4.9]})]


def _plant_entry():
    from improper_mixer.plants import ControllerKind, PlantSpec
    from improper_mixer.plants import NodeParameter as P
    linear_feedback = ControllerKind(
        'linear_feedback', build_controller, 'linear_feedback_controller', 'geometry_msgs/msg/WrenchStamped',
        interleaved_state=True, state_dim=lambda params: 4,
        defaults={'gain_mode': 'lqr', 'delta': 'symmetric', 'gain': None, 'delta_seed': None, 'delta_scale': None},
        examples=_example_controllers,
        parameters={'gain_mode': P(f'the feedback gain: one of {", ".join(GAIN_MODES)} (u = -K x)'),
                    'delta': P(f'preset of Delta for the lqr_plus/minus_delta modes: one of {", ".join(_DELTA_PRESETS)}'),
                    'gain': P("gain_mode given: K, 4 numbers", type='double_array'),
                    'delta_seed': P('seed of Delta = delta_scale * N(0, 0.1^2)^4 (unset: the preset\'s)',
                                    type='integer', range=(0, 1 << 31)),
                    'delta_scale': P("scale of Delta (unset: the preset's)", type='double')})
    return PlantSpec('cartpole', build_plant, TAU, 'cartpole_sim', 'geometry_msgs/msg/WrenchStamped',
                     (linear_feedback,), interleaved_state=True,
                     joint_names=lambda n: ['cart', 'pole'], figures=falls_figures,
                     sample_states=_sample_states,
                     defaults={'force_mag': FORCE_MAG, 'reward': 'quadratic', 'cost_scale': DEFAULT_COST_SCALE},
                     parameters={'force_mag': P('commands are clipped to +-force_mag newtons (> 0)',
                                                range=(0.0, float('inf'))),
                                 'reward': P(f'per-tick reward: one of {", ".join(_REWARDS)}'),
                                 'cost_scale': P('the stage cost that maps to reward 0 (> 0)',
                                                 range=(0.0, float('inf')))})


#: This plant's entry in :mod:`improper_mixer.plants` (state: JointState name=[cart, pole],
#: position=[x, theta], velocity=[x_dot, theta_dot]; command: WrenchStamped force.x in N).
PLANT = _plant_entry()
