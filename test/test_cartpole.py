"""Cart-pole plant: gymnasium parity, linearisation, gains, the paper's Delta and Table 1."""
from __future__ import annotations

import warnings

import numpy as np
import pytest

from improper_mixer.plant import BatchPlant, Controller
from improper_mixer.rollout import rollout
from sim_nodes import cartpole as cp
from sim_nodes.cartpole import (CartPole, LinearFeedback, cartpole_gain, delta_matrix, falls_table,
                                linearization, lqr_gain, lyapunov_exponent, spectral_radius)

K_OPT = lqr_gain()
DELTA = delta_matrix(cp.SYMMETRIC_DELTA_SEED, cp.SYMMETRIC_DELTA_SCALE)


def test_protocols():
    plant = CartPole()
    assert isinstance(plant, BatchPlant)
    assert isinstance(LinearFeedback('k', K_OPT), Controller)
    assert (plant.state_dim, plant.action_dim, plant.start_noise_dim, plant.step_noise_dim) == (4, 1, 4, 0)
    assert tuple(plant.state_names) == ('x', 'x_dot', 'theta', 'theta_dot')
    assert np.array_equal(plant.neutral_action, [0.0])


def test_gymnasium_constants():
    gym = pytest.importorskip('gymnasium')
    env = gym.make('CartPole-v1').unwrapped
    for name in ('gravity', 'masscart', 'masspole', 'total_mass', 'length', 'polemass_length', 'tau',
                 'theta_threshold_radians', 'x_threshold'):
        assert getattr(CartPole, name) == getattr(env, name), name
    assert CartPole().force_mag == env.force_mag
    assert env.kinematics_integrator == 'euler'


@pytest.mark.parametrize('gain_name', ['k_opt', 'k_plus', 'k_minus', 'saturating'])
def test_gymnasium_parity(gain_name):
    """Same start state, same forces: states equal to 1e-12 and the same termination step."""
    gym = pytest.importorskip('gymnasium')
    gains = {'k_opt': K_OPT, 'k_plus': K_OPT + DELTA, 'k_minus': K_OPT - DELTA,
             'saturating': 30.0 * K_OPT}  # |u| > force_mag at the start: exercises the clipping
    ctrl = LinearFeedback(gain_name, gains[gain_name])
    env = gym.make('CartPole-v1').unwrapped
    env.reset(seed=0)
    plant = CartPole(reward='alive')
    rng = np.random.default_rng(7)
    states = plant.reset(rng.random((1, 4)))
    env.state = states[0].copy()
    ours_end = gym_end = None
    clipped = False
    for t in range(400):
        u = float(np.clip(ctrl.act(states)[0, 0], -plant.force_mag, plant.force_mag))
        clipped |= abs(ctrl.act(states)[0, 0]) > plant.force_mag
        env.force_mag = abs(u)
        _, g_reward, g_term, _, _ = env.step(1 if u > 0 else 0)
        states, reward, term = plant.step(ctrl.act(states))
        np.testing.assert_allclose(states[0], env.state, rtol=0, atol=1e-12)
        assert reward[0] == g_reward == 1.0
        if g_term:
            gym_end = t
        if term[0]:
            ours_end = t
        if g_term or term[0]:
            break
    assert ours_end == gym_end
    if gain_name in ('k_plus', 'k_minus'):
        assert ours_end is not None  # the unstable gains fall in this run: termination is compared
    if gain_name == 'saturating':
        assert clipped


def test_linearization_matches_finite_differences():
    A, B = linearization()
    Ac, Bc = linearization(discrete=False)
    np.testing.assert_array_equal(A, np.eye(4) + cp.TAU * Ac)
    np.testing.assert_array_equal(B, cp.TAU * Bc)
    plant = CartPole()
    eps = 1e-6

    def step(x, u):
        plant.reset_to(x[None])
        return plant.step(np.array([[u]]))[0][0]

    fd_a = np.stack([(step(eps * e, 0.0) - step(-eps * e, 0.0)) / (2 * eps) for e in np.eye(4)], axis=1)
    fd_b = (step(np.zeros(4), eps) - step(np.zeros(4), -eps)) / (2 * eps)
    np.testing.assert_allclose(fd_a, A, rtol=0, atol=1e-8)
    np.testing.assert_allclose(fd_b, B[:, 0], rtol=0, atol=1e-10)
    # and not the paper's A_open: its x_acc entry has the opposite sign
    assert Ac[1, 2] < 0 < Ac[3, 2]


