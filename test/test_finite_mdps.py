"""The paper's two finite MDPs (sim_nodes.finite_mdps) against exact evaluation.

Non-concavity MDP (Appendix C): the reward r is earned on the transition s_2 -> s_4, one tick after
the start, so with V = E sum_t gamma^t r_t every value of the appendix appears multiplied by gamma.

Chain MDP (Sec. 6): under our reading (``left`` advances, ``right`` steps back) the paper's stated
closed forms do not match exact evaluation; the tests pin our closed form and document the gap.
"""
from __future__ import annotations

import numpy as np
import pytest

from improper_mixer.exact import best_mixture, value, value_and_gradient
from sim_nodes.finite_mdps import (chain_controllers, chain_mdp, chain_value_closed_form,
                                   nonconcavity_controllers, nonconcavity_mdp, paper_chain_values)

GAMMAS = [0.3, 0.5, 0.8, 0.9, 0.95, 0.99]


# -- non-concavity (Lemma C.1) ----------------------------------------------------------------------

@pytest.mark.parametrize('r,gamma', [(1.0, 0.9), (2.5, 0.5), (1.0, 0.99)])
def test_nonconcavity_values_direct_parameterisation(r, gamma):
    mdp = nonconcavity_mdp(r=r, gamma=gamma)
    K, _ = nonconcavity_controllers()
    v1 = value(mdp, K, probabilities=[1, 0])
    v2 = value(mdp, K, probabilities=[0, 1])
    vmix = value(mdp, K, probabilities=[0.5, 0.5])
    # V / gamma = r/16, 9r/16, r/4 as in the appendix (the extra gamma: reward at tick 1)
    assert v1 / gamma == pytest.approx(r / 16, rel=1e-12)
    assert v2 / gamma == pytest.approx(9 * r / 16, rel=1e-12)
    assert vmix / gamma == pytest.approx(r / 4, rel=1e-12)
    # the chord lies above the midpoint: 10 r / 32 > r / 4 (times gamma)
    assert (v1 + v2) / 2 == pytest.approx(10 * r * gamma / 32, rel=1e-12)
    assert (v1 + v2) / 2 > vmix + 0.05 * r * gamma


def test_nonconcavity_value_is_gamma_times_the_product_formula():
    # V(s_1) = gamma * pi(right | s_1) * pi(up | s_2) * r for any mixture
    r, gamma = 3.0, 0.7
    mdp = nonconcavity_mdp(r=r, gamma=gamma)
    K, _ = nonconcavity_controllers()
    for p1 in np.linspace(0, 1, 11):
        pi = p1 * K[0] + (1 - p1) * K[1]
        assert value(mdp, K, probabilities=[p1, 1 - p1]) == pytest.approx(gamma * pi[0, 0] * pi[1, 1] * r, rel=1e-12)


@pytest.mark.parametrize('eps', [0.01, 0.1, 0.3, 0.49, 0.7, 0.95])
def test_nonconcavity_softmax_note(eps):
    """Note C.1: theta1 = (log(1-eps), log eps), theta2 = (log eps, log(1-eps)).

    Our MDP gives exactly gamma (1/4 + eps/2)^2 r, gamma (3/4 - eps/2)^2 r and gamma r/4 at the
    midpoint, and the chord-above-midpoint inequality holds for every eps != 1/2.
    """
    r, gamma = 1.0, 0.9
    mdp = nonconcavity_mdp(r=r, gamma=gamma)
    K, _ = nonconcavity_controllers()
    th1 = np.log([1 - eps, eps])
    th2 = np.log([eps, 1 - eps])
    v1, v2 = value(mdp, K, th1), value(mdp, K, th2)
    vmid = value(mdp, K, (th1 + th2) / 2)
    assert v1 == pytest.approx(gamma * (0.25 + eps / 2) ** 2 * r, rel=1e-12)
    assert v2 == pytest.approx(gamma * (0.75 - eps / 2) ** 2 * r, rel=1e-12)
    assert vmid == pytest.approx(gamma * r / 4, rel=1e-12)
    # (a^2 + b^2)/2 - 1/4 = (a - b)^2 / 4 with a + b = 1: the exact size of the gap
    gap = (v1 + v2) / 2 - vmid
    assert gap == pytest.approx(gamma * r * (0.5 - eps) ** 2 / 4, rel=1e-9)
    assert gap > 0  # theta -> V(theta) is not concave


def test_nonconcavity_along_a_line_in_theta():
    """Along the segment theta1 -> theta2 (eps = 0.1) V is S-shaped: convex on the first part,
    with the midpoint below the chord."""
    mdp = nonconcavity_mdp()
    K, _ = nonconcavity_controllers()
    th1, th2 = np.log([0.9, 0.1]), np.log([0.1, 0.9])
    ts = np.linspace(0, 1, 41)
    vals = np.array([value(mdp, K, th1 + t * (th2 - th1)) for t in ts])
    chord = vals[0] + ts * (vals[-1] - vals[0])
    assert vals[20] < chord[20] - 0.01                # midpoint below the chord
    second = vals[2:] - 2 * vals[1:-1] + vals[:-2]
    assert np.all(second[:10] > 0)                     # convex on the first quarter: not concave


