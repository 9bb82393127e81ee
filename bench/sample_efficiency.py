#!/usr/bin/env python3
"""Plant steps each gradient estimator needs to bring the mixture within 1% of the optimal value.

Experiments: ``chain-mdp`` (value exact, :mod:`improper_mixer.exact`) and ``queues-equal`` (the
mixture (p, 1-p) of the two always-serve experts: exact expected return, the queues being
independent under a state-blind mixture, cross-checked against Monte-Carlo rollouts of the plant
itself at start-up). Both start every learner from the same off-optimal mixture p0 = (0.9, 0.1)
(theta0 = log p0): the paper's theta = (1, 1) is already the optimum (1/2, 1/2) of both.

For every estimator (``paper``: GradEst as in the paper, #runs 10 x #rollouts 10, one-sided;
``two-sided``: antithetic GradEst with common random numbers; ``score``: likelihood ratio with
reward-to-go and a leave-one-out baseline) with its tuned constant learning rate (table
``TUNED`` below; ``--tune`` re-runs the sweep that chose them), all seeds run as trials of one
vectorised batch (seed s = trial s). A seed has *settled* at the first update from which the
value of its mixture stays within 1% of V* (|V - V*| <= 0.01 |V*|) for ``HOLD`` more plant steps;
its figure is the number of plant steps used up to that update. Seeds that have not settled by
the cap (``CAP`` plant steps) are censored (counted as the cap, reported as censored; a ratio
with a censored numerator is a lower bound).

Prints median and IQR per estimator and the ratio paper_steps / best_steps (target >= 10x);
``--json`` prints one JSON object as the last line.

Usage: python bench/sample_efficiency.py [--experiments chain-mdp,queues-equal] [--seeds N] [--quick] [--tune] [--json]
"""
from __future__ import annotations

import argparse
import json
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

#: Estimator settings; the learning rates (TUNED) are the best medians of ``--tune`` over LR_GRID
#: (10 seeds, full cap; measured on the project's machine).
ESTIMATORS = {
    'paper': {'estimator': 'paper', 'runs': 10, 'rollouts': 10},
    'two-sided': {'estimator': 'two-sided', 'runs': 4, 'rollouts': 1},
    'score': {'estimator': 'score', 'episodes': 10},
}
TUNED = {
    'chain-mdp': {'paper': 0.1, 'two-sided': 0.1, 'score': 0.1},
    'queues-equal': {'paper': 1e-3, 'two-sided': 3e-3, 'score': 3e-3},
}
LR_GRID = {
    'chain-mdp': {'paper': [0.003, 0.01, 0.03, 0.1], 'two-sided': [0.1, 0.3, 1.0],
                  'score': [0.03, 0.1, 0.3]},
    'queues-equal': {'paper': [3e-5, 1e-4, 3e-4, 1e-3], 'two-sided': [0.001, 0.003, 0.01],
                     'score': [0.001, 0.003, 0.01]},
}
#: Plant steps per seed a run may use before its unsettled seeds are censored (full, --quick).
CAP = {'chain-mdp': (3_000_000, 600_000), 'queues-equal': (3_000_000, 600_000)}
#: A seed has settled once its mixture stayed within 1% of V* for this many more plant steps.
HOLD = {'chain-mdp': 100_000, 'queues-equal': 100_000}