def test_k_opt_solves_the_riccati_equation_and_stabilises():
    A, B = linearization()
    # independent check: value iteration of the Riccati recursion to its fixed point
    P = np.eye(4)
    for _ in range(20000):
        K = np.linalg.solve(1.0 + B.T @ P @ B, B.T @ P @ A)
        P = np.eye(4) + A.T @ P @ (A - B @ K)
    np.testing.assert_allclose(K[0], K_OPT, rtol=1e-6)
    assert spectral_radius(K_OPT) < 0.99
    # a different weight gives a different gain
    assert not np.allclose(lqr_gain(R=10.0), K_OPT)


def test_symmetric_delta_corners_unstable_mixture_stable():
    assert spectral_radius(K_OPT + DELTA) > 1.01
    assert spectral_radius(K_OPT - DELTA) > 1.01
    lam = lyapunov_exponent([K_OPT + DELTA, K_OPT - DELTA], [0.5, 0.5], steps=5000, seed=1)
    assert lam < -0.01
    # the exponent of a single stable gain is log of its spectral radius (sanity of the estimator)
    lam_opt = lyapunov_exponent([K_OPT], [1.0], steps=5000, seed=1)
    assert lam_opt == pytest.approx(np.log(spectral_radius(K_OPT)), abs=1e-3)
    # a corner alone has a positive exponent
    assert lyapunov_exponent([K_OPT + DELTA], [1.0], steps=5000, seed=1) > 0


def test_falls_table_nonlinear():
    rows = {'plus': K_OPT + DELTA, 'minus': K_OPT - DELTA, 'mix': ([K_OPT + DELTA, K_OPT - DELTA], [0.5, 0.5]),
            'opt': LinearFeedback('opt', K_OPT)}
    table = falls_table(rows, trials=30, horizon=500, seed=3)
    assert table['plus'].falls >= 25 and table['minus'].falls >= 25
    assert table['plus'].mean_rounds < 350 and table['minus'].mean_rounds < 350
    assert table['mix'].falls == 0 and table['mix'].mean_rounds == 500
    assert table['opt'].falls == 0


def test_asymmetric_preset_is_worse_than_k_opt():
    k_plus = cartpole_gain('lqr_plus_delta', delta='asymmetric')
    assert spectral_radius(k_plus) > 1.0 > spectral_radius(K_OPT)
    table = falls_table({'opt': K_OPT, 'plus': k_plus}, trials=20, horizon=500, seed=0)
    assert table['opt'].falls == 0 and table['plus'].falls >= 15


def _values(gains, weights, horizon=200, gamma=0.99, n=200, seed=5):
    rng = np.random.default_rng(seed)
    noise, unif = rng.random((n, 4)), rng.random((n, horizon))
    ctrls = [LinearFeedback(f'k{i}', g) for i, g in enumerate(gains)]
    return np.array([rollout(CartPole(), ctrls, np.broadcast_to([w, 1 - w], (n, 2)), horizon, gamma,
                             noise, unif).returns.mean() for w in weights])


def test_default_reward_prefers_the_right_mixtures():
    """lt = 200, gamma = 0.99: the symmetric pair peaks inside, the asymmetric one at K_opt."""
    v = _values([K_OPT + DELTA, K_OPT - DELTA], [0.0, 0.5, 1.0])
    assert v[1] > v[0] + 5 and v[1] > v[2] + 2
    v = _values([K_OPT, K_OPT + DELTA], [0.0, 0.5, 1.0])
    assert v[2] > v[1] > v[0]


def test_determinism_and_batch_independence():
    ctrl = LinearFeedback('k', K_OPT + DELTA)
    rng = np.random.default_rng(11)
    noise = rng.random((1000, 4))
    runs = []
    for _ in range(2):
        p = CartPole()
        s = p.reset(noise)
        traj = [s]
        for _ in range(250):
            s, r, d = p.step(ctrl.act(s))
            traj.append(s)
        runs.append(np.stack(traj))
    assert np.array_equal(runs[0], runs[1])
    rows = [0, 7, 499, 998, 999]
    for i in rows:
        p = CartPole()
        s = p.reset(noise[i:i + 1])
        for t in range(250):
            s, _, _ = p.step(ctrl.act(s))
            assert np.array_equal(s[0], runs[0][t + 1, i])


