"""Random finite MDPs for the core's tests (one definition shared by the test modules)."""
from __future__ import annotations

import numpy as np

from improper_mixer.exact import FiniteMDP


def random_mdp(seed, S, A, M, gamma=0.8, terminal=(), zero_terminal_reward=True):
    """A random MDP with rewards in [0, 1], a full-support start and M random controllers.

    ``terminal`` states absorb; their rewards are zeroed unless ``zero_terminal_reward`` is False
    (a test that checks terminal rewards are never counted keeps them).
    """
    rng = np.random.default_rng(seed)
    P = rng.dirichlet(np.ones(S), size=(S, A))
    r = rng.random((S, A))
    for s in terminal:
        P[s] = 0.0
        P[s, :, s] = 1.0
        if zero_terminal_reward:
            r[s] = 0.0
    mu = rng.dirichlet(np.ones(S))
    K = rng.dirichlet(np.ones(A), size=(M, S))
    return FiniteMDP(P, r, mu, gamma, terminal=terminal), K
