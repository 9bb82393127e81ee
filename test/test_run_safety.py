"""improper-mixer-run and improper-mixer-experiment at their edges: bad paths, environment,
numbers, typos, duplicate keys and controllers are one line with exit code 2 before anything
starts; two runs at once are isolated; a SIGKILLed run leaves no node running; a killed mixer's
learning reaches result.json from its checkpoint; output JSON is strict.

The graph tests start the real executables and wait on events (files appearing, pidfds
becoming readable) with deadlines, never for a fixed time.
"""
from __future__ import annotations

import json
import os
import pathlib
import select
import signal
import socket
import struct
import subprocess
import time

import pytest

from improper_mixer import experiments, run, scenarios

ROOT = pathlib.Path(__file__).resolve().parents[1]
CONFIG = ROOT / 'config'


def read_only_dir(tmp_path) -> pathlib.Path:
    """A directory nobody may create files in: a chmod 555 one, or for root (who ignores modes)
    a directory under /sys (sysfs refuses mkdir even to root)."""
    if os.geteuid() == 0:
        return pathlib.Path('/sys/improper_mixer_test')
    d = tmp_path / 'ro'
    d.mkdir()
    d.chmod(0o555)
    return d / 'sub'


def run_main(capsys, argv):
    """run.main in this process: (exit code, stdout, stderr); argparse's exit counts too."""
    try:
        rc = run.main(argv)
    except SystemExit as exc:
        rc = exc.code
    out, err = capsys.readouterr()
    return rc, out, err


def one_line_error(err: str, prog: str = 'improper-mixer-run') -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith(f'{prog}: error: '), err
    assert 'Traceback' not in err
    return lines[0]


def scenario_variant(tmp_path, name='queues-equal', old='', new='', file='variant.yaml') -> pathlib.Path:
    text = (CONFIG / f'{name}.yaml').read_text()
    assert old in text
    path = tmp_path / file
    path.write_text(text.replace(old, new, 1))
    return path


# -- paths and environment: one line, exit 2, nothing started --------------------------------------
def test_paths_and_environment_are_refused_before_any_node(tmp_path, capsys, monkeypatch):
    afile = tmp_path / 'afile'
    afile.write_text('x')
    ro = read_only_dir(tmp_path)
    out = tmp_path / 'out'
    cases = {
        'out under a file': (['--out', str(afile / 'o'), '--no-bag'], 'not a writable directory'),
        'out is a file': (['--out', str(afile), '--no-bag'], 'exists and is not a directory'),
        'out read-only': (['--out', str(ro), '--no-bag'], 'not a writable directory'),
        'bag is a file': (['--out', str(out), '--bag', str(afile)], 'exists and is not a directory'),
        'bag read-only': (['--out', str(out), '--bag', str(ro / 'bag')], 'not a writable directory'),
        'checkpoint read-only': (['--out', str(out), '--no-bag', '--set', f'mixer.checkpoint_path={ro}/c.json'],
                                 'not a writable directory'),
        'checkpoint is a directory': (['--out', str(out), '--no-bag', '--set', f'mixer.checkpoint_path={tmp_path}'],
                                      'is a directory'),
        'result under a file': (['--out', str(out), '--no-bag', '--set', f'mixer.result_path={afile}/r.json'],
                                'not a directory'),
    }
    for label, (flags, message) in cases.items():
        rc, _, err = run_main(capsys, ['queues-equal', '--iterations', '1', *flags])
        assert rc == 2, (label, err)
        assert message in one_line_error(err), (label, err)
        assert not (out / 'logs').exists(), label  # no node was started
    monkeypatch.setenv('ROS_DOMAIN_ID', 'abc')
    rc, _, err = run_main(capsys, ['queues-equal', '--out', str(out), '--no-bag'])
    assert rc == 2 and "ROS_DOMAIN_ID='abc'" in one_line_error(err)
    monkeypatch.setenv('ROS_DOMAIN_ID', '999')
    rc, _, err = run_main(capsys, ['queues-equal', '--out', str(out), '--no-bag'])
    assert rc == 2 and 'ROS_DOMAIN_ID' in one_line_error(err)
    assert not (out / 'logs').exists()


