"""The orchestrator ``improper-mixer-run``: faithful transport, the single-process layout, SIGINT, CLI.

The faithful transport check: for the same seed and estimator, a short lockstep run through the
real graph gives the same theta sequence as the offline batch run
(:class:`improper_mixer.rollout.OfflineRunner` without common random numbers, the learner from
:func:`improper_mixer.scenarios.learner_from_params`) -- exactly, not only to 1e-12.
"""
from __future__ import annotations

import contextlib
import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from improper_mixer import scenarios
from improper_mixer.rollout import OfflineRunner

ROOT = pathlib.Path(__file__).resolve().parents[1]


def offline_thetas(scenario: str, iterations: int, mixer=None, plant=None, controllers=None):
    """theta after each update of the offline batch run of a scenario with these overrides."""
    sc = scenarios.load_scenario(scenario).with_overrides(mixer=mixer, plant=plant)
    for name, params in sc.controllers:
        params.update((controllers or {}).get(name, {}))
    m = sc.mixer
    learner = scenarios.learner_from_params(len(sc.controllers), m)
    runner = OfflineRunner(sc.build_plant(), sc.build_controllers(), int(m['episode_length']), float(m['gamma']),
                           seed=int(m['seed']), dwell_ticks=int(m['dwell_ticks']), common_random_numbers=False)
    thetas = [learner.theta.tolist()]
    for _ in range(iterations):
        runner.iterate([learner])
        thetas.append(learner.theta.tolist())
    return thetas, runner.env_steps


def run_cli(install_exe, args, out, timeout=150):
    cmd = [install_exe('improper-mixer-run'), *args, '--out', str(out), '--timeout', str(timeout - 30)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=dict(os.environ))
    result = json.loads((out / 'result.json').read_text()) if (out / 'result.json').exists() else None
    return proc, result


ZERO_GAIN = {'gain_mode': 'given', 'gain': [0.0, 0.0, 0.0, 0.0]}
FAITHFUL = {
    # id: (scenario, layout, CLI flags, offline overrides: mixer, plant, controllers)
    'queues-equal-paper': ('queues-equal', 'processes', ['--estimator', 'paper', '--runs', '2', '--rollouts', '2'],
                           ({'estimator': 'paper', 'runs': 2, 'rollouts': 2}, None, None)),
    'queues-equal-score': ('queues-equal', 'processes', ['--estimator', 'score', '--episodes', '4',
                                                         '--learning-rate', '0.001'],
                           ({'estimator': 'score', 'episodes': 4, 'learning_rate': 0.001}, None, None)),
    # episodes that end early (the pole falls under a zero gain): terminated rewards, shorter episodes
    'cartpole-falls-paper': ('cartpole-asymmetric', 'processes',
                             ['--runs', '2', '--rollouts', '2', '--episode-length', '80',
                              '--set', 'plant.reward=alive', '--set', 'k_opt.gain_mode=given',
                              '--set', 'k_opt.gain=[0.0, 0.0, 0.0, 0.0]'],
                             ({'runs': 2, 'rollouts': 2, 'episode_length': 80},
                              {'reward': 'alive', 'episode_length': 80}, {'k_opt': ZERO_GAIN})),
    'path-graph-single-paper': ('path-graph', 'single', ['--estimator', 'paper', '--runs', '2', '--rollouts', '2',
                                                         '--episode-length', '20'],
                                ({'estimator': 'paper', 'runs': 2, 'rollouts': 2, 'episode_length': 20},
                                 {'episode_length': 20}, None)),
    'nonstationary-single-score': ('queues-nonstationary', 'single',
                                   ['--estimator', 'score', '--episodes', '3', '--seed', '5',
                                    '--set', 'plant.schedule_episodes=[2, 5]'],
                                   ({'estimator': 'score', 'episodes': 3, 'seed': 5},
                                    {'schedule_episodes': [2, 5], 'seed': 5}, None)),
}


