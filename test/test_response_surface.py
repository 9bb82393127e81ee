"""Tests of the mixture response-surface learner (``response-surface``, the default estimator).

Exact references: on a random 7-state MDP with 3 controllers and T = 2 ticks per episode the value
of a mixture is exactly quadratic in p, V_2(p) = mu . r_p + gamma mu . P_p r_p (the controller of
each tick is drawn afresh), so Scheffé's quadratic is the true model there (also on a 2-tick MDP
built to have an interior optimum, p = 0.75); the paper's chain (gamma 0.9, T = 30) for convergence. Statistics use fixed seeds and state their tolerance
(4 standard errors of a mean of independent estimates).
"""
from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from improper_mixer import estimators as est
from improper_mixer.config import MIXER_DEFAULTS, learner_settings
from improper_mixer.exact import TabularController, best_mixture, value
from improper_mixer.learners import LearnerSettings, ResponseSurface, make_learner
from improper_mixer.plant import noise_stride
from improper_mixer.rollout import OfflineRunner, rollout
from improper_mixer.streams import PLANT, SELECTION, BlockStream
from mdp_helpers import random_mdp
from sim_nodes.finite_mdps import chain_controllers, chain_mdp


def two_tick_problem():
    mdp, K = random_mdp(7, 4, 3, 3, gamma=0.5)
    controllers = [TabularController(f'K{m}', K[m]) for m in range(3)]
    return mdp, K, controllers


def two_tick_value(mdp, K, p):
    """E[r_0 + gamma r_1] of the mixture p (M,): quadratic in p."""
    pi = np.einsum('m,msa->sa', p, K)
    r_p = np.einsum('sa,sa->s', pi, mdp.r)
    p_p = np.einsum('sa,sat->st', pi, mdp.P)
    return float(mdp.mu @ r_p + mdp.gamma * mdp.mu @ p_p @ r_p)


def play(mdp, controllers, mixtures, T, seed):
    n = len(mixtures)
    keys = np.arange(n)
    sel = BlockStream(seed, SELECTION, T).blocks(keys)
    pn = BlockStream(seed, PLANT, noise_stride(mdp, T)).blocks(keys)
    return rollout(mdp, controllers, np.asarray(mixtures), T, mdp.gamma, pn, sel)


# -- the pieces ---------------------------------------------------------------------------------------