def two_queue_mixture_values(rates, p1, gamma, horizon, buffer=500):
    """Exact expected return of the mixture (p, 1 - p) of "always serve queue 1 / 2" from empty queues.

    Serving does not look at the state, so the queues evolve independently: queue i is served
    with probability s_i (s_1 = p, s_2 = 1 - p) in every slot, then gets a Bernoulli(lambda_i)
    arrival, Q <- min(B, max(Q - D, 0) + A) (sim_nodes.queues.TwoQueues). The return is
    -sum_{t < horizon} gamma^t E[Q_1(t) + Q_2(t)]; the queue-length distributions are propagated
    exactly (support 0..horizon). Vectorised over ``p1``.
    """
    p1 = np.atleast_1d(np.asarray(p1, dtype=np.float64))
    n = min(int(horizon), int(buffer)) + 1
    levels = np.arange(n, dtype=np.float64)
    total = np.zeros(len(p1))
    for served, lam in ((p1, rates[0]), (1.0 - p1, rates[1])):
        dist = np.zeros((len(p1), n))
        dist[:, 0] = 1.0
        for t in range(int(horizon)):
            total += gamma ** t * (dist @ levels)
            # service: Q -> max(Q - 1, 0) with probability s
            after = dist * (1.0 - served[:, None])
            after[:, :-1] += dist[:, 1:] * served[:, None]
            after[:, 0] += dist[:, 0] * served
            # arrival: Q -> min(Q + 1, cap) with probability lambda
            new = after * (1.0 - lam)
            new[:, 1:] += after[:, :-1] * lam
            new[:, -1] += after[:, -1] * lam
            dist = new
    return -total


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
            # exact for two always-serve experts (checked against Monte-Carlo on the plant itself)
            e = self.exp
            rates = [float(x) for x in e.plant_params['arrival_rates']][:2]
            buffer = int(e.plant_params.get('buffer', 500))
            self.kind = 'exact (independent queues), checked by Monte-Carlo'
            self.p1 = np.linspace(0, 1, 2001)
            self.v = two_queue_mixture_values(rates, self.p1, e.gamma, e.episode_length, buffer)
            self.se = np.zeros_like(self.v)
            check = np.array([0.0, 0.25, 0.5, 0.9])
            mc, se, _ = e.mc_values(np.stack([check, 1 - check], axis=1), 1000 if quick else 4000, seed)
            ex = two_queue_mixture_values(rates, check, e.gamma, e.episode_length, buffer)
            z = np.abs(mc - ex) / se
            if np.any(z > 5):
                raise RuntimeError(f'exact two-queue values {ex} disagree with Monte-Carlo {mc} +- {se}')
            self.mc_check = {'p1': check.tolist(), 'exact': ex.tolist(), 'monte_carlo': mc.tolist(), 'se': se.tolist()}
        best = int(np.argmax(self.v))
        self.v_star, self.p_star = float(self.v[best]), float(self.p1[best])

    def __call__(self, p1):
        return np.interp(p1, self.p1, self.v)

    def within(self, p1):
        return np.abs(self(p1) - self.v_star) <= TOLERANCE * abs(self.v_star)

    def band(self):
        ok = self.within(self.p1)
        return float(self.p1[ok].min()), float(self.p1[ok].max())


def _settle(ok, steps, hold):
    """Per seed: the plant steps at the first update from which the mixture stays in the band for
    ``hold`` more plant steps (None if no such update yet)."""
    n_it, seeds = ok.shape
    out = [None] * seeds
    for s in range(seeds):
        start = None
        for k in range(n_it):
            if not ok[k, s]:
                start = None
                continue
            if start is None:
                start = k
            if steps[k, s] - steps[start, s] >= hold:
                out[s] = int(steps[start, s])
                break
    return out


