#!/usr/bin/env python3
"""Robot time: plant ticks each learner needs to reach its scenario's target, all in one run.

Scenarios and targets (the mixture a learner recommends after an update, ``learner.probabilities``):

* ``queues-equal``: V(p) within 1% of V* (exact two-queue values, as bench/sample_efficiency.py);
* ``queues-unequal``: |p_1 - p*| <= 0.02, p* = 0.43 (exact two-queue values);
* ``queues-lqf``: pi(LQF) >= 0.9;
* ``path-graph``: pi(MER) >= 0.9;
* ``cartpole-asymmetric``: pi(K_opt) >= 0.9;
* ``chain-mdp``: V within 1% of V* (exact, :mod:`improper_mixer.exact`).

The two-controller interior optima start from p0 = (0.9, 0.1) (theta0 = log p0; the paper's
theta = (1, 1) is already (nearly) optimal there), the corners from the paper's theta = 1.

A seed has *reached* the target at the first update from which the target holds at every later
update for ``HOLD`` more plant ticks (20,000; --quick 10,000); its figure is the plant ticks used up to that update.
Seeds not there by the cap are censored (counted as the cap; a ratio over a censored figure is a
bound, flagged in the output).

Methods (one setting each for every scenario; ``paper`` and today's best keep their per-scenario
settings from the scenario files / a small tuned table, which favours them):

* ``paper``: GradEst as in the paper (#runs 10 x #rollouts 10, lr from the scenario file);
* ``two-sided``, ``score``: today's best estimators, learning rate tuned per scenario (``TUNED``);
  ``two-sided`` shares the plant noise between +u and -u (offline only: a robot cannot);
  ``current_best`` is the better of the two per scenario;
* ``response-surface`` (NEW, the default estimator): :class:`improper_mixer.learners.ResponseSurface`
  with the defaults of :class:`improper_mixer.learners.LearnerSettings` (no plant common random numbers);
* ``natural``: :class:`improper_mixer.learners.NaturalPG` with its defaults in
  :class:`improper_mixer.learners.LearnerSettings`;
* ``exp3``, ``ucb1``, ``projection-free``: bandits over the controllers as arms, one per episode.

Prints a table; ``--json`` prints one JSON object as the last line with, per scenario,
``ticks_<method>`` (median), ``iqr_<method>``, ``censored_<method>``, ``ratio_current_best_over_new``
and ``ratio_paper_over_new``.

Usage: python bench/robot_time.py [--scenarios a,b] [--methods m1,m2] [--seeds N] [--quick] [--json]
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
for extra in (ROOT, ROOT / 'bench'):
    if str(extra) not in sys.path:
        sys.path.insert(0, str(extra))

import numpy as np  # noqa: E402

from improper_mixer.experiments import Experiment, _exact_values  # noqa: E402
from improper_mixer.learners import LearnerSettings, make_learner  # noqa: E402
from improper_mixer.rollout import OfflineRunner  # noqa: E402
from sample_efficiency import two_queue_mixture_values  # noqa: E402

SCENARIOS = ('queues-equal', 'queues-unequal', 'queues-lqf', 'path-graph', 'cartpole-asymmetric', 'chain-mdp')
METHODS = ('paper', 'two-sided', 'score', 'response-surface', 'natural', 'exp3', 'ucb1', 'projection-free')
NEW = 'response-surface'
P0 = (0.9, 0.1)
#: today's estimators' learning rates, the best of a small sweep per scenario (favours them)
TUNED = {
    'queues-equal': {'two-sided': 3e-3, 'score': 3e-3},
    'queues-unequal': {'two-sided': 1e-3, 'score': 1e-3},
    'queues-lqf': {'two-sided': 0.1, 'score': 0.1},
    'path-graph': {'two-sided': 0.1, 'score': 0.01},
    'cartpole-asymmetric': {'two-sided': 0.3, 'score': 0.3},
    'chain-mdp': {'two-sided': 0.1, 'score': 0.1},
}
#: per seed: plant ticks before unsettled seeds are censored (full, --quick)
CAP = {'paper': (1_000_000, 300_000), 'two-sided': (400_000, 150_000), 'score': (400_000, 150_000),
       'default': (60_000, 30_000)}
#: a seed has reached the target once it held for this many more plant ticks (full, --quick)
HOLD = (20_000, 10_000)


class Target:
    """Whether mixtures (..., M) meet a scenario's target, and the start theta."""

    def __init__(self, name):
        self.name = name
        self.exp = Experiment(name)
        e = self.exp
        self.theta0 = 1.0
        if name in ('queues-equal', 'queues-unequal'):
            rates = [float(x) for x in e.plant_params['arrival_rates']][:2]
            buffer = int(e.plant_params.get('buffer', 500))
            self.grid = np.linspace(0, 1, 2001)
            self.values = two_queue_mixture_values(rates, self.grid, e.gamma, e.episode_length, buffer)
        elif name == 'chain-mdp':
            self.grid = np.linspace(0, 1, 2001)
            self.values = _exact_values(e, np.stack([self.grid, 1 - self.grid], axis=1))
        if name in ('queues-equal', 'queues-unequal', 'chain-mdp'):
            best = int(np.argmax(self.values))
            self.v_star, self.p_star = float(self.values[best]), float(self.grid[best])
            self.theta0 = np.log(P0).tolist()
        index = {'queues-lqf': 'lqf', 'path-graph': 'max_egress', 'cartpole-asymmetric': 'k_opt'}
        self.corner = e.names.index(index[name]) if name in index else None

    def describe(self):
        if self.corner is not None:
            return f'pi({self.exp.names[self.corner]}) >= 0.9'
        if self.name == 'queues-unequal':
            return f'|p1 - p*| <= 0.02, p* = {self.p_star:.3f}'
        return f'V within 1% of V* = {self.v_star:.4g} (p* = {self.p_star:.3f})'

    def __call__(self, probs):
        probs = np.asarray(probs)
        if self.corner is not None:
            return probs[..., self.corner] >= 0.9
        p1 = probs[..., 0]
        if self.name == 'queues-unequal':
            return np.abs(p1 - self.p_star) <= 0.02
        v = np.interp(p1, self.grid, self.values)
        return np.abs(v - self.v_star) <= 0.01 * abs(self.v_star)


