"""Two-queue plant: dynamics, controllers, the appendix's value and the non-stationary schedule."""
from __future__ import annotations

import numpy as np
import pytest

from improper_mixer.plant import BatchPlant, Controller
from improper_mixer.rollout import rollout
from sim_nodes.queues import (AlwaysServe, LongestQueueFirst, TwoQueues, always_serve_value,
                              appendix_always_serve_bound, appendix_always_serve_value,
                              paper_nonstationary_schedule)


def _run(plant, ctrl, steps, b, seed=0, episodes=None):
    rng = np.random.default_rng(seed)
    s = plant.reset(np.zeros((b, 0)), episodes)
    traj, rewards = [s], []
    for _ in range(steps):
        s, r, d = plant.step(ctrl.act(s), rng.random((b, 2)))
        assert not d.any()
        traj.append(s)
        rewards.append(r)
    return np.stack(traj), np.stack(rewards)


def test_protocols():
    p = TwoQueues()
    assert isinstance(p, BatchPlant)
    assert (p.state_dim, p.action_dim, p.start_noise_dim, p.step_noise_dim) == (2, 2, 0, 2)
    assert tuple(p.state_names) == ('queue_1', 'queue_2')
    for c in (AlwaysServe(1), AlwaysServe(2), LongestQueueFirst()):
        assert isinstance(c, Controller)
    assert [AlwaysServe(1).name, AlwaysServe(2).name, LongestQueueFirst().name] == ['always_q1', 'always_q2', 'lqf']


def test_step_equation_and_reward():
    p = TwoQueues(arrival_rates=(0.5, 0.5), initial_backlog=(3, 0))
    s = p.reset(np.zeros((4, 0)))
    assert np.array_equal(s, [[3, 0]] * 4)
    d = np.array([[1, 0], [0, 1], [0, 0], [1, 0]], dtype=float)
    u = np.array([[0.9, 0.9], [0.9, 0.1], [0.1, 0.1], [0.49, 0.5]])
    s2, r, term = p.step(d, u)
    # Q' = (Q - D)^+ + A with A = u < 0.5; reward = -(Q1 + Q2) of the state the step started from
    assert np.array_equal(s2, [[2, 0], [3, 1], [4, 1], [3, 0]])
    assert np.array_equal(r, [-3, -3, -3, -3]) and not term.any()
    with pytest.raises(ValueError, match='infeasible'):
        p.step(np.array([[1, 1]] * 4, dtype=float), u)
    with pytest.raises(ValueError, match='only 0 and 1'):
        p.step(np.full((4, 2), 0.5), u)


def test_lqf_keeps_queues_bounded_at_049():
    traj, _ = _run(TwoQueues((0.49, 0.49)), LongestQueueFirst(), 10_000, 20, seed=1)
    total = traj.sum(axis=2)
    assert total.max() < 200           # a stable random walk (drift -0.02): seen max 85
    assert total[5000:].mean() < 40    # no growth: seen ~13.6 in the second half
    # whereas always serving queue 1 lets queue 2 run to the cap
    traj1, _ = _run(TwoQueues((0.49, 0.49)), AlwaysServe(1), 2000, 5, seed=1)
    assert traj1[-1, :, 1].min() == 500


def test_always_queue_1_grows_queue_2_linearly_and_caps():
    b, t = 2000, 400
    traj, rewards = _run(TwoQueues((0.3, 0.49)), AlwaysServe(1), t, b, seed=2)
    q2 = traj[t, :, 1]
    # E Q2(t) = 0.49 t (Binomial(t, 0.49), sd sqrt(t 0.2499) = 10 per env): 5 standard errors
    assert abs(q2.mean() - 0.49 * t) < 5 * np.sqrt(t * 0.49 * 0.51 / b)
    assert set(np.unique(traj[1:, :, 0])) <= {0.0, 1.0}  # the served queue holds the last arrival only
    assert abs(traj[1:, :, 0].mean() - 0.3) < 0.01
    mean_path = traj[:, :, 1].mean(axis=1)
    np.testing.assert_allclose(mean_path[100:], 0.49 * np.arange(100, t + 1), rtol=0.03)
    capped, _ = _run(TwoQueues((0.3, 0.49), buffer=500), AlwaysServe(1), 1300, 8, seed=3)
    assert capped[:, :, 1].max() == 500 and np.all(capped[-1, :, 1] == 500)
    small, _ = _run(TwoQueues((0.3, 0.9), buffer=7), AlwaysServe(1), 50, 8, seed=3)
    assert small.max() == 7