def test_impossible_numbers_are_one_line(tmp_path, capsys):
    out = str(tmp_path / 'out')
    for flags, message in [(['--learning-rate', 'inf'], 'finite'), (['--learning-rate', 'nan'], 'finite'),
                           (['--learning-rate', '1e309'], 'finite'), (['--learning-rate', '-1'], '> 0'),
                           (['--iterations', '0'], '1..'), (['--runs', '1.5'], 'not an integer'),
                           (['--episode-length', str(1 << 40)], '1..'), (['--seed', '-3'], '0..'),
                           (['--timeout', 'nan'], 'finite'), (['--domain-id', '300'], '0..232'),
                           (['--episode-length', '100000000'], 'GiB')]:
        rc, _, err = run_main(capsys, ['queues-equal', '--out', out, '--no-bag', *flags])
        assert rc == 2, (flags, err)
        assert message in one_line_error(err), (flags, err)


def test_typos_and_duplicates_are_refused_with_the_closest_name(tmp_path, capsys):
    cases = [
        (scenario_variant(tmp_path, old='buffer: 500', new='bufer: 500', file='a.yaml'), "did you mean 'buffer'"),
        (scenario_variant(tmp_path, old='gamma: 0.9', new='gama: 0.9', file='b.yaml'), "did you mean 'gamma'"),
        (scenario_variant(tmp_path, old='queue: 2', new='queu: 2', file='c.yaml'), "did you mean 'queue'"),
        (scenario_variant(tmp_path, old='seed: 0', new='sed: 0', file='d.yaml'), "did you mean 'seed'"),
        (scenario_variant(tmp_path, old='buffer: 500', new='buffer: 500\n    buffer: 400', file='e.yaml'),
         "duplicate key 'buffer'"),
        (scenario_variant(tmp_path, old='[always_q1, always_q2]', new='[always_q1, always_q1]', file='f.yaml'),
         'always_q1 more than once'),
        (scenario_variant(tmp_path, 'cartpole-symmetric', old='gain_mode: lqr_plus_delta',
                          new='gain_mod: lqr_plus_delta',
                          file='g.yaml'), "did you mean 'gain_mode'"),
    ]
    for path, message in cases:
        rc, _, err = run_main(capsys, [str(path), '--out', str(tmp_path / 'o'), '--no-bag'])
        assert rc == 2 and message in one_line_error(err), (path.name, err)
        with pytest.raises(ValueError, match=message.replace("'", '.')):
            experiments.Experiment(str(path))
    for item, message in [('mixer.learnng_rate=1', "did you mean 'learning_rate'"),
                          ('plant.bufer=3', "did you mean 'buffer'"), ('always_q1.polcy=lqf', "did you mean 'policy'"),
                          ('all.sed=3', "did you mean 'seed'"), ('mixer.inputs.always_q1.timout=1', 'timeout')]:
        rc, _, err = run_main(capsys, ['queues-equal', '--set', item, '--out', str(tmp_path / 'o'), '--no-bag'])
        assert rc == 2 and message in one_line_error(err), (item, err)
        rc = experiments.main(['queues-equal', '--set', item, '--trials', '1', '--iterations', '0', '--no-plots',
                               '--quiet', '--out', str(tmp_path / 'x')])
        assert rc == 2 and message in one_line_error(capsys.readouterr().err, 'improper-mixer-experiment'), item
    # every shipped scenario passes the same checks, and a valid --set still works
    for name in scenarios.SCENARIOS:
        scenarios.load_scenario(name)
    rc, out, err = run_main(capsys, ['queues-equal', '--set', 'plant.buffer=7',
                                     '--set', 'mixer.inputs.always_q1.timeout=1',
                                     '--out', str(tmp_path / 'o'), '--no-bag', '--dry-run'])
    assert rc == 0 and 'nothing started' in out, err


