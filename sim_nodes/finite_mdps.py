"""The two finite MDPs of the paper, with their base controllers.

Chain MDP (Sec. 6, "State dependent controllers")
    Ten states s_1..s_10 (indices 0..9), start s_1, s_10 terminal, actions ``left`` and ``right``.
    The only reward is 1, for the transition s_9 -> s_10. The controllers are
    K_1(left | s_j) = 1 except 0.1 at s_5, K_2(left | s_j) = 1 except 0.1 at s_6. The paper's
    figure is not in the text; the only reading under which the controllers ever reach s_10 is
    that ``left`` moves one state towards s_10 and ``right`` one state back (s_1 stays at s_1),
    which is what we build. A reward earned at tick t is discounted by gamma^t, t = 0 at s_1.

Non-concavity MDP (Appendix C, Lemma C.1)
    Five states; from s_1 ``right`` goes to s_2 and ``up`` to the terminal s_3; from s_2 ``up``
    goes to s_4 with reward r and ``right`` to the terminal s_5; s_3, s_4, s_5 absorb (action
    ``null``). V(s_1) = gamma * pi(right|s_1) pi(up|s_2) r: the reward comes one tick after the
    start, so the appendix's values r/16, 9r/16, r/4 appear multiplied by gamma.
"""
from __future__ import annotations

import numpy as np

from improper_mixer import exact
from improper_mixer.exact import FiniteMDP, TabularController

__all__ = ['chain_mdp', 'chain_controllers', 'chain_value_closed_form', 'paper_chain_values',
           'nonconcavity_mdp', 'nonconcavity_controllers', 'nonconcavity_check', 'PLANTS']

LEFT, RIGHT = 0, 1


def chain_mdp(gamma: float = 0.9, n_states: int = 10) -> FiniteMDP:
    """The linear chain: ``left`` advances towards the terminal s_10, ``right`` steps back."""
    s = n_states
    P = np.zeros((s, 2, s))
    r = np.zeros((s, 2))
    for j in range(s - 1):
        P[j, LEFT, j + 1] = 1.0
        P[j, RIGHT, max(j - 1, 0)] = 1.0
    P[s - 1, :, s - 1] = 1.0  # terminal, absorbing
    r[s - 2, LEFT] = 1.0      # s_9 -> s_10
    mu = np.zeros(s)
    mu[0] = 1.0
    return FiniteMDP(P, r, mu, gamma, terminal=(s - 1,))


def chain_controllers(n_states: int = 10):
    """K_1 (hesitates at s_5) and K_2 (hesitates at s_6), as (M, S, A) and controller objects."""
    K = np.zeros((2, n_states, 2))
    K[:, :, LEFT] = 1.0
    K[0, 4, LEFT] = 0.1   # s_5
    K[1, 5, LEFT] = 0.1   # s_6
    K[:, n_states - 1, LEFT] = 0.0  # s_10: K(left | s_10) = 0
    K[:, :, RIGHT] = 1.0 - K[:, :, LEFT]
    return K, [TabularController('K1', K[0]), TabularController('K2', K[1])]


def chain_value_closed_form(p1: float, gamma: float) -> float:
    """V(s_1) of the mixture p1 K_1 + (1 - p1) K_2, derived in closed form.

    Let a_j be the probability of ``left`` at s_j: a_5 = 1 - 0.9 p1, a_6 = 0.1 + 0.9 p1, all
    others 1. With h_j = E[gamma^(ticks to move from s_j to s_{j+1})], a deterministic state has
    h_j = gamma; at s_5 a ``right`` costs a tick back to s_4 and then h_4 h_5 again, so
    h_5 = a_5 gamma / (1 - (1 - a_5) gamma^2); likewise h_6 = a_6 gamma / (1 - (1 - a_6) gamma h_5).
    The reward is earned on leaving s_9, one tick before reaching s_10, hence
    V = (prod_j h_j) / gamma = gamma^6 h_5 h_6.
    """
    a5 = 1.0 - 0.9 * p1
    a6 = 0.1 + 0.9 * p1
    h5 = a5 * gamma / (1.0 - (1.0 - a5) * gamma ** 2)
    h6 = a6 * gamma / (1.0 - (1.0 - a6) * gamma * h5)
    return gamma ** 6 * h5 * h6


def paper_chain_values(gamma: float):
    """The paper's stated closed forms: V^{K_i}(s_1) and V^{K_mix}(s_1) (Sec. 6)."""
    v_base = 0.1 * gamma ** 9 / (1.0 - 0.1 * 0.9 * gamma ** 2)
    v_mix = 0.55 ** 2 * gamma ** 9 / (1.0 - 2 * 0.55 * 0.45 * gamma ** 2)
    return v_base, v_mix


