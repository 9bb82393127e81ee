"""Tests of the offline experiment CLI (improper_mixer.experiments): fast, small runs only."""
from __future__ import annotations

import json

import numpy as np
import pytest

from improper_mixer import experiments as ex

REQUIRED_KEYS = {
    'experiment', 'controllers', 'final_probabilities', 'final_probabilities_std', 'c_bar', 'c_bar_t',
    'env_steps', 'seed', 'settings', 'iterations', 'trials', 'wall_time_s', 'support', 'values',
    'probabilities_mean', 'probabilities_std', 'paper',
}
VOLATILE = {'wall_time_s', 'train_time_s', 'out', 'figures'}


def _strip(result):
    return {k: v for k, v in result.items() if k not in VOLATILE}


def test_cli_chain_mdp_exact_writes_result_and_plots(tmp_path, capsys):
    out = tmp_path / 'chain'
    rc = ex.main(['chain-mdp', '--estimator', 'exact', '--iterations', '6', '--trials', '3',
                  '--out', str(out), '--quiet', '--theta0', 'random'])
    assert rc == 0
    assert 'chain-mdp' in capsys.readouterr().out
    result = json.loads((out / 'result.json').read_text())
    assert REQUIRED_KEYS <= set(result)
    assert {'v_star', 'pi_star', 'value_grid', 'paper_chain_values', 'value_mean'} <= set(result)
    assert result['controllers'] == ['K1', 'K2']
    assert result['settings']['estimator'] == 'exact'
    assert result['env_steps'] == 0  # the exact gradient needs no rollouts
    assert len(result['c_bar_t']) == 7 and len(result['probabilities_mean']) == 7
    assert np.isclose(sum(result['final_probabilities']), 1.0)
    assert result['support'] == ['K1', 'K2']  # pi* = (1/2, 1/2)
    np.testing.assert_allclose(result['pi_star'], [0.5, 0.5], atol=1e-6)
    # c_bar is the minimum over trials and rounds of c_bar_t's per-trial running minimum
    assert result['c_bar'] <= min(result['c_bar_t']) + 1e-12
    assert all(np.diff(result['c_bar_t']) <= 1e-12)  # a running minimum never increases
    for png in ('probabilities.png', 'c_bar.png', 'learning.png', 'values.png', 'value_grid.png'):
        assert (out / png).stat().st_size > 1000, png
    hist = np.load(out / 'history.npz')
    assert hist['probabilities'].shape == (7, 3, 2)
    # the exact gradient with its default step converges to pi* within a few updates
    assert abs(result['final_probabilities'][0] - 0.5) < 0.05


def test_nonconcavity_moves_towards_the_optimal_corner():
    r = ex.run_experiment('nonconcavity', trials=2, iterations=30, estimator='exact', write=False,
                          progress=False)
    assert r['support'] == ['K2']
    gamma = r['settings']['gamma']
    assert np.isclose(r['v_star'], 9 / 16 * gamma)
    assert r['values']['K1']['value'] == pytest.approx(gamma / 16)
    assert r['values']['K2']['value'] == pytest.approx(9 * gamma / 16)
    check = r['nonconcavity_check']
    assert check['non_concave']
    assert check['direct']['V(midpoint)'] == pytest.approx(gamma / 4)
    # from (1/2, 1/2) the exact gradient ascends towards K2
    assert r['final_probabilities'][1] > 0.8
    assert r['value_mean'][-1] > r['value_mean'][0]


def test_nonconcavity_with_paper_estimator_runs_rollouts():
    r = ex.run_experiment("nonconcavity", trials=2, iterations=2, write=False, progress=False, estimator="paper",
                          eval_episodes=50, grid_points=5)
    assert r['settings']['estimator'] == 'paper' and r['settings']['learning_rate'] == 1e-4
    assert r['settings']['runs'] == 10 and r['settings']['rollouts'] == 10
    assert r['episodes_per_update'] == 100
    # every episode is at least one step; the MDP terminates after 2 ticks
    assert 2 * 2 * 100 <= r['env_steps'] <= 2 * 2 * 100 * 2


