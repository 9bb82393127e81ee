"""The compiled tick loops (improper_mixer.compiled) against the numpy loop, bit for bit.

Each case rolls the same batch out twice, once through the plant's compiled loop and once with
``compiled.disabled()``, and compares every output array exactly: returns, per-tick rewards,
selections, lengths and the plant's state afterwards. The cases cover what the kernels branch on:
every controller kind, LQF ties and empty queues, the buffer cap (small buffers), a non-zero
initial backlog, a rate schedule that one batch straddles, dwell > 1, probabilities with zeros,
and path graphs of 4 to 7 links (sets of three links from N = 5 on). Also: which controller
lists get a compiled loop, the environment switch, and whole learning runs.
"""
from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from improper_mixer import compiled
from improper_mixer.experiments import Experiment
from improper_mixer.plant import noise_stride
from improper_mixer.policy import sample_index
from improper_mixer.rollout import accumulate_return, discounted_returns, draw_controllers, rollout
from improper_mixer.streams import PLANT, SELECTION, BlockStream
from sim_nodes.path_graph import FixedSet, MaxEgressRate, MaxWeight, PathGraph, independent_sets
from sim_nodes.queues import AlwaysServe, LongestQueueFirst, TwoQueues

pytestmark = pytest.mark.skipif(not compiled.available(), reason='numba is not installed')


def both_ways(plant, controllers, probabilities, T, gamma=0.9, dwell=1, seed=0, first_episode=0):
    """(compiled batch, compiled final state, numpy batch, numpy final state) of one rollout."""
    b = len(probabilities)
    episodes = first_episode + np.arange(b)
    pn = BlockStream(seed, PLANT, noise_stride(plant, T)).blocks(np.arange(b))
    un = BlockStream(seed, SELECTION, T).blocks(np.arange(b))
    assert plant.compiled_ticks(controllers) is not None
    fast = rollout(plant, controllers, probabilities, T, gamma, pn, un, dwell, episodes)
    fast_state = plant._q.copy()
    with compiled.disabled():
        assert plant.compiled_ticks(controllers) is None
        slow = rollout(plant, controllers, probabilities, T, gamma, pn, un, dwell, episodes)
    return fast, fast_state, slow, plant._q.copy()


def assert_identical(fast, fast_state, slow, slow_state):
    for field in ('returns', 'rewards', 'selections', 'sampled', 'lengths', 'terminated'):
        a, b = getattr(fast, field), getattr(slow, field)
        assert a.dtype == b.dtype and a.shape == b.shape, field
        assert np.array_equal(a, b), field  # exact: no tolerance
    assert np.array_equal(fast_state, slow_state)


def probability_rows(seed, b, m, zeros=True):
    rng = np.random.default_rng(seed)
    p = rng.dirichlet(np.ones(m), size=b)
    if zeros and m > 1:
        p[rng.random((b, m)) < 0.3] = 0.0  # some controllers masked in some episodes
        p[p.sum(axis=1) == 0, 0] = 1.0
        p /= p.sum(axis=1, keepdims=True)
    return p


QUEUE_CONTROLLERS = {
    'always': lambda: [AlwaysServe(1), AlwaysServe(2)],
    'lqf': lambda: [LongestQueueFirst()],
    'three': lambda: [AlwaysServe(1), AlwaysServe(2), LongestQueueFirst()],
    'lqf-first': lambda: [LongestQueueFirst('lqf'), AlwaysServe(2, name='q2')],
}


@settings(max_examples=25, deadline=None)
@given(which=st.sampled_from(sorted(QUEUE_CONTROLLERS)), seed=st.integers(0, 2**31 - 1),
       b=st.integers(1, 300), T=st.integers(1, 60), dwell=st.integers(1, 5),
       buffer=st.sampled_from([1, 3, 8, 500]), backlog=st.tuples(st.integers(0, 8), st.integers(0, 8)),
       rates=st.tuples(st.floats(0, 1), st.floats(0, 1)))
def test_two_queues_compiled_equals_numpy(which, seed, b, T, dwell, buffer, backlog, rates):
    backlog = tuple(min(x, buffer) for x in backlog)
    plant = TwoQueues(rates, buffer=buffer, initial_backlog=backlog)
    ctrls = QUEUE_CONTROLLERS[which]()
    assert_identical(*both_ways(plant, ctrls, probability_rows(seed, b, len(ctrls)), T, dwell=dwell, seed=seed))


def test_two_queues_schedule_straddled_by_one_batch():
    plant = TwoQueues([(0.3, 0.6), (0.6, 0.3), (0.49, 0.49)], schedule_episodes=[40, 90], buffer=20)
    ctrls = QUEUE_CONTROLLERS['three']()
    fast, fast_state, *rest = both_ways(plant, ctrls, probability_rows(3, 150, 3), 45, first_episode=10)
    assert_identical(fast, fast_state, *rest)
    assert len(np.unique(plant.rates, axis=0)) == 3  # episodes 10..159 ran under all three phases
    assert fast_state.max() == 20  # some queue reached the cap


@settings(max_examples=25, deadline=None)
@given(n=st.integers(4, 7), seed=st.integers(0, 2**31 - 1), b=st.integers(1, 200), T=st.integers(1, 50),
       dwell=st.integers(1, 4), buffer=st.sampled_from([1, 4, 500]), rate=st.floats(0.05, 1.0),
       picks=st.lists(st.integers(0, 10**6), min_size=0, max_size=3))
