#!/usr/bin/env python3
"""Plant steps per second inside the learner's rollouts, against a bare batch step and gymnasium.

For each plant (cartpole-symmetric, queues-equal, path-graph when available) it measures, in the
same process and run:

* ``rollout``: plant steps per second of :meth:`OfflineRunner.iterate` with the experiment's
  realistic batch (the paper's GradEst: 20 trials x #runs 10 x #rollouts 10 = 2000 episodes of
  lt = 30 ticks per iteration), learner planning and updates included;
* ``rollout_only``: the same, counting only the time inside :func:`improper_mixer.rollout.rollout`;
* ``rollout_numpy`` / ``rollout_only_numpy``: both again with the compiled tick loops switched off
  (:func:`improper_mixer.compiled.disabled`), for plants that have one (queues, path graph): what
  the numpy loop alone achieves, and what the compiled loop adds;
* ``time_shares``: how the iterations' time splits between ``rollout()``, drawing the streams'
  noise blocks and the learners' planning and updates (the rest is the runner's own bookkeeping);

(every figure is the best repetition over interleaved rounds: the machine may be shared)
* ``bare``: ``plant.step`` on the same batch size with fresh uniform noise from one numpy
  Generator each tick (a reset every lt ticks with fresh start noise) and the neutral action: the
  price of the plant model alone;
* ``bare_controllers``: the bare loop plus every base controller's ``act`` each tick and picking
  one of them per environment (what a hand-written batched rollout has to do at least);
* ``gym_loop`` (cartpole only): a Python loop over a single ``gymnasium.make('CartPole-v1')``
  environment driven by K_opt (u = -K x, push right iff u > 0), resetting when it terminates.

Ratios printed: rollout / bare (target >= 0.5) and rollout / gym_loop (target >= 20), and
rollout / rollout_numpy (the compiled loop's speed-up).
``--json`` prints one JSON object with every figure and ratio as the last line.

Usage: python bench/offline_throughput.py [--plants cartpole-symmetric,queues-equal] [--seconds S] [--json]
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

from improper_mixer import compiled  # noqa: E402
from improper_mixer import rollout as rollout_mod  # noqa: E402
from improper_mixer.experiments import Experiment  # noqa: E402
from improper_mixer.streams import BlockStream  # noqa: E402


def _timeit(fn, seconds, min_reps=3):
    """Run fn() repeatedly for about ``seconds``; return the best rate (units per second).

    ``fn`` returns the number of plant steps it made. The machine may be shared: the best
    repetition is the one least disturbed by other processes (see also ``--rounds``).
    """
    fn()  # warm-up
    best = 0.0
    start = time.perf_counter()
    reps = 0
    while reps < min_reps or time.perf_counter() - start < seconds:
        t0 = time.perf_counter()
        n = fn()
        best = max(best, n / (time.perf_counter() - t0))
        reps += 1
    return best


def bench_rollout(exp: Experiment, trials: int, seconds: float):
    """(iterate rate, rollout-only rate, batch, shares): best single iterations, learners included
    or not, and the fraction of the iterations' time spent in rollout(), in drawing the streams'
    noise blocks and in the learners' planning and updates (ask_together / tell_together)."""
    learners = [exp.learner(t) for t in range(trials)]
    runner = exp.runner(trials)
    spent = {'rollout': 0.0, 'streams': 0.0, 'learners': 0.0, 'iterate': 0.0}
    inner = []
    patched = []
    inside = set()  # parts being timed: blocks() calls next_blocks(), counted once

    def patch(owner, name, part, rate=False):
        orig = getattr(owner, name)

        def timed(*a, **k):
            if part in inside:
                return orig(*a, **k)
            inside.add(part)
            t0 = time.perf_counter()
            try:
                out = orig(*a, **k)
            finally:
                inside.discard(part)
            dt = time.perf_counter() - t0
            spent[part] += dt
            if rate:
                inner.append(out.steps / dt)
            return out
        patched.append((owner, name, orig))
        setattr(owner, name, timed)

    def one():
        before = runner.env_steps
        t0 = time.perf_counter()
        runner.iterate(learners)
        spent['iterate'] += time.perf_counter() - t0
        return runner.env_steps - before

    patch(rollout_mod, 'rollout', 'rollout', rate=True)
    patch(rollout_mod, 'ask_together', 'learners')
    patch(rollout_mod, 'tell_together', 'learners')
    patch(BlockStream, 'blocks', 'streams')
    patch(BlockStream, 'next_blocks', 'streams')
    try:
        full = _timeit(one, seconds)
    finally:
        for owner, name, orig in reversed(patched):
            setattr(owner, name, orig)
    batch = sum(lr.episodes_per_update for lr in learners)
    shares = {part: spent[part] / spent['iterate'] for part in ('rollout', 'streams', 'learners')}
    return full, max(inner), batch, shares


def bench_bare(exp: Experiment, batch: int, seconds: float, with_controllers: bool):
    plant, ctrls, T = exp.plant, exp.controllers, exp.episode_length
    gen = np.random.default_rng(12345)
    d0, d = plant.start_noise_dim, plant.step_noise_dim
    neutral = np.broadcast_to(np.asarray(plant.neutral_action, dtype=np.float64), (batch, plant.action_dim)).copy()
    rows = np.arange(batch)

    def one():
        states = plant.reset(gen.random((batch, d0)), np.zeros(batch, dtype=np.int64))
        for _ in range(T):
            if with_controllers:
                chosen = (gen.random(batch) * len(ctrls)).astype(np.int64)
                acts = np.stack([c.act(states) for c in ctrls])
                action = acts[chosen, rows]
            else:
                action = neutral
            states, _, _ = plant.step(action, gen.random((batch, d)))
        return batch * T

    return _timeit(one, seconds)