def test_exact_estimator_refused_for_plant_scenarios():
    with pytest.raises(ValueError, match='finite MDPs'):
        ex.Experiment('queues-equal', estimator='exact')
    with pytest.raises(ValueError, match='unknown experiment'):
        ex.Experiment('no-such-thing')
    assert ex.main(['chain-mdp', '--theta0', 'sideways', '--iterations', '1', '--trials', '1',
                    '--no-plots', '--quiet', '--out', '/dev/null/x']) == 2


def test_parse_set():
    assert ex.parse_set(['plant.reward=alive', 'k_plus.delta_seed=26', 'mixer.gamma=0.99']) == {
        'plant': {'reward': 'alive'}, 'k_plus': {'delta_seed': 26}, 'mixer': {'gamma': 0.99}}
    with pytest.raises(ValueError):
        ex.parse_set(['nodot=1'])


def test_determinism_same_seed_same_numbers(tmp_path):
    kw = dict(trials=2, iterations=3, write=False, progress=False, eval_episodes=40, grid_points=5,
              estimator='score', learning_rate=0.5, theta0='random')
    a = ex.run_experiment('chain-mdp', seed=7, **kw)
    b = ex.run_experiment('chain-mdp', seed=7, **kw)
    assert json.dumps(_strip(a), sort_keys=True) == json.dumps(_strip(b), sort_keys=True)
    c = ex.run_experiment('chain-mdp', seed=8, **kw)
    assert c['final_probabilities_per_trial'] != a['final_probabilities_per_trial']


def test_evaluate_mixture_chain():
    r = ex.evaluate_mixture('chain-mdp', [0.5, 0.5], seed=0)
    assert r['values']['learned']['value'] == pytest.approx(r['v_star'])
    assert r['learned_gap'] == pytest.approx(0.0, abs=1e-9)
    with pytest.raises(ValueError):
        ex.evaluate_mixture('chain-mdp', [0.7, 0.7])


def test_queues_equal_two_iterations_two_trials(tmp_path):
    pytest.importorskip('sim_nodes.queues')
    out = tmp_path / 'q'
    r = ex.run_experiment('queues-equal', trials=2, iterations=2, out=out, progress=False,
                          eval_episodes=50, grid_points=5)
    assert REQUIRED_KEYS <= set(r)
    assert r['controllers'] == ['always_q1', 'always_q2']
    assert r['support'] == ['always_q1', 'always_q2']
    # the paper's GradEst: 10 runs x 10 rollouts of lt = 30 ticks per update, no terminal states
    assert r['env_steps'] == 2 * 2 * 100 * 30
    assert r['settings']['learning_rate'] == 1e-4
    assert 'lqf (reference)' in r['values']
    assert r['always_serve_cost_bound']['always_q1'] == pytest.approx(0.49 * 0.9 / 0.1 ** 2)
    assert (out / 'result.json').exists() and (out / 'probabilities.png').exists()
    # determinism on a plant scenario too
    r2 = ex.run_experiment('queues-equal', trials=2, iterations=2, write=False, progress=False,
                           eval_episodes=50, grid_points=5)
    assert json.dumps(_strip(r), sort_keys=True) == json.dumps(_strip(r2), sort_keys=True)


def test_cartpole_two_iterations_falls_table():
    pytest.importorskip('sim_nodes.cartpole')
    r = ex.run_experiment('cartpole-symmetric', trials=2, iterations=2, write=False, progress=False,
                          eval_episodes=20, grid_points=3, falls_trials=5, falls_horizon=50)
    rows = r['falls_table']['rows']
    assert {'k_minus', 'k_plus', 'K_conv (learned)'} <= set(rows)
    assert all(0 <= row['falls'] <= 5 and 0 < row['mean_rounds'] <= 50 for row in rows.values())
    assert r['settings']['rescale'] == 10.0