@pytest.mark.parametrize('m', [1, 2, 3, 5])
def test_the_lattice_identifies_the_quadratic(m):
    lattice = est.simplex_lattice(m)
    x = est.scheffe_features(lattice)
    assert lattice.shape == (m * (m + 1) // 2, m) and np.allclose(lattice.sum(axis=1), 1.0)
    assert x.shape == (len(lattice), len(lattice)) and np.linalg.matrix_rank(x) == len(lattice)
    # any quadratic of p on the simplex is a Scheffé polynomial: c + a.p + p^T B p with sum p = 1
    rng = np.random.default_rng(m)
    c, a, bmat = rng.standard_normal(), rng.standard_normal(m), rng.standard_normal((m, m))
    pts = rng.dirichlet(np.ones(m), 20)
    truth = c + pts @ a + np.einsum('ni,ij,nj->n', pts, bmat, pts)
    coef = np.linalg.solve(x, c + lattice @ a + np.einsum('ni,ij,nj->n', lattice, bmat, lattice))
    np.testing.assert_allclose(est.scheffe_features(pts) @ coef, truth, rtol=1e-10, atol=1e-10)
    b, q = est.quadratic_form(coef, m)
    np.testing.assert_allclose(pts @ b + 0.5 * np.einsum('ni,ij,nj->n', pts, q, pts), truth, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize('seed', range(6))
def test_maximise_on_simplex_matches_a_grid_search(seed):
    """Indefinite quadratics on the 3-simplex: the face enumeration finds the grid's maximum (or better)."""
    rng = np.random.default_rng(seed)
    b = rng.standard_normal(3)
    q = rng.standard_normal((3, 3)) * 3
    q = q + q.T
    g = np.linspace(0, 1, 201)
    p1, p2 = np.meshgrid(g, g)
    keep = p1 + p2 <= 1 + 1e-12
    grid = np.stack([p1[keep], p2[keep], np.clip(1 - p1[keep] - p2[keep], 0, 1)], axis=1)
    vals = grid @ b + 0.5 * np.einsum('ni,ij,nj->n', grid, q, grid)
    best = est.maximise_on_simplex(b, q)
    assert np.all(best >= 0) and np.isclose(best.sum(), 1.0)
    v = best @ b + 0.5 * best @ q @ best
    assert v >= vals.max() - 1e-12
    assert v <= vals.max() + 1e-3  # and it is a point of the simplex the grid nearly reaches


def test_projected_ascent_fallback_agrees_on_a_concave_quadratic():
    rng = np.random.default_rng(2)
    a = rng.standard_normal((4, 4))
    q = -(a @ a.T) - np.eye(4)
    b = rng.standard_normal(4) * 3
    exact = est.maximise_on_simplex(b, q)
    ascent = est.maximise_on_simplex(b, q, max_faces_dim=0)
    np.testing.assert_allclose(ascent, exact, atol=1e-6)
    np.testing.assert_allclose(est.project_to_simplex(np.array([0.2, 0.5, 0.9])), [0.0, 0.3, 0.7], atol=1e-12)


def test_fitted_surface_is_unbiased_where_the_value_is_quadratic():
    """T = 2: the FGLS fit of episode returns at the lattice (40 passes) is unbiased for the exact
    Scheffé coefficients of V_2, and its stated covariance matches the spread of the fits."""
    mdp, K, controllers = two_tick_problem()
    lattice = est.simplex_lattice(3)
    truth = np.linalg.solve(est.scheffe_features(lattice), [two_tick_value(mdp, K, p) for p in lattice])
    passes, n_fits = 40, 150
    mixtures = np.tile(lattice, (passes, 1))
    fits, variances = [], []
    for seed in range(n_fits):
        batch = play(mdp, controllers, mixtures, 2, seed)
        coef, cov = est.fit_response_surface(mixtures, batch.returns)
        fits.append(coef)
        variances.append(np.diag(cov))
    fits = np.array(fits)
    mean, se = fits.mean(axis=0), fits.std(axis=0, ddof=1) / np.sqrt(n_fits)
    print(f'\nfit {np.round(mean, 4)} +- {np.round(se, 4)} vs exact {np.round(truth, 4)}')
    assert np.all(np.abs(mean - truth) <= 4 * se)
    stated, seen = np.mean(variances, axis=0), fits.var(axis=0, ddof=1)
    print(f'stated / observed variance of the coefficients {np.round(stated / seen, 2)}')
    assert np.all((stated / seen > 0.6) & (stated / seen < 1.6))


# -- the learner ----------------------------------------------------------------------------------

def test_plans_follow_the_design_and_the_recommendation_starts_at_theta0():
    lr = ResponseSurface(3, theta0=np.log([0.6, 0.3, 0.1]))
    np.testing.assert_allclose(lr.probabilities, [0.6, 0.3, 0.1])
    lattice = est.simplex_lattice(3)
    seen = []
    for j in range(6):
        plan = lr.ask()
        seen.append(plan.probabilities)
        lr.tell([float(-j) if j != 2 else 5.0])  # controller 3 alone is the best of the vertices
        if j == 2:
            np.testing.assert_array_equal(lr.probabilities, [0.0, 0.0, 1.0])
    np.testing.assert_array_equal(np.array(seen), lattice)  # pass 0: the whole lattice, vertices first
    # pass 1: the whole lattice again, then the lattice shrunk around the recommendation
    plans = []
    for _ in range(12):
        plans.append(lr.ask().probabilities)
        lr.tell([0.0])
    c = lr.history[11].probabilities  # refitted when the pass's whole lattice was played
    np.testing.assert_allclose(np.array(plans[:6]), lattice)
    np.testing.assert_allclose(np.array(plans[6:]), c + 0.5 * (lattice - c))
    assert lr.episodes_per_update == 1 and np.all(np.isfinite(lr.theta))


def alternation_problem():
    """A 2-tick MDP whose best mixture is interior: from s0, A pays 1 and goes to s1, B pays 0 and
    goes to s2; then B pays 2 in s1 and A pays 2 in s2 (nothing otherwise). With gamma 0.5,
    V_2(p) = p + 4 gamma p (1 - p) = 3p - 2p^2 for p = P(A): maximal at p = 0.75 (V = 1.125
    against 1 for A alone and 0 for B alone)."""
    from improper_mixer.exact import FiniteMDP
    P = np.zeros((3, 2, 3))
    P[0, 0, 1] = P[0, 1, 2] = 1.0
    P[1, :, 1] = P[2, :, 2] = 1.0
    r = np.array([[1.0, 0.0], [0.0, 2.0], [2.0, 0.0]])
    mdp = FiniteMDP(P, r, np.array([1.0, 0.0, 0.0]), 0.5)
    K = np.zeros((2, 3, 2))
    K[0, :, 0] = K[1, :, 1] = 1.0
    return mdp, K, [TabularController(n, K[m]) for m, n in enumerate('AB')]


def test_interior_optimum_of_a_quadratic_value_is_found():
    """Where the true V is quadratic with an interior maximum the recommendation converges to it."""
    mdp, K, controllers = alternation_problem()
    for p in (0.0, 0.3, 0.75, 1.0):
        assert np.isclose(two_tick_value(mdp, K, np.array([p, 1 - p])), 3 * p - 2 * p * p)
    learners = [make_learner(2, 'response-surface', gamma=0.5, trial=t) for t in range(4)]
    runner = OfflineRunner(mdp, controllers, 2, 0.5, seed=3, n_trials=4)
    while runner.episodes_done.min() < 1500:
        runner.iterate(learners)
    learned = np.array([lr.probabilities[0] for lr in learners])
    print(f'\nP(A) learned {np.round(learned, 3)} (optimum 0.75)')
    assert np.all(np.abs(learned - 0.75) <= 0.05)


def test_default_reaches_and_holds_the_chain_optimum():
    """Chain MDP from p0 = (0.9, 0.1) with the default settings, 6 trials of 12,000 plant ticks:
    from tick 3,000 on every recommended mixture is within 1% of V* (the bench's target)."""
    mdp = chain_mdp(0.9)
    K, controllers = chain_controllers()
    _, v_star = best_mixture(mdp, K)
    trials = 6
    learners = [LearnerSettings(theta0=tuple(np.log([0.9, 0.1]))).build(2, trial=t) for t in range(trials)]
    assert all(isinstance(lr, ResponseSurface) for lr in learners)  # the default estimator
    runner = OfflineRunner(mdp, controllers, 30, 0.9, seed=0, n_trials=trials)
    worst = 0.0
    while runner.env_steps_per_trial.min() < 12_000:
        runner.iterate(learners)
        if runner.env_steps_per_trial.min() >= 3_000 and learners[0].iteration % 5 == 0:
            gaps = [(v_star - value(mdp, K, probabilities=lr.probabilities)) / v_star for lr in learners]
            worst = max(worst, max(gaps))
    print(f'\nchain: final mixtures {[round(float(lr.probabilities[0]), 3) for lr in learners]}, worst gap {worst:.4f}')
    assert worst <= 0.01


def test_a_corner_optimum_stays_at_its_corner():
    """A bandit over three controllers (V linear in p, best controller K2): after 200 episodes each
    trial recommends K2 alone, and keeps recommending it."""
    from test_learners import BernoulliBandit
    means = np.array([0.9, 0.5, 0.2])
    kk = np.array([[0.1, 0.8, 0.1], [0.1, 0.1, 0.8], [0.8, 0.1, 0.1]])  # mean rewards 0.51, 0.30, 0.79
    controllers = [TabularController(f'K{m}', kk[m][None]) for m in range(3)]
    runner = OfflineRunner(BernoulliBandit(means), controllers, 5, 0.9, seed=7, n_trials=4)
    learners = [make_learner(3, 'response-surface', seed=7, trial=t, theta0=0.0) for t in range(4)]
    later = []
    while runner.episodes_done.min() < 600:
        runner.iterate(learners)
        if runner.episodes_done.min() >= 200:
            later.append([lr.probabilities[2] for lr in learners])
    print(f'\nprobability of the best controller from episode 200 on: min {np.min(later):.3f}')
    assert np.min(later) == 1.0


def test_masked_ticks_record_the_mixture_really_drawn():
    lr = ResponseSurface(2, theta0=0.0)
    for _ in range(2):  # the two controllers alone
        lr.ask()
        lr.tell([1.0])
    assert lr.ask().probabilities.tolist() == [0.5, 0.5]
    avail = np.ones((4, 2), dtype=bool)
    avail[:2, 0] = False  # the first two ticks could only draw controller 1
    lr.tell([1.0], selections=[[1, 1, 0, 1]], rewards=[[1.0, 0, 0, 0]], available=avail)
    np.testing.assert_allclose(lr.mixtures[-1], [0.25, 0.75])
    # a tick where nothing the plan can draw is available does not count
    lr.ask()
    avail = np.ones((3, 2), dtype=bool)
    avail[0, 0] = False
    lr.tell([1.0], selections=[[1, 0, 0]], rewards=[[1.0, 0, 0]], available=avail)
    np.testing.assert_allclose(lr.mixtures[-1], [1.0, 0.0])


def test_checkpoint_round_trip_and_mid_pass_resume():
    rng = np.random.default_rng(0)
    lr = make_learner(3, 'response-surface', seed=1)
    for _ in range(13):
        lr.ask()
        lr.tell([float(rng.standard_normal())])
    first = lr.ask()
    state = json.loads(json.dumps(lr.state_dict()))
    resumed = make_learner(3, 'response-surface', seed=9)
    resumed.load_state_dict(state)
    again = resumed.ask()
    assert first.noise_key == again.noise_key and first.probabilities.tobytes() == again.probabilities.tobytes()
    for _ in range(20):
        ret = [float(rng.standard_normal())]
        a, b = lr.tell(ret), resumed.tell(ret)
        assert a.probabilities.tobytes() == b.probabilities.tobytes()
        lr.ask()
        resumed.ask()
    assert lr.probabilities.tobytes() == resumed.probabilities.tobytes()
    bad = copy.deepcopy(state)
    bad['params']['returns'] = bad['params']['returns'][:-1]
    with pytest.raises(ValueError, match='do not match'):
        make_learner(3, 'response-surface').load_state_dict(bad)


def test_memory_bounds_the_kept_episodes():
    lr = make_learner(2, 'response-surface', surface_memory=10)
    for j in range(25):
        lr.ask()
        lr.tell([float(j % 3)])
    assert len(lr.mixtures) == len(lr.returns) == 10 and lr.returns[-1] == 24 % 3


def test_settings_are_validated_and_reach_the_mixer_parameters():
    for kw, word in [({'surface_radius': 0.0}, 'radius'), ({'surface_radius': 1.5}, 'radius'),
                     ({'surface_confidence': -1.0}, 'confidence'), ({'surface_memory': 2}, 'memory'),
                     ({'surface_memory': 2.5}, 'memory')]:
        with pytest.raises(ValueError, match=word):
            make_learner(3, 'response-surface', **kw)
    assert MIXER_DEFAULTS['estimator'] == 'response-surface'
    s = learner_settings({'surface_radius': 0.3, 'surface_confidence': 1.0, 'surface_memory': 50})
    lr = s.build(2)
    assert (lr.radius, lr.confidence, lr.memory) == (0.3, 1.0, 50)
    with pytest.raises(ValueError, match="'surface_radius'"):
        learner_settings({'surface_radius': 2.0})
    with pytest.raises(ValueError, match="'surface_memory'"):
        learner_settings({'surface_memory': 0})


def test_a_fit_that_overflows_is_refused_and_the_learner_kept():
    from improper_mixer.learners import DivergenceError
    lr = make_learner(2, 'response-surface')
    for ret in (1.0, 2.0):
        lr.ask()
        lr.tell([ret])
    before = json.dumps(lr.state_dict())
    lr.ask()
    with pytest.raises(DivergenceError, match='not finite'):
        lr.tell([1e308])  # the fit squares the returns: not finite
    assert json.dumps(lr.state_dict()) == before and np.all(np.isfinite(lr.probabilities))
    rec = lr.tell([3.0])  # the same episode told again, with a return that fits
    assert rec is not None and lr.iteration == 3 and len(lr.returns) == 3