# A controller that misses its tick deadline is masked and the tick redrawn (tested in
# test_faults): the numbers then differ from the offline run by design. A loaded test machine
# (two xdist workers, a 3-group fleet: 13 processes on 2 cores) starved one past the default
# 0.5 s, so the bit-for-bit tests give the controllers 10 s: a slow tick waits, none is masked.
FAITHFUL_DEADLINE_S = 10.0


def patient_inputs(scenario: str) -> list:
    """``--set mixer.inputs.<c>.timeout=FAITHFUL_DEADLINE_S`` for each controller of the scenario."""
    from improper_mixer import scenarios
    return [a for name in scenarios.load_scenario(scenario).controller_names
            for a in ('--set', f'mixer.inputs.{name}.timeout={FAITHFUL_DEADLINE_S}')]


@pytest.mark.parametrize('case', list(FAITHFUL))
def test_faithful_transport_graph_equals_offline(ros_domain, install_exe, tmp_path, case):
    scenario, layout, flags, (mixer, plant, controllers) = FAITHFUL[case]
    iterations = 3 if 'falls' not in case else 2
    proc, result = run_cli(install_exe, [scenario, '--iterations', str(iterations), '--no-bag', '--layout', layout,
                                         *flags, *patient_inputs(scenario)], tmp_path)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    expect, steps = offline_thetas(scenario, iterations, mixer, plant, controllers)
    got = result['theta_history']
    assert len(got) == iterations + 1
    assert np.max(np.abs(np.array(got) - np.array(expect))) <= 1e-12
    assert got == expect  # in fact bit for bit
    assert result['env_steps'] == steps
    if 'falls' in case:
        assert steps < result['episodes'] * 80  # some episodes did end early
    assert result['final_probabilities_std'] == [0.0] * len(result['controllers'])
    support = [result['controllers'].index(n) for n in result['support']]
    assert result['c_bar'] == min(min(p[i] for i in support) for p in result['probability_history'])


@contextlib.contextmanager
def logged_run(cmd, log_path):
    """``cmd`` (improper-mixer-run) in a session of its own, stdout and stderr to ``log_path``;
    the session is SIGKILLed (by the run's PID) if it still runs when the block ends."""
    with open(log_path, 'w') as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        try:
            yield proc
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)


def test_sigint_stops_every_node_cleanly(ros_domain, install_exe, tmp_path):
    cmd = [install_exe('improper-mixer-run'), 'queues-lqf', '--iterations', '100000', '--out', str(tmp_path),
           '--bag', str(tmp_path / 'bag'), '--timeout', '120']
    with logged_run(cmd, tmp_path / 'run.log') as proc:
        mixer_log = tmp_path / 'logs' / 'mixer.log'
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if mixer_log.exists() and 'graph is up' in mixer_log.read_text():
                break
            assert proc.poll() is None, 'the run ended early'
            time.sleep(0.2)
        else:
            pytest.fail('the mixer never started learning')
        time.sleep(1.0)
        os.kill(proc.pid, signal.SIGINT)  # the orchestrator only: it stops the rest
        rc = proc.wait(60)
    text = (tmp_path / 'run.log').read_text()
    assert rc == 130, text
    result = json.loads((tmp_path / 'result.json').read_text())
    codes = result['settings']['exit_codes']
    assert set(codes) == {'recorder', 'plant', 'mixer', 'always_q1', 'always_q2', 'lqf'}
    assert all(c == 0 for c in codes.values()), (codes, text)
    assert 'did not stop' not in text and result['complete'] is False
    assert result['ticks'] > 0
    assert (tmp_path / 'bag' / 'metadata.yaml').exists()