def test_experiment_cli_sizes_are_checked(tmp_path, capsys, monkeypatch):
    base = ['--no-plots', '--quiet', '--out', str(tmp_path / 'x')]
    for flags, message in [(['chain-mdp', '--eval-episodes', '0'], '1..'),
                           (['queues-equal', '--eval-episodes', '1'], '>= 2'),
                           (['queues-equal', '--learning-rate', 'inf'], 'finite'),
                           (['queues-equal', '--episode-length', '100000000', '--trials', '2'], 'GiB'),
                           (['queues-equal', '--trials', '0'], '1..'),
                           (['queues-equal', '--gamma', '1.5'], '(0, 1)'),
                           (['queues-equal', '--theta0', 'x,y'], 'theta0'),
                           (['queues-equal', '--trials', '2', '--iterations', '2', '--eval-episodes', '10',
                             '--learning-rate', '1e308'], 'diverged')]:
        try:
            rc = experiments.main(flags + base)
        except SystemExit as exc:
            rc = exc.code
        err = capsys.readouterr().err
        assert rc == 2, (flags, err)
        assert message in one_line_error(err, 'improper-mixer-experiment'), (flags, err)
    assert not (tmp_path / 'x' / 'result.json').exists()
    # --trials 100000: announced (about 14 GiB, 3e8 plant steps); refused where the memory is not there
    exp = experiments.Experiment('queues-equal')
    need, steps = experiments.estimate_resources(exp, 100_000, 1, 2000)
    assert need > 8 * 2**30 and steps > experiments.LONG_RUN_STEPS
    experiments.check_resources(exp, 100_000, 1, 10)
    assert 'warning: about' in capsys.readouterr().err
    monkeypatch.setattr(run, 'meminfo_available', lambda: 4 * 2**30)
    rc = experiments.main(['queues-equal', '--trials', '100000', '--iterations', '1', *base])
    assert rc == 2 and 'GiB' in one_line_error(capsys.readouterr().err, 'improper-mixer-experiment')


def test_result_json_is_strict():
    assert json.loads(run.strict_json({'a': [1.0, 2.0]})) == {'a': [1.0, 2.0]}
    with pytest.raises(ValueError, match=r'theta_history\[1\]\[0\] is nan'):
        run.strict_json({'theta_history': [[0.0], [float('nan')]]})
    assert run.finite_or_none({'p': [float('inf'), 0.5]}) == {'p': [None, 0.5]}   # files.finite_or_none


def test_a_free_domain_skips_locked_and_used_ones():
    from conftest import fresh_domain
    # domains no other graph of this test run uses: improper-mixer-run's own picks (101..232) may
    # be running in the other xdist worker, with their RTPS ports bound
    candidates = [fresh_domain() for _ in range(4)]
    first, lock = run.pick_free_domain(candidates)
    try:
        # a second run (this test, as another claimant) gets another domain while the lock is held
        second, lock2 = run.pick_free_domain(candidates)
        assert second != first
        lock2.close()
        # a participant of a domain (a bound RTPS port) makes it taken even without a lock
        busy = [d for d in candidates if d != first]
        socks = []
        for d in busy:
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(('127.0.0.1', 7400 + 250 * d + 10 + 2 * 7))
            socks.append(s)
        try:
            assert all(run.domain_in_use(d) for d in busy)
            with pytest.raises(run.UsageError, match='no free ROS domain'):
                run.pick_free_domain(busy)
        finally:
            for s in socks:
                s.close()
    finally:
        lock.close()
    again, lock = run.pick_free_domain([first])
    assert again == first  # released with the file
    lock.close()


# -- the real graph ----------------------------------------------------------------------------------
def _exe(install_exe):
    return install_exe('improper-mixer-run')


def _wait_for(predicate, timeout, proc=None, what=''):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        if proc is not None and proc.poll() is not None:
            pytest.fail(f'the run ended before {what}')
        time.sleep(0.1)
    pytest.fail(f'timed out waiting for {what}')


def _children(pid: int) -> list:
    return [int(x) for x in pathlib.Path(f'/proc/{pid}/task/{pid}/children').read_text().split()]


def _wait_exit(pids, timeout) -> list:
    """pids still alive after ``timeout`` s (pidfds: woken by each exit, no polling)."""
    fds = {}
    for p in pids:
        try:
            fds[os.pidfd_open(p)] = p
        except ProcessLookupError:
            pass
    pending = set(fds)
    deadline = time.monotonic() + timeout
    while pending and time.monotonic() < deadline:
        ready, _, _ = select.select(list(pending), [], [], max(0.0, deadline - time.monotonic()))
        pending -= set(ready)
    left = [fds[f] for f in pending]
    for f in fds:
        os.close(f)
    return left


def _clock_stamps(bag) -> list:
    from improper_mixer.bag.reader import read_messages
    out = []
    for m in read_messages(bag, topics=['/clock']):
        sec, nsec = struct.unpack_from('<iI', m.data, 4)
        out.append(sec * 1_000_000_000 + nsec)
    return out