# -- chain MDP --------------------------------------------------------------------------------------

@pytest.mark.parametrize('gamma', GAMMAS)
def test_chain_closed_form_matches_exact_evaluation(gamma):
    mdp = chain_mdp(gamma)
    K, _ = chain_controllers()
    for p1 in np.linspace(0, 1, 21):
        exact = value(mdp, K, probabilities=[p1, 1 - p1])
        assert chain_value_closed_form(p1, gamma) == pytest.approx(exact, rel=1e-11, abs=1e-300)


def test_chain_structure():
    gamma = 0.9
    mdp = chain_mdp(gamma)
    K, controllers = chain_controllers()
    assert mdp.n_states == 10 and mdp.n_actions == 2 and mdp.terminal.tolist() == [False] * 9 + [True]
    # K1 hesitates at s_5, K2 at s_6, both go left everywhere else (and nowhere at s_10)
    np.testing.assert_allclose(K[0, :, 0], [1, 1, 1, 1, 0.1, 1, 1, 1, 1, 0])
    np.testing.assert_allclose(K[1, :, 0], [1, 1, 1, 1, 1, 0.1, 1, 1, 1, 0])
    assert [c.name for c in controllers] == ['K1', 'K2']
    # an always-left controller earns the reward at tick 8 (the 9th transition): V = gamma^8
    always_left = np.zeros((1, 10, 2))
    always_left[0, :, 0] = 1.0
    assert value(mdp, always_left, probabilities=[1.0]) == pytest.approx(gamma ** 8, rel=1e-12)


def test_chain_paper_formulas_disagree_with_exact_evaluation():
    """Sec. 6 states V^{K_i}(s_1) = 0.1 g^9 / (1 - 0.09 g^2) and
    V^{K_mix}(s_1) = 0.55^2 g^9 / (1 - 2 * 0.55 * 0.45 g^2). Under our reading of the chain
    neither matches the exact value (nor our closed form); only the qualitative claim
    (mixture beats both controllers) survives. As gamma -> 1 the exact values tend to 1 (every
    controller reaches s_10 with probability one) while the paper's base value tends to 0.11."""
    K, _ = chain_controllers()
    print('\n gamma | V^K1 exact  V^K1 paper | V^mix exact V^mix paper')
    for gamma in GAMMAS:
        mdp = chain_mdp(gamma)
        base = value(mdp, K, probabilities=[1, 0])
        mix = value(mdp, K, probabilities=[0.5, 0.5])
        paper_base, paper_mix = paper_chain_values(gamma)
        print(f' {gamma:5.2f} | {base:.6g}  {paper_base:.6g} | {mix:.6g}  {paper_mix:.6g}')
        assert base == pytest.approx(value(mdp, K, probabilities=[0, 1]), rel=1e-12)  # symmetry holds
        assert abs(base - paper_base) > 0.5 * base      # the paper's base value is off by > 50%
        assert abs(mix - paper_mix) > 0.3 * mix         # and so is its mixture value
        assert mix > base and paper_mix > paper_base    # the qualitative claim agrees
    # the numbers quoted in the report (gamma = 0.9)
    mdp = chain_mdp(0.9)
    assert value(mdp, K, probabilities=[1, 0]) == pytest.approx(0.158844, abs=1e-6)
    assert value(mdp, K, probabilities=[0.5, 0.5]) == pytest.approx(0.299331, abs=1e-6)
    assert paper_chain_values(0.9) == pytest.approx((0.041788, 0.195634), abs=1e-6)
    assert value(chain_mdp(0.999), K, probabilities=[1, 0]) > 0.95 and paper_chain_values(0.999)[0] < 0.11


@pytest.mark.parametrize('gamma', [0.5, 0.9, 0.99])
def test_chain_mixture_is_optimal(gamma):
    mdp = chain_mdp(gamma)
    K, _ = chain_controllers()
    grid = np.linspace(0, 1, 101)
    values = np.array([chain_value_closed_form(p, gamma) for p in grid])
    np.testing.assert_allclose(values, values[::-1], rtol=1e-12)  # symmetric in p1 <-> 1 - p1
    assert np.argmax(values) == 50                               # maximum at p1 = 0.5
    assert values[50] > values[0] and values[50] > values[-1]    # beats both base controllers
    p_star, v_star = best_mixture(mdp, K, n_starts=2)
    np.testing.assert_allclose(p_star, [0.5, 0.5], atol=1e-5)
    assert v_star == pytest.approx(values[50], rel=1e-10)
    _, g = value_and_gradient(mdp, K, np.zeros(2))
    np.testing.assert_allclose(g, 0.0, atol=1e-14)  # stationary at theta1 = theta2