def test_cli_errors_are_reported(install_exe, tmp_path):
    exe = install_exe('improper-mixer-run')
    p = subprocess.run([exe, 'no-such-scenario', '--out', str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and 'unknown scenario' in p.stderr and 'queues-lqf' in p.stderr
    p = subprocess.run([exe, 'queues-equal', '--set', 'nobody.x=1', '--out', str(tmp_path)], capture_output=True,
                       text=True, timeout=60)
    assert p.returncode == 2 and 'nobody' in p.stderr
    p = subprocess.run([exe, 'queues-equal', '--set', 'oops', '--out', str(tmp_path)], capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 2 and 'node.param=value' in p.stderr


def test_overrides_file_beats_the_scenario_sections():
    """-p would lose against /**/mixer in the scenario file; the generated file must win."""
    from improper_mixer import run
    sc = scenarios.load_scenario('queues-equal')
    args = run._parser().parse_args(['queues-equal', '--runs', '2', '--learning-rate', '1', '--seed', '4',
                                     '--set', 'plant.buffer=7', '--set', 'all.episode_length=12'])
    plan = run.build_plan(sc, args, '/tmp/x.json', None)
    by = {s.name: s for s in plan}
    assert by['mixer'].params['runs'] == 2 and by['mixer'].params['learning_rate'] == 1.0
    assert isinstance(by['mixer'].params['learning_rate'], float)
    assert by['plant'].params == {'seed': 4, 'episode_length': 12, 'buffer': 7}
    assert 'use_sim_time' not in by['plant'].params and by['always_q1'].params['use_sim_time'] is True
    import yaml
    doc = yaml.safe_load(run.overrides_yaml(plan, '/queues_equal'))
    assert doc['/queues_equal/mixer']['ros__parameters']['runs'] == 2
    assert [s.exe for s in plan] == ['queue_sim', 'queue_controller', 'queue_controller', 'mixer']


def test_launch_files_compile():
    files = sorted((ROOT / 'launch').glob('*.launch.py'))
    assert {f.name for f in files} == {f'{s}.launch.py' for s in scenarios.SCENARIOS} | {'fleet.launch.py'}
    for f in files + [ROOT / 'launch' / '_scenario_launch.py', ROOT / 'launch' / '_fleet_launch.py']:
        compile(f.read_text(), str(f), 'exec')  # a syntax check that writes no .pyc
    sys.path.insert(0, str(ROOT / 'launch'))
    try:
        import _scenario_launch as helper
        spec = helper.node_specs('queues-lqf')
        assert [n['name'] for n in spec] == ['plant', 'always_q1', 'always_q2', 'lqf', 'mixer']
        assert spec[0]['executable'] == 'queue_sim' and spec[-1]['executable'] == 'mixer'
        assert all(n['namespace'] == 'queues_lqf' for n in spec)
    finally:
        sys.path.remove(str(ROOT / 'launch'))


def test_failing_node_is_reported_with_its_log(ros_domain, install_exe, tmp_path):
    proc, result = run_cli(install_exe, ['queues-equal', '--set', 'plant.plant=bogus', '--no-bag'], tmp_path, timeout=90)
    assert proc.returncode == 2  # a configuration error, as the node's own exit code says
    assert "node 'plant' refused its parameters" in proc.stderr and 'parameter plant must be one of' in proc.stderr
    assert proc.stderr.count('parameter plant must be one of') == 1  # once, not the log tail too
    assert str(tmp_path / 'logs' / 'plant.log') in proc.stderr
    assert result is None  # the mixer never ran


def test_set_all_reaches_every_node_that_takes_the_parameter_and_no_other():
    from improper_mixer import run
    sc = scenarios.load_scenario('queues-equal')
    args = run._parser().parse_args(['queues-equal', '--set', 'all.mode=realtime', '--set', 'all.rate=50'])
    by = {s.name: s for s in run.build_plan(sc, args, '/tmp/x.json', None)}
    assert by['plant'].params['mode'] == by['mixer'].params['mode'] == 'realtime'
    assert by['mixer'].params['rate'] == 50.0 and isinstance(by['mixer'].params['rate'], float)
    assert 'mode' not in by['always_q1'].params and 'rate' not in by['always_q2'].params   # a controller has none