def method_settings(method, name):
    """(make_learner kwargs, plant common random numbers) of a method on a scenario."""
    exp = Experiment(name)
    s = exp.settings
    base = {'gamma': exp.gamma}
    if method == 'paper':
        kw = dict(estimator='paper', runs=10, rollouts=10, learning_rate=float(s['learning_rate']),
                  rescale=float(s['rescale']) if float(s['rescale']) > 0 else None)
        return {**base, **kw}, False
    if method == 'two-sided':
        return {**base, 'estimator': 'two-sided', 'runs': 4, 'rollouts': 1,
                'learning_rate': TUNED[name]['two-sided']}, True
    if method == 'score':
        return {**base, 'estimator': 'score', 'episodes': 10, 'learning_rate': TUNED[name]['score']}, False
    if method == 'response-surface':
        d = LearnerSettings()
        return {**base, 'estimator': method, 'surface_radius': d.surface_radius,
                'surface_confidence': d.surface_confidence, 'surface_memory': d.surface_memory}, False
    if method == 'natural':
        d = LearnerSettings()
        return {**base, 'estimator': 'natural', 'step_size': d.step_size, 'natural_episodes': d.natural_episodes,
                'window': d.window, 'max_kl': d.max_kl, 'momentum': d.momentum, 'reuse': d.reuse}, False
    return {**base, 'estimator': method}, False


def settle(ok, ticks, hold, final_ticks):
    """Per seed: ticks at the first update from which ``ok`` holds to the end, provided the run
    went on ``hold`` ticks past it (None otherwise)."""
    n_it, seeds = ok.shape
    out = [None] * seeds
    for s in range(seeds):
        bad = np.flatnonzero(~ok[:, s])
        start = 0 if len(bad) == 0 else bad[-1] + 1
        if start < n_it and final_ticks[s] - ticks[start, s] >= hold:
            out[s] = int(ticks[start, s])
    return out


