"""Unit tests of improper_mixer.rollout, including the offline == lockstep-ROS transport check."""
from __future__ import annotations

import numpy as np
import pytest

from improper_mixer import estimators as est
from improper_mixer.exact import FiniteMDP, TabularController
from improper_mixer.learners import SoftmaxPG, make_learner
from improper_mixer.plant import noise_stride
from improper_mixer.policy import cumulative, sample_index, softmax
from improper_mixer.rollout import OfflineRunner, accumulate_return, rollout
from improper_mixer.streams import PLANT, SELECTION, BlockStream, EpisodeStream
from mdp_helpers import random_mdp as _random_mdp
from sim_nodes.finite_mdps import chain_controllers, chain_mdp



def random_mdp(seed, S, A, M, gamma=0.8, terminal=()):
    """Terminal states keep their rewards here: the tests check they are never counted."""
    return _random_mdp(seed, S, A, M, gamma, terminal, zero_terminal_reward=False)


def controllers_of(K):
    return [TabularController(f'K{m}', K[m]) for m in range(len(K))]


def noise(mdp, n, T, seed=0):
    return (BlockStream(seed, PLANT, noise_stride(mdp, T)).blocks(np.arange(n)),
            BlockStream(seed, SELECTION, T).blocks(np.arange(n)))


# -- rollout ----------------------------------------------------------------------------------------

@pytest.mark.parametrize('dwell', [1, 3, 4])
def test_dwell_holds_the_controller(dwell):
    mdp, K = random_mdp(0, 4, 2, 3)
    T, n = 22, 300
    probs = softmax(np.random.default_rng(1).normal(0, 1, (n, 3)))
    pn, un = noise(mdp, n, T)
    b = rollout(mdp, controllers_of(K), probs, T, mdp.gamma, pn, un, dwell_ticks=dwell)
    assert (b.lengths == T).all()  # no terminal states: every episode plays T ticks
    cdf = cumulative(probs)
    for t in range(T):
        if t % dwell == 0:
            assert b.sampled[:, t].all()
            np.testing.assert_array_equal(b.selections[:, t], sample_index(cdf, un[:, t]))
        else:
            assert not b.sampled[:, t].any()
            np.testing.assert_array_equal(b.selections[:, t], b.selections[:, t - t % dwell])
    if dwell > 1:  # the held controller really differs from a fresh draw at some ticks
        fresh = sample_index(cdf, un[:, 1])
        assert np.any(fresh != b.selections[:, 1])


@pytest.mark.parametrize('d0,d', [(0, 0), (4, 0), (0, 1), (3, 1), (0, 2), (1, 2), (0, 3), (2, 4)])
def test_tick_major_noise_is_the_same_numbers_per_tick(d0, d):
    # rollout hands the plant tick t's noise from a reordered copy (d = 1, 2) or a view: both
    # must be exactly the block's columns of that tick
    from improper_mixer.rollout import _tick_major
    T, b = 7, 33
    noise = np.random.default_rng(d0 + 10 * d).random((b, d0 + T * d))
    per_tick = _tick_major(noise[:, d0:], T, d)
    assert per_tick.shape == (T, b, d)
    for t in range(T):
        assert per_tick[t].tobytes() == np.ascontiguousarray(noise[:, d0 + t * d:d0 + (t + 1) * d]).tobytes()
        if d in (1, 2):
            assert per_tick[t].flags.c_contiguous


def test_returns_are_discounted_sums_of_recorded_rewards():
    mdp, K = random_mdp(1, 5, 3, 2, gamma=0.95)
    T, n = 40, 200
    pn, un = noise(mdp, n, T, seed=3)
    b = rollout(mdp, controllers_of(K), np.full((n, 2), 0.5), T, mdp.gamma, pn, un)
    np.testing.assert_allclose(b.returns, b.rewards @ (mdp.gamma ** np.arange(T)), rtol=1e-13)
    # rewards are those of the (s, a) pairs the plant visited: within the reward table's range
    assert b.rewards.min() >= mdp.r.min() and b.rewards.max() <= mdp.r.max()
    assert b.steps == n * T


