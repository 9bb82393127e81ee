"""The improper mixture policy over M base controllers (paper Sec. 3, eq. (5)).

The policy pi_theta picks controller m with probability softmax(theta)_m, independently at every
tick, and applies that controller's action. Everything here is vectorised over a leading batch
axis and is shared by the offline rollouts and the ROS mixer node, so both sample the same
controller from the same uniform number: :func:`sample_index` is the one draw rule (written in
:mod:`improper_mixer.compiled`, next to its compiled twin).
"""
from __future__ import annotations

import numpy as np

# The draw rule lives next to its compiled twin (improper_mixer.compiled: the same-float rules).
from .compiled import sample_index

__all__ = [
    'softmax', 'cumulative', 'sample_index', 'score', 'validate_theta', 'validate_probabilities',
]


def validate_theta(theta, name: str = 'theta') -> np.ndarray:
    """Return ``theta`` as a float64 array, refusing non-finite entries with a clear error."""
    theta = np.asarray(theta, dtype=np.float64)
    if theta.ndim < 1 or theta.shape[-1] < 1:
        raise ValueError(f'{name} must have at least one controller entry, got shape {theta.shape}')
    if not np.all(np.isfinite(theta)):
        raise ValueError(f'{name} must be finite, got {theta}')
    return theta


def validate_probabilities(probabilities, name: str = 'probabilities') -> np.ndarray:
    """Return a probability vector (or batch) after checking it lies on the simplex."""
    p = np.asarray(probabilities, dtype=np.float64)
    if p.ndim < 1 or p.shape[-1] < 1:
        raise ValueError(f'{name} must have at least one entry, got shape {p.shape}')
    if not np.all(np.isfinite(p)) or np.any(p < 0):
        raise ValueError(f'{name} must be finite and non-negative, got {p}')
    if not np.allclose(p.sum(axis=-1), 1.0, atol=1e-9):
        raise ValueError(f'{name} must sum to 1 along the last axis, got sums {p.sum(axis=-1)}')
    return p


def softmax(theta) -> np.ndarray:
    """Numerically stable softmax along the last axis (eq. (5) of the paper).

    Subtracting the maximum keeps exp() from overflowing for large weights; the result is
    unchanged because softmax is invariant to adding a constant to every entry.
    """
    theta = np.asarray(theta, dtype=np.float64)
    z = theta - theta.max(axis=-1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=-1, keepdims=True)


def cumulative(probabilities) -> np.ndarray:
    """Cumulative distribution along the last axis, the table :func:`sample_index` inverts.

    A batch (ndim >= 2) is accumulated one column at a time: the same left-to-right sums as
    ``np.cumsum`` (an add.accumulate), without numpy's slow path for accumulating along a short
    last axis, which costs more than the rest of a batch's controller draws.
    """
    p = np.array(probabilities, dtype=np.float64)  # a copy: accumulated in place
    if p.ndim < 2:
        return np.cumsum(p, axis=-1)
    for k in range(1, p.shape[-1]):
        np.add(p[..., k - 1], p[..., k], out=p[..., k])
    return p


def score(theta, m) -> np.ndarray:
    """Score of the softmax policy, d/dtheta log softmax(theta)_m = e_m - softmax(theta).

    ``m`` may be an integer array; the result has shape m.shape + (M,).
    """
    p = softmax(theta)
    m = np.asarray(m)
    onehot = np.zeros(m.shape + (p.shape[-1],))
    np.put_along_axis(onehot, m[..., None], 1.0, axis=-1)
    return onehot - p
