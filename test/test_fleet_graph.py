"""Many plants, one learner, through the real graph: ``improper-mixer-run SCENARIO --plants N``.

For a seed the learner's theta sequence is the offline run's, bit for bit, for N = 1, 2, 3 (the
score and paper estimators on queues-equal, cartpole episodes that end early), when a group is
killed mid-run (its plan goes to another group) and when the learner is killed and resumed from its
checkpoint. Faults are injected by PID (``DIR/pids.json``), never by name.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import time

import pytest

from test_run import FAITHFUL, offline_thetas

CASES = {  # id: (FAITHFUL case, groups)
    'queues-equal-score-1': ('queues-equal-score', 1),
    'queues-equal-paper-2': ('queues-equal-paper', 2),
    'cartpole-falls-paper-3': ('cartpole-falls-paper', 3),
}


def fleet_cmd(install_exe, case, groups, iterations, out, *extra):
    scenario, _, flags, _ = FAITHFUL[case]
    return [install_exe('improper-mixer-run'), scenario, '--plants', str(groups), '--iterations', str(iterations),
            '--no-bag', '--no-evaluate', '--out', str(out), '--timeout', '150', *flags, *extra]


def expected(case, iterations):
    scenario, _, _, (mixer, plant, controllers) = FAITHFUL[case]
    return offline_thetas(scenario, iterations, mixer, plant, controllers)


def group_results(out):
    return {p.stem: json.loads(p.read_text()) for p in sorted((out / 'groups').glob('*.json'))}


@pytest.mark.parametrize('name', list(CASES))
def test_fleet_theta_sequence_is_the_offline_one(install_exe, tmp_path, name):
    case, groups = CASES[name]
    iterations = 2
    proc = subprocess.run(fleet_cmd(install_exe, case, groups, iterations, tmp_path), capture_output=True, text=True,
                          timeout=180)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    result = json.loads((tmp_path / 'result.json').read_text())
    want, steps = expected(case, iterations)
    assert result['theta_history'] == want          # bit for bit
    assert result['ticks'] == steps                 # the learner counted exactly the offline plant steps
    per_group = group_results(tmp_path)
    assert sorted(per_group) == [f'group_{i}' for i in range(groups)]
    assert sum(g['episodes'] for g in per_group.values()) == result['episodes']
    if groups > 1:  # every group took part
        assert all(g['episodes'] > 0 for g in per_group.values()), per_group
    if 'falls' in case:
        assert steps < result['episodes'] * 80      # some episodes did end early
    assert result['fleet']['ignored_results'] == 0


def _wait_for(path, text, proc, deadline_s=90):
    deadline = time.monotonic() + deadline_s
    while time.monotonic() < deadline:
        if path.exists() and text in path.read_text():
            return
        assert proc.poll() is None, f'the run ended before {path.name} said {text!r}'
        time.sleep(0.05)
    pytest.fail(f'{path} never said {text!r}')


def _kill_group(out, group):
    pids = json.loads((out / 'pids.json').read_text())
    for key, pid in pids.items():
        if key.startswith(f'{group}/'):
            os.killpg(pid, signal.SIGKILL)   # each node is its own process group (by PID)


def test_a_group_killed_mid_run_loses_its_plan_and_the_numbers_stay(install_exe, tmp_path):
    case = 'queues-equal-score'
    iterations = 3
    cmd = fleet_cmd(install_exe, case, 3, iterations, tmp_path, '--set', 'mixer.episodes=6', '--episode-length', '100',
                    '--set', 'learner.group_timeout=2.0')
    log = open(tmp_path / 'run.log', 'w+')
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        # the moment update 1 is made, every group has just been given a plan of iteration 1
        _wait_for(tmp_path / 'logs' / 'learner.log', 'update 1:', proc)
        _kill_group(tmp_path, 'group_2')
        rc = proc.wait(120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        log.seek(0)
        text = log.read()
        log.close()
    assert rc == 1, text   # nodes died: reported, not hidden
    assert "node 'group_2/mixer' failed" in text
    result = json.loads((tmp_path / 'result.json').read_text())
    _, _, _, (mixer, plant, controllers) = FAITHFUL[case]
    want, steps = offline_thetas('queues-equal', iterations, {**mixer, 'episodes': 6, 'episode_length': 100},
                                 {'episode_length': 100}, controllers)
    assert result['theta_history'] == want
    assert result['fleet']['reassigned'] >= 1
    learner_log = (tmp_path / 'logs' / 'learner.log').read_text()
    assert 'group /queues_equal/group_2/mixer sent nothing for 2.0 s: its plan' in learner_log


def test_the_learner_killed_and_resumed_from_its_checkpoint_gives_the_same_numbers(install_exe, tmp_path):
    case = 'queues-equal-paper'
    iterations = 3
    cmd = fleet_cmd(install_exe, case, 2, iterations, tmp_path)
    log = open(tmp_path / 'run1.log', 'w+')
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        _wait_for(tmp_path / 'logs' / 'learner.log', 'update 1:', proc)
        checkpoint = json.loads((tmp_path / 'checkpoint.json').read_text())
        pids = json.loads((tmp_path / 'pids.json').read_text())
        os.killpg(pids['learner'], signal.SIGKILL)
        rc = proc.wait(60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        log.close()
    assert rc == 1
    assert checkpoint['learner']['iteration'] >= 1
    # the same command, resuming the learner: it replays the interrupted iteration with new groups
    proc = subprocess.run(cmd + ['--set', 'learner.resume=true'], capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert 'resumed from' in (tmp_path / 'logs' / 'learner.log').read_text()
    result = json.loads((tmp_path / 'result.json').read_text())
    want, _ = expected(case, iterations)
    assert result['theta_history'] == want