def test_bernoulli_rates():
    p = TwoQueues((0.2, 0.7))
    s = p.reset(np.zeros((1000, 0)))
    u = np.random.default_rng(4).random((1000, 2))
    s, _, _ = p.step(np.zeros((1000, 2)), u)  # nothing served from empty: Q = A
    assert np.array_equal(s, (u < [0.2, 0.7]).astype(float))
    traj, _ = _run(TwoQueues((0.2, 0.7)), AlwaysServe(1), 1, 100_000, seed=5)
    freq = traj[1].mean(axis=0)
    np.testing.assert_allclose(freq, [0.2, 0.7], atol=4 * np.sqrt(0.25 / 100_000))


def test_controllers():
    s = np.array([[0, 0], [3, 0], [0, 2], [4, 4], [5, 6], [7, 1]], dtype=float)
    np.testing.assert_array_equal(LongestQueueFirst().act(s),
                                  [[0, 0], [1, 0], [0, 1], [1, 0], [0, 1], [1, 0]])
    np.testing.assert_array_equal(AlwaysServe(2).act(s), [[0, 1]] * 6)  # even when empty
    big = np.random.default_rng(6).integers(0, 5, (1000, 2)).astype(float)
    for c in (LongestQueueFirst(), AlwaysServe(1)):
        full = c.act(big)
        for i in (0, 17, 999):
            assert np.array_equal(c.act(big[i:i + 1])[0], full[i])
    with pytest.raises(ValueError, match='1..2'):
        AlwaysServe(0)


def test_determinism():
    a, ra = _run(TwoQueues(), LongestQueueFirst(), 300, 50, seed=9)
    b, rb = _run(TwoQueues(), LongestQueueFirst(), 300, 50, seed=9)
    assert np.array_equal(a, b) and np.array_equal(ra, rb)
    c, _ = _run(TwoQueues(), LongestQueueFirst(), 300, 50, seed=10)
    assert not np.array_equal(a, c)


def test_appendix_value_and_exact_value():
    assert appendix_always_serve_bound(0.49, 0.9) == pytest.approx(44.1)
    v30 = appendix_always_serve_value(0.49, 0.9, 31)  # the appendix's sum t = 0..lt, lt = 30
    assert v30 == pytest.approx(36.6222, abs=1e-4) and v30 < 44.1  # truncation keeps it below the bound
    assert appendix_always_serve_value(0.49, 0.9, 2000) == pytest.approx(44.1, rel=1e-9)
    exact = always_serve_value((0.49, 0.49), 0.9, 31)
    # our dynamics add the served queue's last arrival, 0.49 per tick from t = 1
    assert exact == pytest.approx(v30 + 0.49 * sum(0.9 ** t for t in range(1, 31)))
    # and the plant's mean return is -J (Monte Carlo, 4000 episodes, 4 standard errors)
    plant, n, T = TwoQueues((0.49, 0.49)), 4000, 31
    rng = np.random.default_rng(8)
    batch = rollout(plant, [AlwaysServe(1)], np.ones((n, 1)), T, 0.9, rng.random((n, 2 * T)), rng.random((n, T)))
    assert abs(-batch.returns.mean() - exact) < 4 * batch.returns.std() / np.sqrt(n)
    # the cap: from t > 500 the unserved queue stops growing in expectation
    assert always_serve_value((0.3, 1.0), 1.0, 600, buffer=500) == pytest.approx(
        0.3 * 599 + sum(min(t, 500) for t in range(600)))


def test_nonstationary_schedule():
    rates, switches = paper_nonstationary_schedule(100)
    assert rates == [[0.3, 0.6], [0.6, 0.3], [0.49, 0.49]] and switches == [100, 200]
    p = TwoQueues(arrival_rates=rates, schedule_episodes=switches)
    np.testing.assert_array_equal(p.rates_for([0, 99, 100, 199, 200, 10 ** 6]),
                                  [[0.3, 0.6], [0.3, 0.6], [0.6, 0.3], [0.6, 0.3], [0.49, 0.49], [0.49, 0.49]])
    # one batch straddling both switches: each env follows its own episode's rates
    episodes = np.repeat([50, 150, 250], 20_000)
    p.reset(np.zeros((len(episodes), 0)), episodes)
    u = np.random.default_rng(12).random((len(episodes), 2))
    s, _, _ = p.step(np.zeros((len(episodes), 2)), u)
    freq = s.reshape(3, 20_000, 2).mean(axis=1)
    np.testing.assert_allclose(freq, [[0.3, 0.6], [0.6, 0.3], [0.49, 0.49]], atol=0.015)
    with pytest.raises(ValueError, match='episode indices'):
        p.reset(np.zeros((2, 0)))
    with pytest.raises(ValueError, match='switch points'):
        TwoQueues(arrival_rates=rates, schedule_episodes=[100])
    with pytest.raises(ValueError, match='increasing'):
        TwoQueues(arrival_rates=rates, schedule_episodes=[200, 100])
    with pytest.raises(ValueError, match=r'\[0, 1\]'):
        TwoQueues(arrival_rates=(0.5, 1.5))
