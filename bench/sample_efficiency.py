#!/usr/bin/env python3
"""Plant steps each gradient estimator needs to bring the mixture within 1% of the optimal value.

Experiments: ``chain-mdp`` (value exact, :mod:`improper_mixer.exact`) and ``queues-equal`` (value
of the mixture (p, 1-p) from a fine grid of Monte-Carlo values with common random numbers,
linearly interpolated). Both start every learner from the same off-optimal mixture p0 = (0.9, 0.1)
(theta0 = log p0): the paper's theta = (1, 1) is already the optimum (1/2, 1/2) of both.

For every estimator (``paper``: GradEst as in the paper, #runs 10 x #rollouts 10, one-sided;
``two-sided``: antithetic GradEst with common random numbers; ``score``: likelihood ratio with
reward-to-go and a leave-one-out baseline) with its tuned constant learning rate (table
``TUNED`` below; ``--tune`` re-runs the sweep that chose them), all seeds run as trials of one
vectorised batch (seed s = trial s). A trial *reaches* 1% at the first update after which the
value of its mixture stays within 1% of V* (|V - V*| <= 0.01 |V*|) until the end of the budget;
its figure is the number of plant steps used up to that update. Trials that never settle are
censored at the budget (counted as the budget, reported as censored).

Prints median and IQR per estimator and the ratio paper_steps / best_steps (target >= 10x);
``--json`` prints one JSON object as the last line.

Usage: python bench/sample_efficiency.py [--experiments chain-mdp,queues-equal] [--seeds N] [--quick] [--tune] [--json]
"""
from __future__ import annotations

import argparse
import json
import math
import pathlib
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from improper_mixer.experiments import Experiment, _exact_values  # noqa: E402

P0 = (0.9, 0.1)
TOLERANCE = 0.01

#: Estimator settings; the learning rates are the best medians of ``--tune`` (see LR_GRID).
ESTIMATORS = {
    'paper': {'estimator': 'paper', 'runs': 10, 'rollouts': 10},
    'two-sided': {'estimator': 'two-sided', 'runs': 4, 'rollouts': 1},
    'score': {'estimator': 'score', 'episodes': 10},
}
TUNED = {
    'chain-mdp': {'paper': 0.3, 'two-sided': 1.0, 'score': 1.0},
    'queues-equal': {'paper': 3e-4, 'two-sided': 0.01, 'score': 0.003},
}
LR_GRID = {
    'chain-mdp': {'paper': [0.03, 0.1, 0.3, 1.0], 'two-sided': [0.3, 1.0, 3.0, 10.0],
                  'score': [0.3, 1.0, 3.0, 10.0]},
    'queues-equal': {'paper': [1e-4, 3e-4, 1e-3, 3e-3], 'two-sided': [0.003, 0.01, 0.03, 0.1],
                     'score': [1e-3, 3e-3, 0.01, 0.03]},
}
#: Plant steps per trial each run may use (full, --quick).
BUDGET = {'chain-mdp': (400_000, 150_000), 'queues-equal': (600_000, 200_000)}


class ValueOracle:
    """V(p) of the two-controller mixture (p, 1 - p), V* and the 1% band."""

    def __init__(self, name, quick=False, seed=0):
        self.exp = Experiment(name)
        if self.exp.spec.kind == 'finite':
            self.kind = 'exact'
            grid = np.linspace(0, 1, 2001)
            self.p1 = grid
            self.v = _exact_values(self.exp, np.stack([grid, 1 - grid], axis=1))
            self.se = np.zeros_like(self.v)
        else:
            self.kind = 'monte-carlo grid'
            points, episodes = (51, 2000) if quick else (101, 6000)
            self.p1 = np.linspace(0, 1, points)
            self.v, self.se, _ = self.exp.mc_values(np.stack([self.p1, 1 - self.p1], axis=1), episodes, seed)
        best = int(np.argmax(self.v))
        self.v_star, self.p_star = float(self.v[best]), float(self.p1[best])

    def __call__(self, p1):
        return np.interp(p1, self.p1, self.v)

    def within(self, p1):
        return np.abs(self(p1) - self.v_star) <= TOLERANCE * abs(self.v_star)

    def band(self):
        ok = self.within(self.p1)
        return float(self.p1[ok].min()), float(self.p1[ok].max())