def run(name, oracle, est_key, lr, seeds, cap, hold, seed0=0):
    """Steps per seed to settle within 1%, for one estimator and learning rate."""
    settings = dict(ESTIMATORS[est_key])
    exp = Experiment(name, learning_rate=lr, seed=seed0, theta0=np.log(P0).tolist(), **settings)
    learners = [exp.learner(t) for t in range(seeds)]
    runner = exp.runner(seeds)
    p1 = [np.array([lr_.probabilities[0] for lr_ in learners])]
    steps = [np.zeros(seeds, dtype=np.int64)]
    diverged = False
    settled = [None] * seeds
    while runner.env_steps_per_trial.min() < cap:
        try:
            runner.iterate(learners)
        except FloatingPointError:
            diverged = True
            break
        p1.append(np.array([lr_.probabilities[0] for lr_ in learners]))
        steps.append(runner.env_steps_per_trial.copy())
        if len(p1) % 50 == 0:
            settled = _settle(oracle.within(np.array(p1)), np.array(steps), hold)
            if all(x is not None for x in settled):
                break
    p1 = np.array(p1)            # (iterations + 1, seeds)
    steps = np.array(steps)
    settled = _settle(oracle.within(p1), steps, hold)
    per_seed = np.array([cap if x is None else x for x in settled], dtype=float)
    censored = sum(x is None for x in settled)
    return {'learning_rate': lr, 'steps': per_seed, 'censored': int(censored), 'diverged': diverged,
            'final_p1': p1[-1], 'iterations': len(p1) - 1, 'steps_run': int(steps[-1].max()),
            'median': float(np.median(per_seed)), 'q25': float(np.percentile(per_seed, 25)),
            'q75': float(np.percentile(per_seed, 75))}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--experiments', default='chain-mdp,queues-equal')
    ap.add_argument('--seeds', type=int, default=None, help='seeds (trials) per estimator (default 10, quick 4)')
    ap.add_argument('--quick', action='store_true', help='fewer seeds and a smaller cap')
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
        cap = CAP[name][1 if args.quick else 0]
        hold = HOLD[name]
        lo, hi = oracle.band()
        print(f'{name}: V* = {oracle.v_star:.5g} at p* = ({oracle.p_star:.3f}, {1 - oracle.p_star:.3f}) '
              f'[{oracle.kind}]; 1% band p1 in [{lo:.3f}, {hi:.3f}]; start p0 = {P0}, V(p0) = {float(oracle(P0[0])):.5g}; '
              f'settled = within 1% for {hold:,} more steps; cap {cap:,} steps/seed, {seeds} seeds')
        res = {}
        for key in ESTIMATORS:
            if args.tune:
                sweep = [run(name, oracle, key, lr, seeds, cap, hold) for lr in LR_GRID[name][key]]
                for s in sweep:
                    print(f'    tune {key:9s} lr={s["learning_rate"]:<8g} median {s["median"]:>10,.0f} '
                          f'censored {s["censored"]}/{seeds}')
                best = min(sweep, key=lambda s: (s['median'], s['q75']))
            else:
                best = run(name, oracle, key, TUNED[name][key], seeds, cap, hold)
            res[key] = best
            cens = f', {best["censored"]}/{seeds} censored at the cap' if best['censored'] else ''
            print(f'  {key:9s} lr={best["learning_rate"]:<8g} steps to 1%: median {best["median"]:>10,.0f}  '
                  f'IQR [{best["q25"]:,.0f}, {best["q75"]:,.0f}]{cens}')
        best_key = min(res, key=lambda k: res[k]['median'])
        ratio = res['paper']['median'] / max(res[best_key]['median'], 1.0)
        lower = res['paper']['censored'] > seeds // 2
        print(f'  ratio paper / best ({best_key}) = {ratio:.1f}x' + (' (lower bound: paper censored)' if lower else '')
              + f'   [{time.perf_counter() - t0:.0f} s]')
        out['experiments'][name] = {
            'v_star': oracle.v_star, 'p_star': oracle.p_star, 'value_kind': oracle.kind, 'band_p1': [lo, hi],
            'cap_steps_per_seed': cap, 'hold_steps': hold, 'best': best_key, 'ratio_paper_over_best': ratio,
            'ratio_is_lower_bound': bool(lower),
            'estimators': {k: {'settings': ESTIMATORS[k], 'learning_rate': v['learning_rate'],
                               'median_steps': v['median'], 'iqr_steps': [v['q25'], v['q75']],
                               'censored': v['censored'], 'steps_per_seed': v['steps'].tolist(),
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