def test_terminated_episodes_stop_accumulating_reward():
    # s0 pays 1 and moves to the terminal s1 with probability 1/2; s1 would pay 5 per tick.
    P = np.zeros((2, 1, 2))
    P[0, 0] = [0.5, 0.5]
    P[1, 0, 1] = 1.0
    r = np.array([[1.0], [5.0]])
    mdp = FiniteMDP(P, r, np.array([1.0, 0.0]), 0.9, terminal=(1,))
    K = np.ones((1, 2, 1))
    T, n = 30, 2000
    pn, un = noise(mdp, n, T, seed=4)
    b = rollout(mdp, controllers_of(K), np.ones((n, 1)), T, mdp.gamma, pn, un)
    L = b.lengths
    assert L.min() >= 1 and (L < T).mean() > 0.99
    ticks = np.arange(T)[None, :]
    alive = ticks < L[:, None]
    np.testing.assert_array_equal(b.rewards[alive], 1.0)  # only s0's reward, never s1's 5
    np.testing.assert_array_equal(b.rewards[~alive], 0.0)
    np.testing.assert_array_equal(b.selections[~alive], -1)
    assert not b.sampled[~alive].any()
    np.testing.assert_allclose(b.returns, (1 - 0.9 ** L) / (1 - 0.9), rtol=1e-13)
    np.testing.assert_array_equal(b.terminated, L < T)
    # episode lengths are geometric(1/2): mean 2
    assert abs(L.mean() - 2.0) < 4 * np.sqrt(2.0 / n)
    assert b.steps == L.sum()


def test_rollout_validation():
    mdp, K = random_mdp(2, 3, 2, 2)
    pn, un = noise(mdp, 4, 5)
    ctrl = controllers_of(K)
    p = np.full((4, 2), 0.5)
    with pytest.raises(ValueError, match='controllers'):
        rollout(mdp, ctrl[:1], p, 5, 0.9, pn, un)
    with pytest.raises(ValueError, match='episode_length'):
        rollout(mdp, ctrl, p, 0, 0.9, pn, un)
    with pytest.raises(ValueError, match='dwell_ticks'):
        rollout(mdp, ctrl, p, 5, 0.9, pn, un, dwell_ticks=0)
    with pytest.raises(ValueError, match='plant_noise'):
        rollout(mdp, ctrl, p, 5, 0.9, pn[:, :-1], un)
    with pytest.raises(ValueError, match='controllers'):
        OfflineRunner(mdp, [], 5, 0.9)
    with pytest.raises(ValueError, match='learners'):
        OfflineRunner(mdp, ctrl, 5, 0.9, n_trials=2).iterate([SoftmaxPG(2, est.ScoreFunction(2))])


# -- offline runner == one episode at a time, as the ROS graph plays it ------------------------------

def play_like_ros(mdp, controllers, learners, T, gamma, seed, iterations, dwell=1):
    """The lockstep graph, emulated in one process, one episode and one tick at a time.

    The simulator of trial t owns EpisodeStream(seed, PLANT, stride, t) and starts block k at its
    k-th reset; the mixer owns EpisodeStream(seed, SELECTION, T, t), starts block plan.noise_key,
    draws a uniform every tick and resamples when tick % dwell == 0; the return is accumulated
    with scalar accumulate_return. Returns every episode's return, per trial.
    """
    all_returns = []
    for trial, learner in enumerate(learners):
        plant_stream = EpisodeStream(seed, PLANT, noise_stride(mdp, T), trial)
        selection_stream = EpisodeStream(seed, SELECTION, T, trial)
        resets = 0
        returns = []
        for _ in range(iterations):
            n = learner.episodes_per_update
            if n == 0:
                assert learner.tell([]) is not None
                continue
            for i in range(n):
                plan = learner.ask()
                plant_stream.start(resets)
                resets += 1
                state = mdp.reset(plant_stream.draw(mdp.start_noise_dim)[None, :])
                selection_stream.start(plan.noise_key)
                cdf = cumulative(plan.probabilities)
                ret, discount = 0.0, 1.0
                sel = np.full(T, -1, dtype=np.int64)
                rew = np.zeros(T)
                sampled = np.zeros(T, dtype=bool)
                m = 0
                for t in range(T):
                    u = selection_stream.draw(1)[0]
                    if t % dwell == 0:
                        m = int(sample_index(cdf, u))
                        sampled[t] = True
                    action = controllers[m].act(state)
                    state, r, term = mdp.step(action, plant_stream.draw(mdp.step_noise_dim)[None, :])
                    ret, discount = accumulate_return(ret, discount, float(r[0]), gamma)
                    sel[t], rew[t] = m, r[0]
                    if term[0]:
                        break
                returns.append(ret)
                record = learner.tell(ret, selections=sel, rewards=rew, sampled=sampled)
                assert (record is None) == (i < n - 1)
        all_returns.append(np.array(returns))
    return all_returns


def spy_batches(monkeypatch):
    """Record the returns of every batch the offline runner rolls out (trials side by side)."""
    import improper_mixer.rollout as rollout_module
    log = []
    play = rollout_module.rollout

    def spying_rollout(*args, **kwargs):
        batch = play(*args, **kwargs)
        log.append(batch.returns.copy())
        return batch
    monkeypatch.setattr(rollout_module, 'rollout', spying_rollout)
    return log


