"""Property: whatever scenario file and flags a user gives, ``improper-mixer-run`` (up to the point
where nodes would start: ``--dry-run``) and ``improper-mixer-experiment`` (tiny sizes) end in a
result or in one error line with exit code 2 -- never a traceback.

The scenario files are the shipped ones mutated the way users get them wrong: a misspelt key, a
key given twice, a value of the wrong type or out of range (NaN, inf, 1e308, negative, a list, a
string), a missing key or section, a controller listed twice, text that is not YAML at all.
"""
from __future__ import annotations

import pathlib

import pytest
import yaml
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from improper_mixer import experiments, run, scenarios

ROOT = pathlib.Path(__file__).resolve().parents[1]
CONFIG = ROOT / 'config'

ODD_NUMBERS = st.sampled_from([0, -1, 1, 2, 3, 7, 30, 1.5, -0.5, 1e308, -1e308, float('nan'), float('inf'),
                               10 ** 12, 2 ** 63, 1e-320])
ODD_VALUES = st.one_of(ODD_NUMBERS, st.sampled_from(['', 'x', 'bogus', 'paper', 'true', '[1', None, True, False,
                                                     [], [1, 2], ['a'], [0.5, 'x'], {'a': 1}, {}]),
                       st.text(max_size=8))
SMALL_VALUES = st.one_of(st.sampled_from([0, -1, 1, 2, 3, 0.5, -0.5, float('nan'), float('inf'), 1e308]),
                         st.sampled_from(['', 'x', 'bogus', None, True, [], [1, 2], ['a'], {'a': 1}]))


def _typo(rng_key: str, k: int) -> str:
    if len(rng_key) < 2:
        return rng_key + 'x'
    i = k % len(rng_key)
    return rng_key[:i] + rng_key[i + 1:]


@st.composite
def scenario_texts(draw, values=ODD_VALUES):
    """A shipped scenario file, mutated once or twice (or replaced by junk)."""
    name = draw(st.sampled_from(['queues-equal', 'queues-lqf', 'cartpole-symmetric', 'path-graph']))
    text = (CONFIG / f'{name}.yaml').read_text()
    if draw(st.integers(0, 19)) == 0:
        return draw(st.sampled_from(['', '- a\n- b\n', 'a: [', ':\n', '/**: 3\n', '\x00\x01', 'plant: {}\n',
                                     '/**/plant:\n  ros__parameters: [1]\n']))
    doc = yaml.safe_load(text)
    for _ in range(draw(st.integers(1, 2))):
        section = draw(st.sampled_from(sorted(doc)))
        params = doc[section].setdefault('ros__parameters', {}) if isinstance(doc[section], dict) else None
        op = draw(st.sampled_from(['typo', 'value', 'delete', 'dup_key', 'controllers', 'drop_section', 'new_key']))
        if params is None or not isinstance(params, dict) or not params:
            op = 'drop_section'
        key = draw(st.sampled_from(sorted(params))) if params else None
        if op == 'typo':
            params[_typo(key, draw(st.integers(0, 20)))] = params.pop(key)
        elif op == 'value':
            params[key] = draw(values)
        elif op == 'delete':
            del params[key]
        elif op == 'new_key':
            new_key = draw(st.sampled_from(['bufer', 'gama', 'learnng_rate', 'x', 'inputs', 'kind', 'plant']))
            params[new_key] = draw(values)
        elif op == 'controllers' and '/**/mixer' in doc:
            names = list(doc['/**/mixer']['ros__parameters'].get('controllers') or [])
            doc['/**/mixer']['ros__parameters']['controllers'] = draw(st.sampled_from(
                [names + names[:1], [], names[:1], names + ['ghost'], ['plant'] + names, [1, 2], 'always_q1']))
        elif op == 'drop_section':
            doc.pop(section)
        out = yaml.safe_dump(doc, sort_keys=False, allow_unicode=True)
        if op == 'dup_key' and key is not None:
            dumped = yaml.safe_dump({key: params[key]}, default_flow_style=True).strip().strip('{}')
            out = out.replace('  ros__parameters:\n', f'  ros__parameters:\n    {dumped}\n    {dumped}\n', 1)
        text = out
        doc = yaml.safe_load(text) if op != 'dup_key' else doc
        if not isinstance(doc, dict) or not doc:
            break
    return text


FLAG_VALUES = st.sampled_from(['0', '1', '2', '-1', '1.5', 'nan', 'inf', '-inf', '1e308', '1e309', 'abc', '',
                               '100000000', str(2 ** 40)])