def run(name, target, method, seeds, cap, hold, overrides=None):
    kw, crn = method_settings(method, name)
    kw.update(overrides or {})
    exp = target.exp
    learners = [make_learner(exp.M, seed=0, trial=t, theta0=target.theta0, **kw) for t in range(seeds)]
    runner = OfflineRunner(exp.plant, exp.controllers, exp.episode_length, exp.gamma, seed=0, n_trials=seeds,
                           dwell_ticks=exp.dwell_ticks, common_random_numbers=crn)
    probs = [np.array([lr.probabilities for lr in learners])]
    ticks = [np.zeros(seeds, dtype=np.int64)]
    diverged = False
    check_every = 50
    while runner.env_steps_per_trial.min() < cap:
        try:
            runner.iterate(learners)
        except FloatingPointError:
            diverged = True
            break
        probs.append(np.array([lr.probabilities for lr in learners]))
        ticks.append(runner.env_steps_per_trial.copy())
        if len(probs) % check_every == 0:
            ok = target(np.array(probs))
            if all(x is not None for x in settle(ok, np.array(ticks), hold, ticks[-1])):
                break
    probs, ticks = np.array(probs), np.array(ticks)
    reached = settle(target(probs), ticks, hold, ticks[-1])
    per_seed = np.array([cap if x is None else x for x in reached], dtype=float)
    return {'ticks': per_seed, 'censored': int(sum(x is None for x in reached)), 'diverged': diverged,
            'median': float(np.median(per_seed)), 'q25': float(np.percentile(per_seed, 25)),
            'q75': float(np.percentile(per_seed, 75)), 'final_probabilities': probs[-1].mean(axis=0).tolist(),
            'updates': len(probs) - 1, 'settings': {k: v for k, v in kw.items() if k != 'gamma'},
            'plant_common_random_numbers': crn}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--scenarios', default=','.join(SCENARIOS))
    ap.add_argument('--methods', default=','.join(METHODS))
    ap.add_argument('--seeds', type=int, default=None, help='seeds per method (default 10; quick 10)')
    ap.add_argument('--quick', action='store_true', help='smaller caps (more censored baselines)')
    ap.add_argument('--json', action='store_true')
    ap.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                    help='override a setting of the new method (e.g. step_size=0.2), for exploring')
    args = ap.parse_args(argv)
    seeds = args.seeds or 10
    scenarios = [s for s in args.scenarios.split(',') if s]
    methods = [m for m in args.methods.split(',') if m]
    bad = [s for s in scenarios if s not in SCENARIOS] + [m for m in methods if m not in METHODS]
    if bad or seeds < 1:
        print(f'robot_time: error: unknown {bad} (scenarios {SCENARIOS}, methods {METHODS}) or seeds < 1',
              file=sys.stderr)
        return 2
    overrides = {}
    for item in args.set:
        k, sep, v = item.partition('=')
        try:
            if not sep or not k:
                raise ValueError
            overrides[k] = json.loads(v)
        except ValueError:
            print(f'robot_time: error: --set expects KEY=JSON_VALUE (e.g. step_size=0.1), got {item!r}', file=sys.stderr)
            return 2
    hold = HOLD[1 if args.quick else 0]
    out = {'seeds': seeds, 'hold_ticks': hold, 'quick': bool(args.quick), 'new_method': NEW,
           'new_settings': method_settings(NEW, 'chain-mdp')[0], 'scenarios': {}}
    t_all = time.perf_counter()
    for name in scenarios:
        t0 = time.perf_counter()
        target = Target(name)
        print(f'{name}: target {target.describe()}; start theta0 = {target.theta0}')
        res = {}
        for method in methods:
            t1 = time.perf_counter()
            cap = CAP.get(method, CAP['default'])[1 if args.quick else 0]
            res[method] = run(name, target, method, seeds, cap, hold, overrides if method == NEW else None)
            r = res[method]
            cens = f'  {r["censored"]}/{seeds} censored at {cap:,}' if r['censored'] else ''
            print(f'  {method:16s} ticks median {r["median"]:>10,.0f}  IQR [{r["q25"]:>9,.0f}, {r["q75"]:>9,.0f}]'
                  f'  final p {np.round(r["final_probabilities"], 3).tolist()}{cens}  [{time.perf_counter() - t1:.1f} s]',
                  flush=True)
        entry = {'target': target.describe()}
        for method, r in res.items():
            key = method.replace('-', '_')
            entry[f'ticks_{key}'] = r['median']
            entry[f'iqr_{key}'] = [r['q25'], r['q75']]
            entry[f'censored_{key}'] = r['censored']
            entry[f'final_probabilities_{key}'] = r['final_probabilities']
        current = [m for m in ('two-sided', 'score') if m in res]
        if current and NEW in res:
            best = min(current, key=lambda m: res[m]['median'])
            new = max(res[NEW]['median'], 1.0)
            entry['current_best'] = best
            entry['ratio_current_best_over_new'] = res[best]['median'] / new
            # a censored median is a lower bound on that method's ticks: over a censored new method
            # the ratio is an upper bound, over a censored baseline a lower bound
            new_cens, best_cens = res[NEW]['censored'] > seeds // 2, res[best]['censored'] > seeds // 2
            entry['ratio_is_bound'] = bool(new_cens or best_cens)
            entry['ratio_bound'] = ('unknown' if new_cens and best_cens else 'upper' if new_cens
                                    else 'lower' if best_cens else None)
        if 'paper' in res and NEW in res:
            entry['ratio_paper_over_new'] = res['paper']['median'] / max(res[NEW]['median'], 1.0)
        out['scenarios'][name] = entry
        ratios = ', '.join(f'{k} {v:.1f}x' for k, v in entry.items() if k.startswith('ratio_') and isinstance(v, float))
        if entry.get('ratio_bound'):
            ratios += f" (current best / new is a {entry['ratio_bound']} bound: censored medians)"
        print(f'  {ratios}   [{time.perf_counter() - t0:.0f} s]', flush=True)
    ratios = [e.get('ratio_current_best_over_new') for e in out['scenarios'].values()]
    out['target_ratio'] = 10.0
    out['target_met'] = bool(ratios) and all(r is not None and r >= 10 for r in ratios)
    out['wall_time_s'] = time.perf_counter() - t_all
    print(f"target (current best / new >= 10x on every scenario): {'met' if out['target_met'] else 'MISSED'}"
          f"   [{out['wall_time_s']:.0f} s]")
    if args.json:
        print(json.dumps(out))
    return 0


if __name__ == '__main__':
    sys.exit(main())