def history(learner):
    return [(r.iteration, r.theta.tobytes(), r.gradient.tobytes(), r.mean_return) for r in learner.history]


@pytest.mark.parametrize('case', [
    ('chain', 'score', 1, 6), ('chain', 'two-sided', 2, 6), ('random', 'score', 3, 6), ('random', 'paper', 1, 6),
    # >= 8 episodes with random rewards: sums over episodes are pairwise in numpy, so any
    # difference in how the batch and the single learner lay out their arrays would show
    ('random', 'score', 1, 12)])
def test_offline_runner_is_bit_identical_to_one_episode_at_a_time(case, monkeypatch):
    """The runner plans and updates its trials together; each gets the floats it gets alone."""
    problem, estimator, dwell, episodes = case
    if problem == 'chain':
        mdp = chain_mdp(0.9)
        K, controllers = chain_controllers()
        T, theta0 = 60, (0.8, -0.4)
    else:
        mdp, K = random_mdp(5, 4, 3, 3, gamma=0.8)  # no terminal: every episode plays T ticks
        controllers = controllers_of(K)
        T, theta0 = 25, 1.0
    M = len(controllers)
    kw = dict(gamma=mdp.gamma, learning_rate=0.5, runs=3, rollouts=2, episodes=episodes, theta0=theta0)
    offline = [make_learner(M, estimator, seed=9, trial=t, **kw) for t in range(2)]
    batches = spy_batches(monkeypatch)
    runner = OfflineRunner(mdp, controllers, T, mdp.gamma, seed=17, n_trials=2, dwell_ticks=dwell,
                           common_random_numbers=False)
    iterations = 4
    for _ in range(iterations):
        runner.iterate(offline)
    online = [make_learner(M, estimator, seed=9, trial=t, **kw) for t in range(2)]
    ros_returns = play_like_ros(mdp, controllers, online, T, mdp.gamma, seed=17, iterations=iterations,
                                dwell=dwell)
    per_trial = offline[0].episodes_per_update  # trial t owns rows [t n, (t+1) n) of each batch
    logs = [[b[t * per_trial:(t + 1) * per_trial] for b in batches] for t in range(2)]
    for t in range(2):
        batch_returns = np.concatenate(logs[t])
        assert batch_returns.tobytes() == ros_returns[t].tobytes()        # bit-identical returns
        assert history(offline[t]) == history(online[t])                  # and theta trajectories
        assert offline[t].theta.tobytes() == online[t].theta.tobytes()
        assert len(offline[t].history) == iterations
    assert runner.episodes_done.tolist() == [len(ros_returns[0]), len(ros_returns[1])]
    # the two trials are different random experiments
    assert not np.array_equal(np.concatenate(logs[0]), np.concatenate(logs[1]))
    # something was learned: theta moved
    assert not np.allclose(offline[0].theta, np.broadcast_to(np.asarray(theta0, float), (M,)))


def test_common_random_numbers_share_plant_blocks_by_key(monkeypatch):
    """With common_random_numbers=True two episodes with the same key replay the same episode."""
    mdp = chain_mdp(0.9)
    K, controllers = chain_controllers()
    lr = make_learner(2, 'two-sided', gamma=0.9, runs=4, rollouts=3, alpha=1e-9, seed=1, learning_rate=1.0)
    log = spy_batches(monkeypatch)
    OfflineRunner(mdp, controllers, 80, 0.9, seed=2, common_random_numbers=True).iterate([lr])
    r = log[0].reshape(4, 2, 3)  # (run, sign, rollout); theta +- 1e-9 u: same selections
    np.testing.assert_array_equal(r[:, 0], r[:, 1])
    assert lr.history[-1].gradient.tolist() == [0.0, 0.0]
    # without plant sharing the +u and -u episodes differ
    lr2 = make_learner(2, 'two-sided', gamma=0.9, runs=4, rollouts=3, alpha=1e-9, seed=1, learning_rate=1.0)
    OfflineRunner(mdp, controllers, 80, 0.9, seed=2, common_random_numbers=False).iterate([lr2])
    r2 = log[1].reshape(4, 2, 3)
    assert not np.array_equal(r2[:, 0], r2[:, 1])


def test_runner_counts_env_steps():
    mdp = chain_mdp(0.9)
    K, controllers = chain_controllers()
    lr = make_learner(2, 'score', gamma=0.9, episodes=5, seed=0)
    runner = OfflineRunner(mdp, controllers, 100, 0.9, seed=0)
    runner.iterate([lr])
    runner.iterate([lr])
    assert runner.episodes_done.tolist() == [10]
    assert runner.env_steps >= 10 * 8  # at least 8 moves to s_9 and the rewarded one per episode
    assert lr.iteration == 2
