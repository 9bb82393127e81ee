"""Learning through the real ROS 2 graph (separate processes): the paper's behaviours come out.

Settings are the fast graph-compatible ones found offline (README, Results): the default
response-surface estimator for queues-lqf, the score estimator with reward-to-go elsewhere. Seeds are
fixed; the tolerances are the acceptance criteria of the graph issue.
"""
from __future__ import annotations

import json
import subprocess
import sys

import pytest


def _run(tmp_path, install_exe, scenario, *args, timeout=240):
    out = tmp_path / scenario
    cmd = [install_exe('improper-mixer-run'), scenario, '--no-bag', '--out', str(out), '--quiet', *args]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    result = json.loads((out / 'result.json').read_text())
    assert all(c == 0 for c in result['settings']['exit_codes'].values()), result['settings']['exit_codes']
    return result


def test_queues_lqf_learns_longest_queue_first(ros_domain, install_exe, tmp_path):
    # The README demo's estimator (the default, response-surface), a third of its updates: offline,
    # LQF >= 0.9 from update 3 (90 ticks) on, for 10 of 10 seeds (bench/robot_time.py).
    r = _run(tmp_path, install_exe, 'queues-lqf', '--estimator', 'response-surface', '--iterations', '100',
             '--seed', '0')
    p = dict(zip(r['controllers'], r['final_probabilities']))
    print('queues-lqf through the graph:', p, 'ticks', r['ticks'], file=sys.stderr)
    assert p['lqf'] > 0.9
    assert r['ticks'] == 100 * 30
    first = next(i for i, q in enumerate(r['probability_history']) if q[r['controllers'].index('lqf')] >= 0.9)
    assert all(q[r['controllers'].index('lqf')] >= 0.9 for q in r['probability_history'][first:])
    assert first * 30 <= 5000   # the robot-time issue's target through the graph


def test_queues_equal_stays_at_the_even_mixture(ros_domain, install_exe, tmp_path):
    r = _run(tmp_path, install_exe, 'queues-equal', '--estimator', 'score', '--learning-rate', '0.001',
             '--episodes', '10', '--iterations', '20', '--seed', '1')
    assert abs(r['final_probabilities'][0] - 0.5) < 0.05
    # the mixture is stable where both corners are not: its value beats each base controller's
    values = r['figures']['values']
    print('queues-equal values:', values, file=sys.stderr)
    learned = values['learned']['value']
    assert all(learned > values[n]['value'] for n in r['controllers'])


@pytest.mark.parametrize('scenario', ['cartpole-symmetric'])
def test_cartpole_mixture_keeps_the_pole_up_longer_than_either_gain(ros_domain, install_exe, tmp_path, scenario):
    r = _run(tmp_path, install_exe, scenario, '--estimator', 'score', '--learning-rate', '0.03',
             '--episodes', '10', '--iterations', '4', '--seed', '2')
    falls = r['figures']['falls_table']['rows']
    print('falls table:', json.dumps(falls), file=sys.stderr)
    learned = falls['K_conv (learned)']
    for name in r['controllers']:
        assert learned['mean_rounds'] > falls[name]['mean_rounds']
        assert learned['falls'] < falls[name]['falls']