def test_two_runs_at_once_are_isolated(install_exe, tmp_path):
    procs = []
    for k in range(2):
        out = tmp_path / f'run{k}'
        cmd = [_exe(install_exe), 'queues-equal', '--iterations', '2', '--runs', '2', '--rollouts', '2',
               '--out', str(out), '--bag', str(tmp_path / f'bag{k}'), '--timeout', '150', '--no-evaluate']
        procs.append(subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                      start_new_session=True))
    texts = []
    try:
        for p in procs:
            texts.append(p.communicate(timeout=200)[0])
    finally:
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
    domains = []
    for k, (p, text) in enumerate(zip(procs, texts)):
        assert p.returncode == 0, text
        line = next(ln for ln in text.splitlines() if 'isolated: ROS_DOMAIN_ID=' in ln)
        domains.append(int(line.split('ROS_DOMAIN_ID=')[1].split(',')[0]))
        result = json.loads((tmp_path / f'run{k}' / 'result.json').read_text())
        assert result['iterations'] == 2 and len(result['theta_history']) == 3
        stamps = _clock_stamps(tmp_path / f'bag{k}')
        assert len(stamps) >= result['ticks'] > 0
        assert all(b >= a for a, b in zip(stamps, stamps[1:])), 'the bag holds two plants\' /clock'
    assert domains[0] != domains[1]


def test_sigkill_of_the_run_leaves_no_node_running(install_exe, tmp_path):
    log = open(tmp_path / 'run.log', 'w+')
    proc = subprocess.Popen([_exe(install_exe), 'queues-lqf', '--iterations', '100000', '--out', str(tmp_path / 'o'),
                             '--bag', str(tmp_path / 'bag'), '--timeout', '120'],
                            stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    kids = []
    try:
        ckpt = tmp_path / 'o' / 'checkpoint.json'
        _wait_for(ckpt.exists, 90, proc, 'the first checkpoint')
        kids = _children(proc.pid)
        assert len(kids) >= 7  # recorder, plant, 3 controllers, mixer, watchdog
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
        left = _wait_exit(kids, 30)
    finally:
        for k in kids:
            try:
                os.killpg(k, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
        log.close()
    assert left == [], f'children {left} outlived the SIGKILLed run'


def test_killed_mixer_result_comes_from_its_checkpoint(install_exe, tmp_path):
    out = tmp_path / 'o'
    proc = subprocess.Popen([_exe(install_exe), 'queues-equal', '--iterations', '100000', '--runs', '2',
                             '--rollouts', '2', '--out', str(out), '--no-bag', '--timeout', '120', '--no-evaluate'],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    try:
        ckpt = out / 'checkpoint.json'

        def two_updates():
            try:
                return json.loads(ckpt.read_text())['learner']['iteration'] >= 2
            except (OSError, ValueError, KeyError, TypeError):
                return False
        _wait_for(lambda: ckpt.exists() and two_updates(), 90, proc, 'two updates')
        mixer = next(k for k in _children(proc.pid)
                     if '__node:=mixer' in pathlib.Path(f'/proc/{k}/cmdline').read_text())
        os.kill(mixer, signal.SIGKILL)
        text = proc.communicate(timeout=60)[0]
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 1, text
    assert 'last checkpoint' in text and str(ckpt) in text
    result = json.loads((out / 'result.json').read_text())
    assert result['complete'] is False and result['from_checkpoint'] == str(ckpt)
    assert result['iterations'] >= 2 and len(result['theta_history']) == result['iterations'] + 1


def test_node_parameter_error_is_exit_2_printed_once(install_exe, tmp_path):
    proc = subprocess.run([_exe(install_exe), 'queues-equal', '--set', 'plant.mode=bogus', '--no-bag',
                           '--out', str(tmp_path), '--timeout', '90'], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert proc.stderr.count('bogus') == 1, proc.stderr
    assert "node 'plant' refused its parameters" in proc.stderr and 'Traceback' not in proc.stderr
    # what the mixer would refuse is refused before anything starts, in the mixer's words
    proc = subprocess.run([_exe(install_exe), 'queues-equal', '--set', 'mixer.estimator=bogus', '--no-bag',
                           '--out', str(tmp_path / 'b')], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and proc.stderr.count('\n') == 1, proc.stderr
    assert "mixer: parameter 'estimator' must be one of" in proc.stderr
    assert not (tmp_path / 'b' / 'logs').exists()
