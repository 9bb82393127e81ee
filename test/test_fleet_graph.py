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

from test_run import FAITHFUL, logged_run, offline_thetas, patient_inputs

CASES = {  # id: (FAITHFUL case, groups)
    'queues-equal-score-1': ('queues-equal-score', 1),
    'queues-equal-paper-2': ('queues-equal-paper', 2),
    'cartpole-falls-paper-3': ('cartpole-falls-paper', 3),
}


def fleet_cmd(install_exe, case, groups, iterations, out, *extra, bag=None):
    scenario, _, flags, _ = FAITHFUL[case]
    return [install_exe('improper-mixer-run'), scenario, '--plants', str(groups), '--iterations', str(iterations),
            *(['--bag', str(bag)] if bag else ['--no-bag']), '--no-evaluate', '--out', str(out), '--timeout', '150',
            *flags, *patient_inputs(scenario), *extra]


def expected(case, iterations):
    scenario, _, _, (mixer, plant, controllers) = FAITHFUL[case]
    return offline_thetas(scenario, iterations, mixer, plant, controllers)


def group_results(out):
    return {p.stem: json.loads(p.read_text()) for p in sorted((out / 'groups').glob('*.json'))}


@pytest.mark.parametrize('name', list(CASES))
def test_fleet_theta_sequence_is_the_offline_one(install_exe, tmp_path, name):
    case, groups = CASES[name]
    iterations = 2
    bag = tmp_path / 'bag' if groups == 2 else None
    proc = subprocess.run(fleet_cmd(install_exe, case, groups, iterations, tmp_path, bag=bag), capture_output=True,
                          text=True, timeout=180)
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
    if bag is not None:
        check_fleet_bag(bag, result, per_group)


def check_fleet_bag(bag, result, per_group):
    """The bag (read by rosbags) holds every group's loop and the learner's traffic."""
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore
    store = get_typestore(Stores.ROS2_JAZZY)
    msgs = {}
    with Reader(bag) as reader:
        for conn, _, raw in reader.messages():
            msgs.setdefault(conn.topic, []).append(store.deserialize_cdr(raw, conn.msgtype))
    ns = '/queues_equal'
    results = [json.loads(m.data) for m in msgs[f'{ns}/learner/results']]
    logs = bag.parent / 'logs'
    unacked = [ln for f in sorted(logs.rglob('*.log')) for ln in f.read_text().splitlines()
               if 'not every subscriber acknowledged' in ln] if logs.exists() else []
    assert len(results) == result['episodes'], (sorted((r['group'], r['iteration'], r['index']) for r in results),
                                                 unacked)
    assert sum(r['ticks'] for r in results) == result['ticks']
    plans = [json.loads(m.data) for m in msgs[f'{ns}/learner/plans']]
    assert {(p['iteration'], p['index']) for p in plans} == {(r['iteration'], r['index']) for r in results}
    thetas = [json.loads(m.data) for m in msgs[f'{ns}/learner/theta']]
    assert thetas[-1]['finished'] and thetas[-1]['theta'] == result['theta_history'][-1]
    for g, res in per_group.items():
        assert len(msgs[f'{ns}/{g}/plant/command']) == res['ticks']
        assert len(msgs[f'{ns}/{g}/clock']) >= res['ticks']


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
    with logged_run(cmd, tmp_path / 'run.log') as proc:
        # the moment update 1 is made, every group has just been given a plan of iteration 1
        _wait_for(tmp_path / 'logs' / 'learner.log', 'update 1:', proc)
        _kill_group(tmp_path, 'group_2')
        rc = proc.wait(120)
    text = (tmp_path / 'run.log').read_text()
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
    with logged_run(cmd, tmp_path / 'run1.log') as proc:
        _wait_for(tmp_path / 'logs' / 'learner.log', 'update 1:', proc)
        checkpoint = json.loads((tmp_path / 'checkpoint.json').read_text())
        pids = json.loads((tmp_path / 'pids.json').read_text())
        os.killpg(pids['learner'], signal.SIGKILL)
        rc = proc.wait(60)
    assert rc == 1
    assert checkpoint['learner']['iteration'] >= 1
    # the same command, resuming the learner: it replays the interrupted iteration with new groups
    proc = subprocess.run(cmd + ['--set', 'learner.resume=true'], capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert 'resumed from' in (tmp_path / 'logs' / 'learner.log').read_text()
    result = json.loads((tmp_path / 'result.json').read_text())
    want, _ = expected(case, iterations)
    assert result['theta_history'] == want


@pytest.mark.parametrize('args,match', [
    (['-p', 'controllers:=[a, b]', '-p', 'estimator:=bogus'], "parameter 'estimator' must be one of"),
    (['-p', 'controllers:=[a, b]', '-p', 'group_timeout:=0.0'], "parameter 'group_timeout' must be > 0"),
    (['-p', 'controllers:=[a, b]', '-p', 'grup_timeout:=1.0'], "did you mean 'group_timeout'"),
    ([], "parameter 'controllers' must list at least one controller name"),
])
def test_the_learner_node_refuses_bad_parameters_with_one_line(ros_domain, install_exe, args, match):
    proc = subprocess.run([install_exe('learner'), '--ros-args', *args], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    errors = [line for line in proc.stderr.splitlines() if 'error' in line]
    assert len(errors) == 1 and match in errors[0], proc.stderr


def test_a_recorder_that_joins_late_gets_the_plans_and_results_sent_before_it(install_exe, ros_domain, tmp_path):
    """`plans` and `results` are offered transient-local with a history: a recorder started after
    the first update (it subscribes transient-local because every writer offers it, as rosbag2
    does) still records every plan and result of the run, those of iteration 0 included."""
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore
    iterations = 60   # ~6 s of updates after the first: the recorder's start-up and discovery fit in
    cmd = fleet_cmd(install_exe, 'queues-equal-paper', 2, iterations, tmp_path, '--domain-id', str(ros_domain))
    log = open(tmp_path / 'run.log', 'w+')
    run = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    recorder = None
    bag = tmp_path / 'late'
    topics = [f'/queues_equal/learner/{t}' for t in ('plans', 'results')]
    try:
        _wait_for(tmp_path / 'logs' / 'learner.log', 'update 1:', run)
        recorder = subprocess.Popen(
            [install_exe('recorder'), '--ros-args', '-p', f'bag:={bag}', '-p', f'topics:=[{", ".join(topics)}]',
             '-p', 'types:=[std_msgs/msg/String, std_msgs/msg/String]'],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
        rc = run.wait(150)
        assert rc == 0, (tmp_path / 'run.log').read_text()
    finally:
        for p in (run, recorder):
            if p is not None and p.poll() is None:
                os.killpg(p.pid, signal.SIGINT)
        if recorder is not None:
            out = recorder.communicate(timeout=30)[0]
        log.close()
    assert recorder.returncode == 0, out
    result = json.loads((tmp_path / 'result.json').read_text())
    store = get_typestore(Stores.ROS2_JAZZY)
    got = {t: [] for t in topics}
    with Reader(bag) as reader:
        for conn, _, raw in reader.messages():
            got[conn.topic].append(json.loads(store.deserialize_cdr(raw, conn.msgtype).data))
    plans, results = got[topics[0]], got[topics[1]]
    assert results and min(r['iteration'] for r in results) == 0, 'the results sent before the recorder started'
    assert len({(r['iteration'], r['index']) for r in results}) == result['episodes']
    assert {(p['iteration'], p['index']) for p in plans} == {(r['iteration'], r['index']) for r in results}