def run(name, oracle, est_key, lr, seeds, budget, seed0=0):
    """Steps per trial to settle within 1%, for one estimator and learning rate."""
    settings = dict(ESTIMATORS[est_key])
    exp = Experiment(name, learning_rate=lr, seed=seed0, theta0=np.log(P0).tolist(), **settings)
    learners = [exp.learner(t) for t in range(seeds)]
    runner = exp.runner(seeds)
    p1 = [np.array([lr_.probabilities[0] for lr_ in learners])]
    steps = [np.zeros(seeds, dtype=np.int64)]
    while runner.env_steps_per_trial.min() < budget:
        try:
            runner.iterate(learners)
        except FloatingPointError:
            break
        p1.append(np.array([lr_.probabilities[0] for lr_ in learners]))
        steps.append(runner.env_steps_per_trial.copy())
    p1 = np.array(p1)            # (iterations + 1, seeds)
    steps = np.array(steps)
    ok = oracle.within(p1)
    # first index after which every later index is within the band
    tail_ok = np.flip(np.logical_and.accumulate(np.flip(ok, axis=0), axis=0), axis=0)
    settled = tail_ok.any(axis=0)
    first = np.where(settled, np.argmax(tail_ok, axis=0), -1)
    hit = ok.any(axis=0)
    first_hit = np.where(hit, np.argmax(ok, axis=0), -1)
    per_seed = np.array([steps[first[s], s] if settled[s] else budget for s in range(seeds)], dtype=float)
    per_seed_hit = np.array([steps[first_hit[s], s] if hit[s] else budget for s in range(seeds)], dtype=float)
    return {'learning_rate': lr, 'steps': per_seed, 'censored': int((~settled).sum()),
            'first_hit_steps': per_seed_hit, 'final_p1': p1[-1], 'iterations': len(p1) - 1,
            'median': float(np.median(per_seed)), 'q25': float(np.percentile(per_seed, 25)),
            'q75': float(np.percentile(per_seed, 75))}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--experiments', default='chain-mdp,queues-equal')
    ap.add_argument('--seeds', type=int, default=None, help='seeds (trials) per estimator (default 10, quick 4)')
    ap.add_argument('--quick', action='store_true', help='fewer seeds, smaller budget and value grid')
    ap.add_argument('--tune', action='store_true', help='sweep LR_GRID and use the best median per estimator')
    ap.add_argument('--json', action='store_true')
    args = ap.parse_args(argv)
    seeds = args.seeds or (4 if args.quick else 10)
    out = {'tolerance': TOLERANCE, 'start_probabilities': P0, 'seeds': seeds, 'experiments': {}, 'skipped': {}}
    for name in [e for e in args.experiments.split(',') if e]:
        t0 = time.perf_counter()
        try:
            oracle = ValueOracle(name, quick=args.quick)
        except (ImportError, ModuleNotFoundError) as exc:
            out['skipped'][name] = f'plant model not available: {exc}'
            print(f'{name}: skipped ({exc})')
            continue
        budget = BUDGET[name][1 if args.quick else 0]
        lo, hi = oracle.band()
        print(f'{name}: V* = {oracle.v_star:.5g} at p* = ({oracle.p_star:.3f}, {1 - oracle.p_star:.3f}) '
              f'[{oracle.kind}]; 1% band p1 in [{lo:.3f}, {hi:.3f}]; start p0 = {P0}, V(p0) = {float(oracle(P0[0])):.5g}; '
              f'budget {budget:,} steps/seed, {seeds} seeds')
        res = {}
        for key in ESTIMATORS:
            if args.tune:
                sweep = [run(name, oracle, key, lr, seeds, budget) for lr in LR_GRID[name][key]]
                for s in sweep:
                    print(f'    tune {key:9s} lr={s["learning_rate"]:<8g} median {s["median"]:>10,.0f} '
                          f'censored {s["censored"]}/{seeds}')
                best = min(sweep, key=lambda s: (s['median'], s['q75']))
            else:
                best = run(name, oracle, key, TUNED[name][key], seeds, budget)
            res[key] = best
            cens = f', {best["censored"]}/{seeds} censored at the budget' if best['censored'] else ''
            print(f'  {key:9s} lr={best["learning_rate"]:<8g} steps to 1%: median {best["median"]:>10,.0f}  '
                  f'IQR [{best["q25"]:,.0f}, {best["q75"]:,.0f}]{cens}')
        best_key = min(res, key=lambda k: res[k]['median'])
        ratio = res['paper']['median'] / max(res[best_key]['median'], 1.0)
        lower = res['paper']['censored'] > seeds // 2
        print(f'  ratio paper / best ({best_key}) = {ratio:.1f}x' + (' (lower bound: paper censored)' if lower else '')
              + f'   [{time.perf_counter() - t0:.0f} s]')
        out['experiments'][name] = {
            'v_star': oracle.v_star, 'p_star': oracle.p_star, 'value_kind': oracle.kind, 'band_p1': [lo, hi],
            'budget_steps_per_seed': budget, 'best': best_key, 'ratio_paper_over_best': ratio,
            'ratio_is_lower_bound': bool(lower),
            'estimators': {k: {'settings': ESTIMATORS[k], 'learning_rate': v['learning_rate'],
                               'median_steps': v['median'], 'iqr_steps': [v['q25'], v['q75']],
                               'censored': v['censored'], 'steps_per_seed': v['steps'].tolist(),
                               'first_hit_median_steps': float(np.median(v['first_hit_steps'])),
                               'final_p1': v['final_p1'].tolist()} for k, v in res.items()}}
    ratios = [e['ratio_paper_over_best'] for e in out['experiments'].values()]
    out['target_ratio'] = 10.0
    out['target_met'] = bool(ratios) and all(r >= 10 for r in ratios)
    print('target (paper / best >= 10x): ' + ('met' if out['target_met'] else 'MISSED'))
    if args.json:
        print(json.dumps(out, default=lambda o: o.tolist() if hasattr(o, 'tolist') else str(o)))
    return 0


if __name__ == '__main__':
    sys.exit(main())