SETS = st.one_of(
    st.sampled_from(['mixer.learning_rate=1', 'mixer.learnng_rate=1', 'plant.buffer=7', 'plant.bufer=7', 'all.seed=3',
                     'all.sed=3', 'nobody.x=1', 'oops', 'mixer.=1', '.x=1', 'mixer.gamma=[1', 'mixer.runs=2',
                     'mixer.checkpoint_path=/proc/version/c.json', 'mixer.inputs.x.timeout=1', 'recorder.x=1']),
    st.builds(lambda n, k, v: f'{n}.{k}={v}', st.sampled_from(['plant', 'mixer', 'all']),
              st.sampled_from(['seed', 'episode_length', 'gamma', 'runs', 'buffer', 'x']), FLAG_VALUES))


@st.composite
def run_flags(draw):
    flags = []
    for flag in draw(st.lists(st.sampled_from(['--iterations', '--seed', '--estimator', '--learning-rate', '--episodes',
                                               '--runs', '--rollouts', '--episode-length', '--domain-id', '--timeout',
                                               '--layout', '--set', '--bag']), max_size=4, unique=True)):
        if flag == '--set':
            for item in draw(st.lists(SETS, min_size=1, max_size=2)):
                flags += ['--set', item]
        elif flag == '--estimator':
            flags += [flag, draw(st.sampled_from(['paper', 'score', 'two-sided', 'exact', 'bogus']))]
        elif flag == '--layout':
            flags += [flag, draw(st.sampled_from(['processes', 'single', 'x']))]
        elif flag == '--bag':
            flags += [flag, draw(st.sampled_from(['/proc/version', '/proc/version/b', 'BAG']))]
        else:
            flags += [flag, draw(FLAG_VALUES)]
    return flags


def _outcome(capsys, call, prog):
    try:
        rc = call()
    except SystemExit as exc:
        rc = exc.code
    out, err = capsys.readouterr()
    assert 'Traceback' not in out + err
    assert rc in (0, 2), (rc, out, err)
    if rc == 2:
        lines = [ln for ln in err.splitlines() if ln.strip() and 'warning:' not in ln]
        assert len(lines) == 1 and lines[0].startswith(f'{prog}: error: '), err
        event(lines[0].split(': error: ', 1)[1][:28])
    else:
        event('accepted')
    return rc, out, err


FUZZ = settings(max_examples=300, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)


@FUZZ
@given(text=st.one_of(st.none(), scenario_texts()), flags=st.one_of(st.just([]), run_flags()))
def test_run_cli_is_a_plan_or_one_line(tmp_path_factory, capsys, text, flags):
    tmp = tmp_path_factory.mktemp('fuzz')
    scenario = 'queues-equal'
    if text is not None:
        scenario = str(tmp / 'scenario.yaml')
        pathlib.Path(scenario).write_text(text)
    flags = [str(tmp / 'bag') if f == 'BAG' else f for f in flags]
    rc, out, err = _outcome(capsys, lambda: run.main([scenario, *flags, '--out', str(tmp / 'out'), '--dry-run']),
                            'improper-mixer-run')
    if rc == 0:
        assert 'nothing started' in out
    assert not (tmp / 'out' / 'logs').exists()  # nothing ever starts in a dry run


@settings(max_examples=40, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)
@given(text=st.one_of(st.none(), scenario_texts(values=SMALL_VALUES)),
       name=st.sampled_from(['chain-mdp', 'queues-equal']),
       extra=st.lists(st.sampled_from([['--learning-rate', '1e308'], ['--learning-rate', 'nan'],
                                       ['--eval-episodes', '0'], ['--eval-episodes', '1'], ['--gamma', '1'],
                                       ['--alpha', '-1'], ['--theta0', 'random'], ['--theta0', '1,2,x'],
                                       ['--theta0', 'nan'], ['--estimator', 'score'], ['--estimator', 'exact'],
                                       ['--dwell-ticks', '0'], ['--set', 'plant.bufer=3'], ['--set', 'mixer.gamma=2'],
                                       ['--seed', '-1'], ['--iterations', '-1'], ['--episodes', '2']]),
                      max_size=3))
def test_experiment_cli_is_a_result_or_one_line(tmp_path_factory, capsys, text, name, extra):
    tmp = tmp_path_factory.mktemp('fuzzx')
    if text is not None:
        name = str(tmp / 'scenario.yaml')
        pathlib.Path(name).write_text(text)
    argv = [name, '--trials', '1', '--iterations', '2', '--runs', '2', '--rollouts', '1', '--episode-length', '8',
            '--eval-episodes', '4', '--no-plots', '--quiet', '--out', str(tmp / 'out'), *sum(extra, [])]
    rc, out, err = _outcome(capsys, lambda: experiments.main(argv), 'improper-mixer-experiment')
    if rc == 0:
        import json
        json.loads((tmp / 'out' / 'result.json').read_text(), parse_constant=pytest.fail)  # strict JSON
