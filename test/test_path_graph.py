"""Path-graph network: independent sets, controllers, Little's-law delays (Table 2)."""
from __future__ import annotations

from itertools import product

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from hypothesis.extra import numpy as hnp

from improper_mixer.plant import BatchPlant, Controller
from sim_nodes.path_graph import (PAPER_SETS, TABLE2_HORIZON, FixedSet, MaxEgressRate, MaxWeight, PathGraph,
                                  discounted_backlogs, independent_sets, is_independent, mean_delays,
                                  path_graph_controllers, set_matrix)


def test_independent_sets_n4_are_the_papers():
    assert independent_sets(4) == list(PAPER_SETS)
    assert [tuple(np.nonzero(r)[0] + 1) for r in set_matrix(4)] == list(PAPER_SETS)


@pytest.mark.parametrize('n', [1, 2, 3, 5, 6, 7])
def test_independent_sets_general_n(n):
    sets = independent_sets(n)
    fib = [1, 2]
    for _ in range(n):
        fib.append(fib[-1] + fib[-2])
    assert len(sets) == fib[n]  # independent sets of a path on n vertices: Fibonacci(n + 2)
    assert len(set(sets)) == len(sets)
    brute = {tuple(j + 1 for j in range(n) if bits[j]) for bits in product([0, 1], repeat=n)
             if not any(bits[j] and bits[j + 1] for j in range(n - 1))}
    assert set(sets) == brute
    # is_independent tells exactly these service vectors apart from the others
    vectors = np.array(list(product([0.0, 1.0], repeat=n)))
    members = {tuple(j + 1 for j in range(n) if v[j]) for v in vectors[is_independent(vectors)]}
    assert members == brute


def test_protocols_and_names():
    p = PathGraph()
    assert isinstance(p, BatchPlant)
    assert (p.state_dim, p.action_dim, p.start_noise_dim, p.step_noise_dim) == (4, 4, 0, 4)
    assert tuple(p.state_names) == ('queue_1', 'queue_2', 'queue_3', 'queue_4')
    ctrls = path_graph_controllers()
    assert [c.name for c in ctrls] == ['max_weight', 'max_egress', 'set_13', 'set_24', 'set_14']
    assert all(isinstance(c, Controller) for c in ctrls)
    np.testing.assert_array_equal(p.arrival_rates, [0.495] * 4)


def _random_states(n=3000, links=4, seed=0):
    rng = np.random.default_rng(seed)
    s = rng.integers(0, 4, (n, links)).astype(float)
    s[rng.random((n, links)) < 0.3] = 0.0  # many empty queues and ties
    return s


def test_every_action_is_an_independent_set():
    s = _random_states()
    for c in path_graph_controllers() + [MaxWeight(6), MaxEgressRate(6)]:
        states = s if c.n_links == 4 else _random_states(links=6)
        a = c.act(states)
        assert a.shape == states.shape
        assert np.all(is_independent(a)) and set(np.unique(a)) <= {0.0, 1.0}


def test_max_weight_and_max_egress_against_brute_force():
    s = _random_states(seed=1)
    sets = independent_sets(4)
    mw, mer = MaxWeight().act(s), MaxEgressRate().act(s)
    for i in range(0, len(s), 7):
        w = [sum(s[i, j - 1] for j in st) for st in sets]
        e = [sum(s[i, j - 1] > 0 for j in st) for st in sets]
        k_mw = int(np.argmax(w))  # first maximum in the paper's order
        best_e = [k for k in range(len(sets)) if e[k] == max(e)]
        k_mer = max(best_e, key=lambda k: (w[k], -k))
        assert tuple(np.nonzero(mw[i])[0] + 1) == sets[k_mw]
        assert tuple(np.nonzero(mer[i])[0] + 1) == sets[k_mer]
    # documented tie: Q = (1, 2, 1, 0) has weight 2 for {2}, {1,3}, {2,4}: MW takes {2}, MER {1,3}
    q = np.array([[1.0, 2.0, 1.0, 0.0]])
    np.testing.assert_array_equal(MaxWeight().act(q), [[0, 1, 0, 0]])
    np.testing.assert_array_equal(MaxEgressRate().act(q), [[1, 0, 1, 0]])
    np.testing.assert_array_equal(MaxWeight().act(np.zeros((1, 4))), [[0, 0, 0, 0]])


@pytest.mark.parametrize('links', [4, 5, 6])
def test_max_weight_and_max_egress_on_real_valued_backlogs_against_brute_force(links):
    # real-valued weights (rounding matters) and, for N >= 5, sets of three links: the
    # member-by-member sums in set order, which any implementation must reproduce exactly
    rng = np.random.default_rng(links)
    s = rng.random((400, links)) * 10.0 ** rng.uniform(-3, 3, (400, 1))
    s[rng.random(s.shape) < 0.3] = 0.0
    sets = independent_sets(links)
    mw, mer = MaxWeight(links).act(s), MaxEgressRate(links).act(s)
    weights = MaxWeight(links)._weights(s)  # (S, B)
    for i in range(len(s)):
        w = [0.0] * len(sets)
        for k, members in enumerate(sets):
            for j in members:
                w[k] += s[i, j - 1]
        assert weights[:, i].tolist() == w
        e = [sum(s[i, j - 1] > 0 for j in st_) for st_ in sets]
        k_mw = int(np.argmax(w))
        k_mer = max((k for k in range(len(sets)) if e[k] == max(e)), key=lambda k: (w[k], -k))
        assert tuple(np.nonzero(mw[i])[0] + 1) == sets[k_mw]
        assert tuple(np.nonzero(mer[i])[0] + 1) == sets[k_mer]


