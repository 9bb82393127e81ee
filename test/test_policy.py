"""Unit tests of improper_mixer.policy: softmax, inverse-CDF sampling and the score."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from hypothesis.extra import numpy as hnp
from scipy import stats

from improper_mixer.policy import (cumulative, sample_index, score, softmax, validate_probabilities,
                                   validate_theta)

FINITE = st.floats(min_value=-1e3, max_value=1e3, allow_nan=False, allow_infinity=False)
THETAS = hnp.arrays(np.float64, st.integers(1, 8), elements=FINITE)


# -- softmax ----------------------------------------------------------------------------------------

def test_softmax_huge_weights_are_stable():
    with np.errstate(over='raise', invalid='raise', divide='raise'):  # overflow in exp() raises
        np.testing.assert_array_equal(softmax([1e3, -1e3]), [1.0, 0.0])
        np.testing.assert_array_equal(softmax([-1e3, 1e3]), [0.0, 1.0])
        np.testing.assert_allclose(softmax([1e3, 1e3]), [0.5, 0.5], rtol=0, atol=1e-15)
        np.testing.assert_allclose(softmax([-1e3, -1e3, -1e3]), [1 / 3] * 3, rtol=0, atol=1e-15)
        np.testing.assert_allclose(softmax([1e3, 1e3 - np.log(3.0)]), [0.75, 0.25], rtol=1e-12)


def test_softmax_known_values_and_batch_axis():
    np.testing.assert_allclose(softmax([0.0, np.log(3.0)]), [0.25, 0.75], rtol=1e-14)
    batch = np.array([[0.0, 0.0], [1e3, -1e3], [0.0, np.log(3.0)]])
    out = softmax(batch)
    assert out.shape == (3, 2)
    for row, expected in zip(batch, out):
        np.testing.assert_array_equal(softmax(row), expected)  # rows independent of the batch


@settings(max_examples=200, deadline=None)
@given(THETAS)
def test_softmax_is_a_distribution(theta):
    p = softmax(theta)
    assert p.shape == theta.shape
    assert np.all(np.isfinite(p)) and np.all(p >= 0) and np.all(p <= 1)
    assert abs(p.sum() - 1.0) <= 1e-12
    assert p[np.argmax(theta)] == p.max()  # order preserving


@settings(max_examples=200, deadline=None)
@given(THETAS, st.floats(min_value=-1e3, max_value=1e3, allow_nan=False))
def test_softmax_invariant_to_a_constant(theta, c):
    # Adding c rounds theta + c to a multiple of ulp(|theta| + |c|) <= 2.3e-13: the probabilities
    # move by at most that relative amount, so 1e-12 absolute is a safe bound.
    np.testing.assert_allclose(softmax(theta + c), softmax(theta), rtol=0, atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(hnp.arrays(np.float64, st.tuples(st.integers(1, 5), st.integers(1, 6)), elements=FINITE))
def test_softmax_rows_of_a_batch_sum_to_one(theta):
    p = softmax(theta)
    np.testing.assert_allclose(p.sum(axis=-1), 1.0, rtol=0, atol=1e-12)


def test_validate_theta_and_probabilities_reject_bad_input():
    with pytest.raises(ValueError, match='theta'):
        validate_theta([1.0, np.nan])
    with pytest.raises(ValueError, match='theta'):
        validate_theta([])
    with pytest.raises(ValueError, match='probabilities'):
        validate_probabilities([0.5, 0.6])
    with pytest.raises(ValueError, match='probabilities'):
        validate_probabilities([1.5, -0.5])
    np.testing.assert_array_equal(validate_probabilities([0.25, 0.75]), [0.25, 0.75])


# -- sample_index -----------------------------------------------------------------------------------

def test_sample_index_frequencies_match_probabilities():
    p = np.array([0.05, 0.2, 0.1, 0.4, 0.25])
    n = 200_000
    u = np.random.default_rng(12345).random(n)
    idx = sample_index(cumulative(p), u)
    counts = np.bincount(idx, minlength=p.size)
    assert counts.size == p.size
    chi2, pval = stats.chisquare(counts, n * p)
    print(f'sample_index chi-square {chi2:.2f}, p = {pval:.3f}')
    assert pval > 1e-3
    # and a wrong distribution is rejected by the same test (the check has power)
    assert stats.chisquare(counts, n * np.roll(p, 1)).pvalue < 1e-3


def test_sample_index_is_the_inverse_cdf_at_the_boundaries():
    cdf = cumulative([0.25, 0.25, 0.5])  # exact binary fractions: 0.25, 0.5, 1.0
    u = np.array([0.0, 0.2499999, 0.25, 0.4999999, 0.5, 0.75, np.nextafter(1.0, 0.0)])
    np.testing.assert_array_equal(sample_index(cdf, u), [0, 0, 1, 1, 2, 2, 2])


def test_sample_index_never_exceeds_last_index_when_cdf_falls_short_of_one():
    p = np.full(10, 0.1)
    cdf = cumulative(p)
    assert cdf[-1] < 1.0  # the rounding the guard is about
    u = np.array([cdf[-1], np.nextafter(1.0, 0.0), 0.9999999999])
    out = sample_index(cdf, u)
    np.testing.assert_array_equal(out, [9, 9, 9])
    # a table that is far short of 1 still maps every u in [0, 1) into range
    short = np.array([0.2, 0.4, 0.6])
    np.testing.assert_array_equal(sample_index(short, np.array([0.7, 0.99])), [2, 2])


def test_sample_index_never_picks_a_zero_probability_controller():
    # A masked (zero-probability) controller, in the middle or at the end of the table.
    p = np.array([0.1] * 10 + [0.0])
    cdf = cumulative(p)
    assert cdf[-2] < 1.0
    u = np.array([0.0, 0.5, cdf[-2], np.nextafter(1.0, 0.0)])
    out = sample_index(cdf, u)
    assert np.all(p[out] > 0), out
    mid = np.array([0.3, 0.0, 0.7])
    out = sample_index(cumulative(mid), np.random.default_rng(0).random(10_000))
    assert not np.any(out == 1)


@settings(max_examples=200, deadline=None)
@given(hnp.arrays(np.float64, st.integers(1, 12), elements=st.floats(0, 1e6)),
       hnp.arrays(np.float64, 16, elements=st.floats(0.0, 1.0, exclude_max=True)))
def test_sample_index_stays_in_range_and_on_the_support(weights, u):
    if weights.sum() <= 0:
        weights = np.ones_like(weights)
    p = weights / weights.sum()
    u = np.concatenate([u, [np.nextafter(1.0, 0.0), 0.0]])
    out = sample_index(cumulative(p), u)
    assert out.dtype == np.int64
    assert np.all((out >= 0) & (out < p.size))
    assert np.all(p[out] > 0)


@settings(max_examples=200, deadline=None)
@given(hnp.arrays(np.float64, st.tuples(st.integers(1, 50), st.integers(1, 12)), elements=st.floats(0, 1)))
def test_cumulative_of_a_batch_is_cumsum_bit_for_bit(p):
    # a batch is accumulated column by column, the mixer's single row by np.cumsum: every row
    # must get the same table either way (and the input is left alone)
    before = p.copy()
    for batch in (p, np.stack([p] * 3, axis=1)):  # (B, M) and (B, 3, M)
        assert cumulative(batch).tobytes() == np.cumsum(batch, axis=-1).tobytes()
    table = cumulative(p)
    assert all(cumulative(row).tobytes() == table[i].tobytes() for i, row in enumerate(p))
    assert p.tobytes() == before.tobytes()


def test_sample_index_batch_equals_single_rows():
    rng = np.random.default_rng(7)
    probs = softmax(rng.normal(0, 2, (500, 4)))
    probs[::7, 2] = 0.0  # some masked entries
    probs /= probs.sum(axis=1, keepdims=True)
    u = rng.random(500)
    cdf = cumulative(probs)
    batch = sample_index(cdf, u)
    single = np.array([int(sample_index(cumulative(probs[i]), u[i])) for i in range(500)])
    np.testing.assert_array_equal(batch, single)
    # and a 0-d call returns a 0-d integer
    assert np.ndim(sample_index(cdf[0], u[0])) == 0


# -- score ------------------------------------------------------------------------------------------

@settings(max_examples=50, deadline=None)
@given(hnp.arrays(np.float64, st.integers(1, 6), elements=st.floats(-5, 5)), st.data())
def test_score_is_onehot_minus_softmax(theta, data):
    m = data.draw(st.integers(0, theta.size - 1))
    s = score(theta, m)
    expected = -softmax(theta)
    expected[m] += 1.0
    np.testing.assert_allclose(s, expected, rtol=0, atol=1e-15)
    assert abs(s.sum()) < 1e-12


def test_score_is_the_gradient_of_log_softmax():
    theta = np.array([0.3, -1.2, 2.0, 0.0])
    h = 1e-6
    for m in range(4):
        fd = np.array([(np.log(softmax(theta + h * e)[m]) - np.log(softmax(theta - h * e)[m])) / (2 * h)
                       for e in np.eye(4)])
        np.testing.assert_allclose(score(theta, m), fd, rtol=0, atol=1e-8)


def test_score_of_an_index_array():
    theta = np.array([0.0, 1.0, -1.0])
    m = np.array([[0, 2], [1, 1]])
    s = score(theta, m)
    assert s.shape == (2, 2, 3)
    for i in range(2):
        for j in range(2):
            np.testing.assert_array_equal(s[i, j], score(theta, m[i, j]))