def nonconcavity_mdp(r: float = 1.0, gamma: float = 0.9) -> FiniteMDP:
    """The 5-state MDP of Lemma C.1; actions (right, up, null)."""
    RIGHT_, UP, NULL = 0, 1, 2
    P = np.zeros((5, 3, 5))
    P[0, RIGHT_, 1] = 1.0
    P[0, UP, 2] = 1.0
    P[0, NULL, 0] = 1.0
    P[1, UP, 3] = 1.0
    P[1, RIGHT_, 4] = 1.0
    P[1, NULL, 1] = 1.0
    for s in (2, 3, 4):
        P[s, :, s] = 1.0
    rew = np.zeros((5, 3))
    rew[1, UP] = r
    mu = np.array([1.0, 0, 0, 0, 0])
    return FiniteMDP(P, rew, mu, gamma, terminal=(2, 3, 4))


def nonconcavity_controllers():
    """K_1 and K_2 of eq. (C.1)."""
    K1 = np.array([[1 / 4, 3 / 4, 0], [3 / 4, 1 / 4, 0], [0, 0, 1], [0, 0, 1], [0, 0, 1]])
    K2 = np.array([[3 / 4, 1 / 4, 0], [1 / 4, 3 / 4, 0], [0, 0, 1], [0, 0, 1], [0, 0, 1]])
    K = np.stack([K1, K2])
    return K, [TabularController('K1', K1), TabularController('K2', K2)]


def nonconcavity_check(mdp: FiniteMDP, K, eps: float = 0.1) -> dict:
    """Lemma C.1: V at two weight vectors and at their midpoint (direct and softmax weights)."""
    v = lambda p: exact.value(mdp, K, probabilities=np.asarray(p, dtype=float))  # noqa: E731
    direct = {'V(theta1)': v([1, 0]), 'V(theta2)': v([0, 1]), 'V(midpoint)': v([0.5, 0.5])}
    direct['chord_minus_midpoint'] = 0.5 * (direct['V(theta1)'] + direct['V(theta2)']) - direct['V(midpoint)']
    t1 = np.log([1 - eps, eps])
    t2 = np.log([eps, 1 - eps])
    vs = lambda th: exact.value(mdp, K, theta=th)  # noqa: E731
    soft = {'epsilon': eps, 'V(theta1)': vs(t1), 'V(theta2)': vs(t2), 'V(midpoint)': vs(0.5 * (t1 + t2))}
    soft['chord_minus_midpoint'] = 0.5 * (soft['V(theta1)'] + soft['V(theta2)']) - soft['V(midpoint)']
    return {'direct': direct, 'softmax': soft,
            'non_concave': bool(direct['chord_minus_midpoint'] > 0 and soft['chord_minus_midpoint'] > 0)}


# -- the plants' registry entries (improper_mixer.plants): offline only, no simulator node ---------
def _gamma(params) -> float:
    return float(params.get('gamma', 0.9))


def _chain_figures(experiment, probabilities, seed, *, values=None, **options) -> dict:
    """The paper's closed forms of the chain's values next to ours (Sec. 6)."""
    vb, vm = paper_chain_values(experiment.gamma)
    ours = values[experiment.names[0]]['value'] if values else None
    return {'paper_chain_values': {'V_K_i (paper closed form)': vb, 'V_K_mix (paper closed form)': vm,
                                   'V_K_i (ours, exact)': ours,
                                   'V_K_mix (ours, closed form)': chain_value_closed_form(0.5, experiment.gamma)}}


def _nonconcavity_figures(experiment, probabilities, seed, **options) -> dict:
    return {'nonconcavity_check': nonconcavity_check(experiment.plant, experiment.K)}


def _sample_states(rng, n, plant):
    return rng.integers(0, plant.n_states, size=(n, 1)).astype(np.float64)


def _plants():
    from improper_mixer.plants import ControllerKind, PlantSpec
    tabular = ControllerKind('tabular', lambda name, params: TabularController(name, np.asarray(params['K'])),
                             None, None, examples=lambda: chain_controllers()[1] + nonconcavity_controllers()[1])
    chain = PlantSpec('chain_mdp', lambda params: chain_mdp(_gamma(params)), 1.0, None, None, (tabular,),
                      figures=_chain_figures, sample_states=_sample_states,
                      default_controllers=lambda params: chain_controllers()[1])
    nonconcave = PlantSpec('nonconcavity_mdp', lambda params: nonconcavity_mdp(1.0, _gamma(params)), 1.0, None, None,
                           (tabular,), figures=_nonconcavity_figures, sample_states=_sample_states,
                           default_controllers=lambda params: nonconcavity_controllers()[1])
    return chain, nonconcave


#: The chain MDP and the non-concavity MDP in :mod:`improper_mixer.plants` (offline only).
PLANTS = _plants()