BACKLOGS = hnp.arrays(np.float64, st.tuples(st.integers(1, 30), st.just(4)), elements=st.one_of(
    st.integers(0, 20).map(float), st.floats(-1e6, 1e6),
    st.sampled_from([0.0, -0.0, np.inf, -np.inf, np.nan])))


@pytest.mark.filterwarnings('ignore:invalid value:RuntimeWarning')  # inf - inf in some sums
@settings(max_examples=300, deadline=None)
@given(BACKLOGS)
def test_set_weights_by_matrix_product_equal_the_member_sums(states):
    # N = 4 takes the 0/1 matrix product (exact for sets of <= 2 links); it must choose what the
    # member-by-member sums choose, also for non-finite input (which falls back to the sums)
    for cls in (MaxWeight, MaxEgressRate):
        product_path, sums = cls(), cls()
        sums._pairs = False
        assert np.array_equal(product_path.act(states), sums.act(states))
        assert np.array_equal(product_path.act(states),
                              np.concatenate([product_path.act(row[None]) for row in states]))


def test_batch_independence():
    s = _random_states(1000, seed=2)
    for c in path_graph_controllers():
        full = c.act(s)
        for i in (0, 333, 999):
            assert np.array_equal(c.act(s[i:i + 1])[0], full[i])


def test_fixed_set_and_plant_errors():
    np.testing.assert_array_equal(FixedSet([3, 1]).act(np.zeros((2, 4))), [[1, 0, 1, 0]] * 2)
    with pytest.raises(ValueError, match='not independent'):
        FixedSet([1, 2])
    with pytest.raises(ValueError, match='1..4'):
        FixedSet([0, 2])
    p = PathGraph()
    p.reset(np.zeros((1, 0)))
    with pytest.raises(ValueError, match='infeasible'):
        p.step(np.array([[0, 1, 1, 0]], dtype=float), np.zeros((1, 4)))


def test_dynamics_cap_and_determinism():
    p = PathGraph(arrival_rates=[0.1, 0.2, 0.3, 0.4])
    p.reset(np.zeros((2, 0)))
    u = np.array([[0.05, 0.25, 0.25, 0.0], [0.5, 0.1, 0.9, 0.39]])
    s, r, d = p.step(np.array([[1, 0, 1, 0], [0, 1, 0, 1]], dtype=float), u)
    assert np.array_equal(s, [[1, 0, 1, 1], [0, 1, 0, 1]]) and np.array_equal(r, [0, 0]) and not d.any()
    s, r, _ = p.step(np.array([[0, 0, 0, 1], [1, 0, 0, 1]], dtype=float), np.ones((2, 4)))
    assert np.array_equal(s, [[1, 0, 1, 0], [0, 1, 0, 0]]) and np.array_equal(r, [-3, -2])
    # the unserved links of a fixed set run into the cap
    p = PathGraph(buffer=500)
    rng = np.random.default_rng(3)
    s = p.reset(np.zeros((4, 0)))
    c = FixedSet([1, 3])
    for _ in range(1300):
        s, _, _ = p.step(c.act(s), rng.random((4, 4)))
    assert np.all(s[:, [1, 3]] == 500) and np.all(s[:, [0, 2]] <= 1)
    a = mean_delays(trials=5, horizon=50, seed=4)
    b = mean_delays(trials=5, horizon=50, seed=4)
    assert a == b


def test_mer_beats_mw_and_table2_levels():
    """Seeded Table 2 at the documented horizon: MER < MW (paired), fixed sets ~80."""
    table = mean_delays(trials=200, horizon=TABLE2_HORIZON, seed=0)
    mw, mer = table['max_weight'], table['max_egress']
    # the rows share their arrivals: paired difference 0.61 +- 0.025 (seen z = 24); the
    # unpaired spread (std 2.4 per trial) would hide it
    diff = mw.per_trial - mer.per_trial
    assert diff.mean() > 5 * diff.std(ddof=1) / np.sqrt(len(diff))
    assert (diff > 0).mean() > 0.9  # MER better than MW on the same arrivals (seen: 198 of 200, 2 ties)
    for k in ('set_13', 'set_24', 'set_14'):
        assert abs(table[k].mean - 80.0) < 2.0  # ~ 0.495 * horizon / 4 / 0.495 = horizon / 4
    assert mer.mean < mw.mean < 10.0
    # mixtures are accepted too: half MER, half {1,3} is worse than MER alone
    mix = mean_delays({'mix': ([MaxEgressRate(), FixedSet([1, 3])], [0.5, 0.5])}, trials=50,
                      horizon=TABLE2_HORIZON, seed=0)['mix']
    assert mix.mean > mer.mean


def test_discounted_backlog_reading_of_table2():
    t = discounted_backlogs(trials=200, horizon=30, gamma=0.9, seed=0)
    for k in ('set_13', 'set_24', 'set_14'):
        assert abs(t[k].mean - 80.15) < 4 * t[k].std  # paper ~80.1, standard error ~1
        assert 0.8 < t[k].std < 1.2
    assert t['max_egress'].mean < t['max_weight'].mean < t['set_13'].mean