def test_path_graph_compiled_equals_numpy(n, seed, b, T, dwell, buffer, rate, picks):
    sets = [s for s in independent_sets(n) if s]
    ctrls = [MaxWeight(n), MaxEgressRate(n)]
    for p in dict.fromkeys(picks):
        ctrls.append(FixedSet(sets[p % len(sets)], n))
    names = [c.name for c in ctrls]
    ctrls = [c for i, c in enumerate(ctrls) if c.name not in names[:i]]  # names must be unique
    plant = PathGraph(n, rate, buffer=buffer)
    assert_identical(*both_ways(plant, ctrls, probability_rows(seed, b, len(ctrls)), T, dwell=dwell, seed=seed))


def test_path_graph_paper_controllers_and_ties():
    """The paper's five controllers; rate 0.5 makes equal backlogs (ties between sets) common."""
    exp = Experiment('path-graph')
    plant = PathGraph(4, 0.5, buffer=6)
    assert_identical(*both_ways(plant, exp.controllers, probability_rows(7, 400, 5), 80, seed=7))


class ServesQueueOneTwice(AlwaysServe):
    """A subclass may act otherwise: it must not get the compiled loop of its base class."""


def test_which_controller_lists_are_compiled():
    q = TwoQueues()
    assert q.compiled_ticks([AlwaysServe(1), LongestQueueFirst()]) is not None
    assert q.compiled_ticks([ServesQueueOneTwice(1)]) is None
    assert q.compiled_ticks([AlwaysServe(1), MaxWeight(4)]) is None
    p = PathGraph(4)
    assert p.compiled_ticks([MaxWeight(4), FixedSet((1, 3))]) is not None
    assert p.compiled_ticks([MaxWeight(5)]) is None       # another network size
    assert p.compiled_ticks([AlwaysServe(1)]) is None     # not a path-graph controller
    with compiled.disabled():
        with compiled.disabled():
            assert p.compiled_ticks([MaxWeight(4)]) is None
        assert not compiled.available()
    assert compiled.available()


def test_environment_switch_turns_the_compiled_loop_off():
    code = ('from improper_mixer import compiled; from sim_nodes.queues import TwoQueues, AlwaysServe; '
            'print(compiled.available(), TwoQueues().compiled_ticks([AlwaysServe(1)]) is None)')
    env = {**os.environ, 'IMPROPER_MIXER_COMPILED': '0'}
    out = subprocess.run([sys.executable, '-c', code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ['False', 'True']


def test_numba_is_not_imported_by_the_plant_modules():
    """Nodes step one environment per message: importing the models must not load numba."""
    code = ('import sys, sim_nodes.queues, sim_nodes.path_graph, improper_mixer.rollout; '
            'print("numba" in sys.modules)')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == 'False'


@pytest.mark.parametrize('name', ['queues-equal', 'queues-lqf', 'queues-nonstationary', 'path-graph'])
def test_learning_runs_are_the_same_either_way(name):
    """Three iterations of 4 trials of the paper's learner: the same thetas and step counts."""
    def run():
        exp = Experiment(name)
        learners = [exp.learner(t) for t in range(4)]
        runner = exp.runner(4)
        for _ in range(3):
            runner.iterate(learners)
        return np.array([lr.theta for lr in learners]), runner.env_steps

    fast = run()
    with compiled.disabled():
        slow = run()
    assert np.array_equal(fast[0], slow[0]) and fast[1] == slow[1]
    assert not np.array_equal(fast[0], np.zeros_like(fast[0]))  # the learners did move


@settings(max_examples=40, deadline=None)
@given(T=st.integers(0, 300), b=st.integers(1, 50), gamma=st.floats(0.0, 1.0), seed=st.integers(0, 2**31 - 1),
       scale=st.sampled_from([1.0, 1e-300, 1e300, 3.7]))
def test_discounted_returns_compiled_equals_accumulate_return(T, b, gamma, seed, scale):
    rewards = np.random.default_rng(seed).normal(0, 1, (T, b)) * scale
    fast = discounted_returns(rewards, gamma)
    ret, discount = np.zeros(b), 1.0
    for row in rewards:  # the mixer node's per-tick sums, one episode at a time
        ret, discount = accumulate_return(ret, discount, row, gamma)
    assert np.array_equal(fast, ret, equal_nan=True)
    with compiled.disabled():
        assert np.array_equal(discounted_returns(rewards, gamma), ret, equal_nan=True)


def _tables(draw, m):
    """Cumulative tables with the cases sample_index handles specially: zero-probability entries
    (leading, inner, trailing), a last entry rounded below 1, and no positive step at all."""
    p = np.array(draw(st.lists(st.sampled_from([0.0, 0.0, 1e-300, 0.1, 0.3, 1.0, 2.5]), min_size=m, max_size=m)))
    if draw(st.booleans()) and p.sum() > 0:
        p = p / p.sum()
    cdf = np.cumsum(p)
    if draw(st.booleans()):
        cdf[-1] = np.nextafter(1.0, 0.0) * draw(st.sampled_from([1.0, 0.999999]))  # rounding below 1
    return cdf


@settings(max_examples=200, deadline=None)
@given(data=st.data(), m=st.integers(1, 6), b=st.integers(1, 8), k=st.integers(1, 12))
def test_draw_controllers_compiled_equals_sample_index(data, m, b, k):
    cdf = np.stack([_tables(data.draw, m) for _ in range(b)])
    edges = [0.0, np.nextafter(1.0, 0.0), *np.unique(cdf[np.isfinite(cdf) & (cdf < 1)])]
    u = np.array([[data.draw(st.one_of(st.sampled_from(edges), st.floats(0.0, 1.0, exclude_max=True)))
                   for _ in range(k)] for _ in range(b)])
    want = sample_index(cdf[:, None, :], u)
    got = draw_controllers(cdf, u)
    assert got.dtype == np.int64 and np.array_equal(got, want), (cdf, u, got, want)
    with compiled.disabled():
        assert np.array_equal(draw_controllers(cdf, u), want)