def test_linear_feedback_bit_identical_across_batch_sizes():
    ctrl = LinearFeedback('k', K_OPT - DELTA)
    x = np.random.default_rng(2).normal(size=(1000, 4))
    full = ctrl.act(x)
    assert full.shape == (1000, 1)
    for i in (0, 1, 500, 999):
        assert ctrl.act(x[i:i + 1])[0, 0] == full[i, 0]
    np.testing.assert_allclose(full[:, 0], -x @ (K_OPT - DELTA), rtol=1e-12, atol=1e-12)


def test_terminated_envs_are_frozen():
    plant = CartPole(reward='alive')
    s = plant.reset_to([[0, 0, 0.2, 1.0], [0, 0, 0, 0], [2.39, 5.0, 0, 0]])
    s, r, d = plant.step(np.zeros((3, 1)))
    assert d.tolist() == [True, False, True]
    assert np.array_equal(r, [1.0, 1.0, 1.0])  # the terminating step still earns its reward
    frozen = s.copy()
    with warnings.catch_warnings():
        warnings.simplefilter('error')  # no overflow / invalid-value warnings
        for _ in range(2000):
            s, r, d = plant.step(np.full((3, 1), 1e300))
    assert np.array_equal(s[[0, 2]], frozen[[0, 2]])
    assert np.all(r[[0, 2]] == 0.0) and np.all(d[[0, 2]])
    assert np.all(np.isfinite(s))


def test_force_is_clipped():
    a, b = CartPole(), CartPole()
    x = [[0.01, 0.0, 0.02, 0.0]]
    a.reset_to(x)
    b.reset_to(x)
    assert np.array_equal(a.step(np.array([[1e6]]))[0], b.step(np.array([[10.0]]))[0])
    weak = CartPole(force_mag=2.0)
    weak.reset_to(x)
    b.reset_to(x)
    assert np.array_equal(weak.step(np.array([[5.0]]))[0], b.step(np.array([[2.0]]))[0])


def test_rewards():
    x = np.array([[0.1, -0.2, 0.05, 0.3]])
    plant = CartPole(cost_scale=10.0)
    plant.reset_to(x)
    _, r, _ = plant.step(np.array([[2.0]]))
    assert r[0] == pytest.approx(1.0 - (np.sum(x ** 2) + 4.0) / 10.0, abs=1e-15)
    q = np.diag([1.0, 0.0, 100.0, 0.0])
    plant = CartPole(Q=q, R=0.5, cost_scale=3.0)
    plant.reset_to(x)
    _, r, _ = plant.step(np.array([[20.0]]))  # clipped to 10 N: cost 0.01 + 0.25 + 50 > 3
    assert r[0] == 0.0
    alive = CartPole(reward='alive')
    alive.reset(np.full((2, 4), 0.5))
    assert np.array_equal(alive.step(np.zeros((2, 1)))[1], [1.0, 1.0])
    start = CartPole().reset(np.array([[0.0, 0.25, 0.5, 0.999]]))
    np.testing.assert_allclose(start[0], [-0.05, -0.025, 0.0, 0.0499], atol=1e-15)


def test_cartpole_gain_modes_and_errors():
    np.testing.assert_array_equal(cartpole_gain('lqr'), K_OPT)
    np.testing.assert_array_equal(cartpole_gain('lqr_plus_delta'), K_OPT + DELTA)
    np.testing.assert_array_equal(cartpole_gain('lqr_minus_delta'), K_OPT - DELTA)
    d = delta_matrix(4, 2.0)
    np.testing.assert_array_equal(d, 2.0 * np.random.default_rng(4).normal(0.0, 0.1, 4))
    np.testing.assert_array_equal(cartpole_gain('lqr_plus_delta', delta_seed=4, delta_scale=2.0), K_OPT + d)
    np.testing.assert_array_equal(cartpole_gain('given', gain=[1, 2, 3, 4]), [1.0, 2.0, 3.0, 4.0])
    with pytest.raises(ValueError, match='gain mode'):
        cartpole_gain('lqg')
    with pytest.raises(ValueError, match='needs a gain'):
        cartpole_gain('given')
    with pytest.raises(ValueError, match='only accepted'):
        cartpole_gain('lqr', gain=[1, 2, 3, 4])
    with pytest.raises(ValueError, match='delta preset'):
        cartpole_gain('lqr_plus_delta', delta='sideways')
    with pytest.raises(ValueError):
        LinearFeedback('k', [1, 2, 3])
    with pytest.raises(ValueError):
        CartPole(reward='upright')
    with pytest.raises(ValueError, match='actions must have shape'):
        p = CartPole()
        p.reset(np.zeros((2, 4)))
        p.step(np.zeros((2, 2)))