def bench_gym(seconds: float):
    import gymnasium as gym

    from sim_nodes.cartpole import cartpole_gain
    k = cartpole_gain('lqr')
    env = gym.make('CartPole-v1')
    obs, _ = env.reset(seed=0)

    def one():
        nonlocal obs
        n = 2000
        for _ in range(n):
            u = -(k[0] * obs[0] + k[1] * obs[1] + k[2] * obs[2] + k[3] * obs[3])
            obs, _, term, trunc, _ = env.step(1 if u > 0 else 0)
            if term or trunc:
                obs, _ = env.reset()
        return n

    rate = _timeit(one, seconds)
    env.close()
    return rate


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--plants', default='cartpole-symmetric,queues-equal,path-graph',
                    help='comma-separated experiment names (plants whose model is missing are skipped)')
    ap.add_argument('--trials', type=int, default=20, help='trials in the batch (x episodes per update)')
    ap.add_argument('--estimator', default=None, help='estimator of the measured learners (default: paper)')
    ap.add_argument('--seconds', type=float, default=6.0, help='measuring time per figure')
    ap.add_argument('--rounds', type=int, default=3, help='interleaved measuring rounds (best is kept)')
    ap.add_argument('--json', action='store_true', help='print one JSON object as the last line')
    args = ap.parse_args(argv)
    out = {'figures': {}, 'ratios': {}, 'targets': {'rollout_over_bare': 0.5, 'rollout_over_gym_loop': 20.0},
           'units': 'plant steps per second', 'skipped': {}}
    for name in [p for p in args.plants.split(',') if p]:
        try:
            exp = Experiment(name, estimator=args.estimator)
        except (ImportError, ModuleNotFoundError) as exc:
            out['skipped'][name] = f'plant model not available: {exc}'
            print(f'{name}: skipped ({exc})')
            continue
        full = only = full_np = only_np = bare = bare_c = gym_rate = 0.0
        shares = None
        offer = getattr(exp.plant, 'compiled_ticks', None)  # the plant's compiled loop, if any
        has_compiled = offer is not None and offer(exp.controllers) is not None
        for _ in range(args.rounds):  # interleaved, best of each: robust to other processes' bursts
            fr, on, batch, sh = bench_rollout(exp, args.trials, args.seconds / args.rounds)
            if fr > full:
                shares = sh  # the time split of the round with the best iteration
            full, only = max(full, fr), max(only, on)
            if has_compiled:
                with compiled.disabled():
                    fr, on, _, _ = bench_rollout(exp, args.trials, args.seconds / args.rounds)
                full_np, only_np = max(full_np, fr), max(only_np, on)
            bare = max(bare, bench_bare(exp, batch, args.seconds / args.rounds, with_controllers=False))
            bare_c = max(bare_c, bench_bare(exp, batch, args.seconds / args.rounds, with_controllers=True))
            if exp.spec.kind == 'cartpole':
                gym_rate = max(gym_rate, bench_gym(args.seconds / args.rounds))
        f = {'batch': batch, 'episode_length': exp.episode_length, 'controllers': len(exp.controllers),
             'compiled_loop': has_compiled, 'rollout': full, 'rollout_only': only, 'bare': bare,
             'bare_controllers': bare_c, 'time_shares': shares}
        r = {'rollout_over_bare': full / bare, 'rollout_only_over_bare': only / bare,
             'rollout_over_bare_controllers': full / bare_c}
        if has_compiled:
            f.update(rollout_numpy=full_np, rollout_only_numpy=only_np)
            r.update(rollout_numpy_over_bare=full_np / bare, rollout_over_rollout_numpy=full / full_np)
        if exp.spec.kind == 'cartpole':
            f['gym_loop'] = gym_rate
            r['rollout_over_gym_loop'] = full / gym_rate
        out['figures'][name] = f
        out['ratios'][name] = r
        print(f'{name}: batch {batch} x lt {exp.episode_length}, {len(exp.controllers)} controllers, '
              + ('compiled tick loop' if has_compiled else 'numpy tick loop'))
        print(f'  OfflineRunner.iterate (learners included) {full:12,.0f} steps/s')
        print(f'  inside rollout() only                     {only:12,.0f} steps/s')
        if has_compiled:
            print(f'  the same with the numpy tick loop         {full_np:12,.0f} / {only_np:,.0f} steps/s')
        print(f'  bare plant.step + fresh noise             {bare:12,.0f} steps/s')
        print(f'  bare + all controllers + selection        {bare_c:12,.0f} steps/s')
        print('  time of an iteration: ' + ', '.join(f'{k} {v:.0%}' for k, v in shares.items())
              + f', other {1 - sum(shares.values()):.0%}')
        if 'gym_loop' in f:
            print(f"  gymnasium CartPole-v1 Python loop          {f['gym_loop']:12,.0f} steps/s")
        print('  ratios: ' + ', '.join(f'{k} {v:.2f}x' for k, v in r.items()))
    ok = all(v['rollout_over_bare'] >= 0.5 and v.get('rollout_over_gym_loop', 1e9) >= 20
             for v in out['ratios'].values())
    out['targets_met'] = bool(ok)
    print('targets (rollout >= 0.5x bare, >= 20x gymnasium loop): ' + ('met' if ok else 'MISSED'))
    if args.json:
        print(json.dumps(out))
    return 0


if __name__ == '__main__':
    sys.exit(main())
