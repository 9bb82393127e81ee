#!/usr/bin/env python3
"""Fleet scaling: aggregate learning throughput of one learner and N plant groups, N = 1, 2, 4, 8.

Each measurement is one ``improper-mixer-run queues-equal --plants N`` of this checkout, score
estimator, ``episodes`` episodes per update (16: every one of 8 groups has two per update), in three
modes:

* ``realtime``: the plants and the mixers step on their own timers at 50 Hz
  (``--set plant.mode=realtime --set plant.rate=50 --set plant.dt=0.02 --set mixer.mode=realtime
  --set mixer.rate=50``: the mixer's rate is on its node clock, the plant's sim time, hence dt = 1/rate),
  as a robot fleet would; the target is N times the throughput of N = 1 (>= 0.9 N);
* ``lockstep``: as fast as the graph goes (the default mode), each group one process
  (``--layout single``: its plant, controllers and mixer on one executor, beside the learner's
  process); the target on this 2-core machine is >= 1.5x at N = 2;
* ``lockstep_processes``: the same with every node a process of its own (``--layout processes``),
  for reference: one such group already keeps ~1.5 of the 2 cores busy.

Throughput is that of the learning phase only, read from the learner's log (``logs/learner.log``,
one line per update with its wall-clock stamp and the number of live groups): the window runs from
the first update made with all N groups live to the last update, so graph start-up and the groups'
staggered start are left out. ``ticks_per_s`` = plant ticks of the window's updates (every
queues-equal episode is ``episode_length`` ticks: ticks per update = result ticks / updates) over
the window's seconds, summed over all groups; ``updates_per_min`` likewise.
``<mode>_speedup_<N>`` = ticks_per_s(N) / ticks_per_s(1) of the same mode and run. Lockstep is
measured ``--lockstep-repeats`` times per N (round robin over N) and the best repeat of each N
counts: on a machine shared with other work the least disturbed one is the graph's own speed.

Where the learner saturates (offline, no ROS): the time the learner node spends per episode result
(:func:`improper_mixer.fleet.read_result` + :meth:`FleetLearner.on_result`, whose last result of
an iteration tells the learner all of them, + :func:`plan_message` of the next plan), as results
per second, for a few episode lengths; and the rate at which rclpy moves a result-sized
std_msgs/String from a publisher to a subscription in one process (one publish and one take, what
the node adds per result). A fleet of R robots at ``rate`` Hz with episodes of L ticks sends
R * rate / L results per second.

Each run also records, over the same window, the CPU its processes got (``run_cores``: their CPU
seconds per second, sampled from /proc every 0.25 s) and what the rest of the machine took meanwhile
(``others_cores``, from /proc/stat; the bench's own sampling is in it): the machine is shared, and
lockstep throughput is CPU-bound.

Prints a table; ``--json`` prints one JSON object as the last line: ``realtime_speedup_<N>``,
``lockstep_speedup_<N>``, ``<mode>_ticks_per_s_<N>``, ``<mode>_updates_per_min_<N>``, the per-run
details under ``runs``, the load averages and the saturation figures under ``learner``.

Usage: python bench/fleet_scaling.py [--quick] [--plants 1,2,4,8] [--modes realtime,lockstep]
[--episodes 16] [--lockstep-repeats 2] [--keep DIR] [--no-saturation] [--json]
"""
from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import re
import shlex
import shutil
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

SCENARIO = 'queues-equal'
#: realtime: every node its own process (a robot fleet); lockstep: each group one process (the
#: ``--layout single`` of a fleet: plant, controllers and mixer on one executor), the issue's layout
#: for the lockstep target; lockstep_processes: lockstep with every node its own process, for reference
MODES = ('realtime', 'lockstep', 'lockstep_processes')
LAYOUTS = {'realtime': 'processes', 'lockstep': 'single', 'lockstep_processes': 'processes'}
PLANTS = (1, 2, 4, 8)
RATE_HZ = 50.0
#: updates per run (full, --quick), by mode and N: the first update with every group live opens
#: the window, so every run has at least two updates inside it
ITERATIONS = {'realtime': ({1: 4, 2: 6, 4: 10, 8: 16}, {1: 3, 2: 3, 4: 4, 8: 6}),
              'lockstep': ({1: 20, 2: 25, 4: 35, 8: 45}, {1: 6, 2: 8, 4: 10, 8: 12})}
ITERATIONS['lockstep_processes'] = ITERATIONS['lockstep']
#: real time: the plant steps at RATE_HZ of wall time, each step advancing its sim clock by 1/RATE_HZ, so
#: that the mixer's timer (RATE_HZ on its node clock, which is the plant's sim time) ticks once per step
#: (with the plant's own dt, 0.01 s for the queues, sim time would run at half speed and the mixer tick
#: at 25 Hz, once every two plant steps)
REALTIME_SETS = ('plant.mode=realtime', f'plant.rate={RATE_HZ}', f'plant.dt={1.0 / RATE_HZ}', 'mixer.mode=realtime',
                 f'mixer.rate={RATE_HZ}')
#: a run's deadline (improper-mixer-run --timeout), s
RUN_TIMEOUT_S = 300.0
#: how often the CPU of the run and of the machine is sampled, s
SAMPLE_S = 0.25
#: the fleet sizes and episode lengths of the paper estimate
FLEET_ROBOTS = 100
EPISODE_LENGTHS = (30, 200, 1000)

_UPDATE = re.compile(r'^\[INFO\] \[(\d+\.\d+)\] \[[^\]]*learner\]: update (\d+): .*\((\d+) groups\)\s*$')
_JOINED = re.compile(r'^\[INFO\] \[(\d+\.\d+)\] \[[^\]]*learner\]: group (\S+) joined')


class BenchError(RuntimeError):
    """A run that cannot be measured (its reason in one line)."""


def learning_window(log_text: str, n_groups: int) -> dict:
    """The learning phase in a learner log: updates from the first one made with every group live.

    Returns ``{'t0', 't1', 'updates', 'first', 'last', 'joined_s'}``: the stamps (s) of the window's
    first and last update, the updates after the first (the window's work), their numbers, and the
    seconds from the first group's joining to the last's. Raises :class:`BenchError` when fewer
    than two updates were made with all groups live.
    """
    updates, joined = [], []
    for line in log_text.splitlines():
        m = _UPDATE.match(line)
        if m:
            updates.append((float(m.group(1)), int(m.group(2)), int(m.group(3))))
            continue
        m = _JOINED.match(line)
        if m:
            joined.append(float(m.group(1)))
    full = [u for u in updates if u[2] >= n_groups]
    if len(full) < 2:
        raise BenchError(f'only {len(full)} of {len(updates)} updates were made with all {n_groups} groups live')
    first, last = full[0], updates[-1]
    return {'t0': first[0], 't1': last[0], 'updates': last[1] - first[1], 'first': first[1], 'last': last[1],
            'joined_s': (max(joined) - min(joined)) if joined else None}


def cpu_jiffies() -> tuple:
    """(busy, total) jiffies of the whole machine since boot (/proc/stat), or (0, 0) elsewhere."""
    try:
        with open('/proc/stat') as f:
            fields = [int(x) for x in f.readline().split()[1:]]
    except (OSError, ValueError):
        return 0, 0
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0)
    return sum(fields) - idle, sum(fields)


def tree_cpu_s(root: int) -> float:
    """User + system CPU seconds of process ``root`` and every live descendant (with what each has
    reaped of its own children), from /proc; 0 where /proc is not there."""
    procs = {}
    try:
        names = os.listdir('/proc')
    except OSError:
        return 0.0
    for name in names:
        if not name.isdigit():
            continue
        try:
            with open(f'/proc/{name}/stat') as f:
                text = f.read()
        except OSError:
            continue
        rest = text[text.rindex(')') + 2:].split()   # from field 3 (state) on
        procs[int(name)] = (int(rest[1]), sum(int(x) for x in rest[11:15]))  # ppid; utime stime cutime cstime
    children: dict = {}
    for pid, (ppid, _) in procs.items():
        children.setdefault(ppid, []).append(pid)
    total, stack = 0, [root]
    while stack:
        pid = stack.pop()
        if pid in procs:
            total += procs[pid][1]
            stack += children.get(pid, [])
    return total / os.sysconf('SC_CLK_TCK')


def _at(samples: list, t: float) -> tuple:
    """The sample (time, run cpu s, machine busy, machine total) nearest to time ``t``."""
    return min(samples, key=lambda smp: abs(smp[0] - t))


def run_fleet(mode: str, n_groups: int, iterations: int, episodes: int, out: pathlib.Path, seed: int = 0) -> dict:
    """One ``improper-mixer-run --plants N`` of this checkout; its learning-phase throughput."""
    exe = ROOT / 'install' / 'improper_mixer' / 'lib' / 'improper_mixer' / 'improper-mixer-run'
    if not exe.exists():
        raise BenchError(f'{exe} is missing: run scripts/setup.sh first')
    cmd = [str(exe), SCENARIO, '--plants', str(n_groups), '--estimator', 'score', '--episodes', str(episodes),
           '--iterations', str(iterations), '--seed', str(seed), '--no-bag', '--no-evaluate', '--quiet',
           '--out', str(out), '--timeout', str(RUN_TIMEOUT_S), '--layout', LAYOUTS[mode]]
    if mode == 'realtime':
        for item in REALTIME_SETS:
            cmd += ['--set', item]
    # this checkout's environment, whatever the shared venv's wrappers point at
    script = f'. {shlex.quote(str(ROOT / "scripts" / "env.sh"))} && exec ' + ' '.join(shlex.quote(c) for c in cmd)
    load = os.getloadavg()[0]
    t_start = time.time()
    samples = []   # (time, the run's CPU s, machine busy jiffies, machine total jiffies) every SAMPLE_S
    with tempfile.TemporaryFile('w+') as stdout, subprocess.Popen(['bash', '-c', script], stdout=stdout,
                                                                    stderr=subprocess.STDOUT, text=True) as proc:
        try:
            while proc.poll() is None:
                if time.time() - t_start > RUN_TIMEOUT_S + 60:
                    proc.kill()
                    raise BenchError(f'{mode} N={n_groups}: improper-mixer-run did not end within its timeout')
                samples.append((time.time(), tree_cpu_s(proc.pid), *cpu_jiffies()))
                time.sleep(SAMPLE_S)
        except BaseException:
            proc.kill()
            raise
        stdout.seek(0)
        output = stdout.read()
    wall = time.time() - t_start
    log = out / 'logs' / 'learner.log'
    result_file = out / 'result.json'
    if not log.exists() or not result_file.exists():
        tail = output.strip().splitlines()[-1:] or ['no output']
        raise BenchError(f'{mode} N={n_groups}: no learner log or result (exit {proc.returncode}): {tail[0]}')
    result = json.loads(result_file.read_text())
    made = int(result.get('iterations') or 0)
    if made != iterations:
        raise BenchError(f'{mode} N={n_groups}: the learner made {made} of {iterations} updates '
                         f'(exit {proc.returncode})')
    window = learning_window(log.read_text(), n_groups)
    ticks_per_update = int(result['ticks']) / made
    seconds = window['t1'] - window['t0']
    # the CPU the run's processes got during the window (cores) and what the rest of the machine took
    a, b = _at(samples, window['t0']), _at(samples, window['t1'])
    run_cores = (b[1] - a[1]) / (b[0] - a[0]) if b[0] > a[0] else None
    machine_cores = (os.cpu_count() or 1) * (b[2] - a[2]) / (b[3] - a[3]) if b[3] > a[3] else None
    group_ticks = []
    for i in range(n_groups):
        g = out / 'groups' / f'group_{i}.json'
        group_ticks.append(int(json.loads(g.read_text()).get('ticks', 0)) if g.exists() else None)
    failed = {k: v for k, v in (result.get('settings', {}).get('exit_codes') or {}).items() if v != 0}
    return {
        'mode': mode, 'plants': n_groups, 'iterations': iterations, 'episodes_per_update': episodes,
        'ticks_per_update': ticks_per_update, 'window_updates': window['updates'],
        'window_s': round(seconds, 3), 'window_first_update': window['first'],
        'ticks_per_s': window['updates'] * ticks_per_update / seconds,
        'updates_per_min': 60.0 * window['updates'] / seconds,
        'groups_join_spread_s': None if window['joined_s'] is None else round(window['joined_s'], 2),
        'group_ticks': group_ticks, 'wall_s': round(wall, 1), 'exit_code': proc.returncode,
        'nonzero_exit_codes': failed, 'load_before': round(load, 2),
        'run_cores': None if run_cores is None else round(run_cores, 2),
        'machine_busy_cores': None if machine_cores is None else round(machine_cores, 2),
        'others_cores': None if None in (machine_cores, run_cores) else round(max(0.0, machine_cores - run_cores), 2),
    }


# -- the learner's own capacity (offline) ----------------------------------------------------------
def learner_capacity(episode_length: int, episodes: int = 16, m: int = 2, results: int = 3200, seed: int = 0) -> dict:
    """Results per second the learner node's handling takes, timed offline.

    ``episodes`` groups each hold one plan; every result a group sends is read
    (:func:`read_result`), handled (:meth:`FleetLearner.on_result`: keyed by plan index; the
    iteration's last one tells the score learner every episode in index order and plans the next
    iteration) and answered (:func:`plan_message` of the plans it returns). The group's side
    (building the result message) is outside the timing.
    """
    from improper_mixer.config import MixerConfig
    from improper_mixer.fleet import EpisodeResult, FleetLearner, plan_message, read_result, result_message

    names = [f'c{i}' for i in range(m)]
    cfg = MixerConfig.from_params({'controllers': names, 'estimator': 'score', 'episodes': episodes,
                                   'episode_length': episode_length, 'learning_rate': 1e-4, 'seed': seed})
    fleet = FleetLearner(cfg.learner.build(m), session=1, iterations=None)
    rng = np.random.default_rng(seed)
    held = {}
    for g in range(episodes):
        for plan in fleet.on_status(f'g{g}', True, None, 0):
            held[plan.group] = plan
    handled, spent, now = 0, 0.0, 0
    while handled < results:
        group, plan = next(iter(held.items()))
        del held[group]
        sel = rng.integers(0, m, episode_length)
        res = EpisodeResult(group, plan.ident, float(-rng.random() * episode_length), sel,
                            -rng.random(episode_length), np.ones(episode_length, bool), None, episode_length)
        text = result_message(res)
        now += 1_000_000
        t = time.perf_counter()
        accepted, _, plans, why = fleet.on_result(read_result(text, m, episode_length), now)
        for p in plans:
            plan_message(p)
        spent += time.perf_counter() - t
        if not accepted:
            raise BenchError(f'the offline learner ignored a result: {why}')
        for p in plans:
            held[p.group] = p
        handled += 1
    return {'episode_length': episode_length, 'results_per_s': handled / spent, 'us_per_result': 1e6 * spent / handled,
            'result_bytes': len(text), 'updates': int(fleet.learner.iteration)}


def rclpy_string_rate(payload_bytes: int, messages: int = 2000, batch: int = 50) -> dict:
    """std_msgs/String of ``payload_bytes`` per second from a publisher to a subscription of one
    rclpy process (reliable, the fleet's STREAM_QOS; batches of ``batch`` in flight), on a free
    domain of its own."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from std_msgs.msg import String

    from improper_mixer.ros_util import STREAM_QOS
    from improper_mixer.run import pick_free_domain

    domain, lock = pick_free_domain()
    try:
        rclpy.init(domain_id=domain)
        node = rclpy.create_node('fleet_scaling_probe')
        got = []
        node.create_subscription(String, 'probe', lambda msg: got.append(len(msg.data)), STREAM_QOS)
        pub = node.create_publisher(String, 'probe', STREAM_QOS)
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        deadline = time.monotonic() + 10.0
        while pub.get_subscription_count() < 1 and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        if pub.get_subscription_count() < 1:
            raise BenchError('the probe subscription never matched its publisher')
        text = 'x' * payload_bytes
        # warm-up batch, then the timed ones
        sent = 0
        t0 = None
        while sent < messages + batch:
            if sent == batch:
                t0, base = time.perf_counter(), len(got)
            for _ in range(batch):
                pub.publish(String(data=text))
            sent += batch
            deadline = time.monotonic() + 10.0
            while len(got) < sent and time.monotonic() < deadline:
                executor.spin_once(timeout_sec=0.1)
            if len(got) < sent:
                raise BenchError(f'the probe got {len(got)} of {sent} messages')
        spent = time.perf_counter() - t0
        node.destroy_node()
        return {'payload_bytes': payload_bytes, 'messages_per_s': (len(got) - base) / spent}
    finally:
        rclpy.try_shutdown()
        lock.close()


# -- report ---------------------------------------------------------------------------------------
def table(runs: list, speedups: dict, best: dict) -> str:
    """Every run, one line; ``*`` marks the repeat the speedups are computed from."""
    lines = [f'{"mode":18} {"N":>2} {"ticks/s":>9} {"upd/min":>8} {"speedup":>8} {"target":>7} {"window":>12} '
             f'{"load":>5} {"cores":>5} {"others":>6} {"wall s":>7}  group ticks']
    for r in runs:
        chosen = best.get((r['mode'], r['plants'])) is r
        s = speedups.get(f'{r["mode"]}_speedup_{r["plants"]}') if chosen else None
        target = (0.9 * r['plants'] if r['mode'] == 'realtime' else
                  1.5 if r['plants'] == 2 and r['mode'] == 'lockstep' else None)
        cores = '' if r['run_cores'] is None else f'{r["run_cores"]:.2f}'
        others = '' if r['others_cores'] is None else f'{r["others_cores"]:.2f}'
        lines.append(f'{r["mode"]:18} {r["plants"]:>2} {r["ticks_per_s"]:9.1f} {r["updates_per_min"]:8.1f} '
                     f'{"" if s is None else f"{s:.2f}x":>8} {"" if target is None else f"{target:.1f}x":>7} '
                     f'{r["window_updates"]:>3} in {r["window_s"]:5.1f}s {r["load_before"]:5.2f} {cores:>5} '
                     f'{others:>6} {r["wall_s"]:7.1f}{"*" if chosen and len(runs) > len(best) else " "} '
                     f'{r["group_ticks"]}' + (f'  exit {r["exit_code"]} {r["nonzero_exit_codes"]}'
                                              if r['exit_code'] else ''))
    return '\n'.join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--quick', action='store_true', help='N = 1, 2 and few updates (about 2 minutes)')
    ap.add_argument('--plants', help='comma-separated fleet sizes (default 1,2,4,8; --quick 1,2)')
    ap.add_argument('--modes', default=','.join(MODES), help=f'comma-separated: {", ".join(MODES)}')
    ap.add_argument('--episodes', type=int, help='episodes per update (default 16; --quick 8)')
    ap.add_argument('--lockstep-repeats', type=int, help='lockstep runs per N, round robin; the best counts '
                    '(default 2; --quick 1)')
    ap.add_argument('--keep', help='keep every run\'s output under this directory')
    ap.add_argument('--no-saturation', dest='saturation', action='store_false',
                    help='skip the offline learner timing and the rclpy probe')
    ap.add_argument('--json', action='store_true', help='print one JSON object as the last line')
    args = ap.parse_args(argv)
    try:
        plants = [int(x) for x in (args.plants or ('1,2' if args.quick else ','.join(map(str, PLANTS)))).split(',')]
        modes = [m.strip() for m in args.modes.split(',') if m.strip()]
    except ValueError:
        print(f'fleet_scaling: error: --plants takes integers like 1,2,4,8, got {args.plants!r}', file=sys.stderr)
        return 2
    bad = [m for m in modes if m not in MODES] + [str(n) for n in plants if n < 1]
    if bad or not modes or 1 not in plants:
        print(f'fleet_scaling: error: --modes are {", ".join(MODES)} and --plants positive and holding 1 '
              f'(the reference); got {args.modes!r} {plants}', file=sys.stderr)
        return 2
    episodes = args.episodes if args.episodes is not None else (8 if args.quick else 16)
    if args.lockstep_repeats is None:
        args.lockstep_repeats = 1 if args.quick else 2
    if args.lockstep_repeats < 1:
        print(f'fleet_scaling: error: --lockstep-repeats must be positive, got {args.lockstep_repeats}', file=sys.stderr)
        return 2
    if episodes < 1:
        print(f'fleet_scaling: error: --episodes must be positive, got {episodes}', file=sys.stderr)
        return 2
    keep = pathlib.Path(args.keep).resolve() if args.keep else None
    base = keep or pathlib.Path(tempfile.mkdtemp(prefix='fleet_scaling_'))
    out: dict = {'scenario': SCENARIO, 'estimator': 'score', 'episodes_per_update': episodes, 'rate_hz': RATE_HZ,
                 'quick': bool(args.quick), 'cpus': os.cpu_count(), 'load_at_start': list(os.getloadavg())}
    runs = []
    try:
        for mode in modes:
            repeats = args.lockstep_repeats if mode.startswith('lockstep') else 1
            for repeat in range(repeats):   # round robin over N: a burst of load elsewhere hits one N once
                for n in plants:
                    iterations = ITERATIONS[mode][1 if args.quick else 0].get(n, 6 if args.quick else 10)
                    print(f'[fleet_scaling] {mode} N={n}: {iterations} updates of {episodes} episodes '
                          f'(load {os.getloadavg()[0]:.2f})', file=sys.stderr, flush=True)
                    try:
                        r = run_fleet(mode, n, iterations, episodes, base / f'{mode}_{n}_{repeat}')
                    except BenchError as exc:
                        print(f'[fleet_scaling] {exc}', file=sys.stderr, flush=True)
                        out.setdefault('errors', []).append(str(exc))
                        continue
                    r['repeat'] = repeat
                    runs.append(r)
    finally:
        if keep is None:
            shutil.rmtree(base, ignore_errors=True)
    # per mode and N the best of its repeats: on a shared machine the least disturbed one
    best = {}
    for r in runs:
        key = (r['mode'], r['plants'])
        if key not in best or r['ticks_per_s'] > best[key]['ticks_per_s']:
            best[key] = r
    speedups = {}
    for (mode, n), r in best.items():
        ref = best.get((mode, 1))
        out[f'{mode}_ticks_per_s_{n}'] = round(r['ticks_per_s'], 2)
        out[f'{mode}_updates_per_min_{n}'] = round(r['updates_per_min'], 2)
        if r['run_cores']:
            out[f'{mode}_ticks_per_cpu_s_{n}'] = round(r['ticks_per_s'] / r['run_cores'], 1)
        if ref is not None:
            speedups[f'{mode}_speedup_{n}'] = r['ticks_per_s'] / ref['ticks_per_s']
    out.update({k: round(v, 3) for k, v in speedups.items()})
    out['runs'] = runs
    out['load_at_end'] = list(os.getloadavg())
    print(table(runs, speedups, best))
    if args.saturation:
        caps = [learner_capacity(L, episodes=episodes) for L in EPISODE_LENGTHS]
        try:
            probe = rclpy_string_rate(caps[0]['result_bytes'])
        except BenchError as exc:
            probe = {'error': str(exc)}
        need = {L: FLEET_ROBOTS * RATE_HZ / L for L in EPISODE_LENGTHS}
        out['learner'] = {'handling': caps, 'rclpy_string': probe,
                          'fleet': {'robots': FLEET_ROBOTS, 'rate_hz': RATE_HZ,
                                    'results_per_s_needed': {str(k): v for k, v in need.items()}}}
        print(f'\nlearner handling per result (offline: read_result + FleetLearner.on_result + plan_message; '
              f'score estimator, {episodes} episodes per update):')
        rate = probe.get('messages_per_s')
        for c in caps:
            both = None if not rate else 1.0 / (1.0 / c['results_per_s'] + 1.0 / rate)
            c['with_rclpy_results_per_s'] = both
            print(f'  L = {c["episode_length"]:4d} ticks: {c["us_per_result"]:8.1f} us/result = '
                  f'{c["results_per_s"]:8.0f} results/s ({c["result_bytes"]} B JSON)'
                  + (f'; with one rclpy publish + take: {both:6.0f} results/s' if both else '')
                  + f'; {FLEET_ROBOTS} robots at {RATE_HZ:.0f} Hz need {need[c["episode_length"]]:.0f}/s '
                    f'({need[c["episode_length"]] / (both or c["results_per_s"]):.0%} of it)')
        if rate:
            print(f'  rclpy: {rate:.0f} std_msgs/String of {probe["payload_bytes"]} B per second, publish + take '
                  'in one process')
        else:
            print(f'  rclpy probe: {probe.get("error")}')
    if args.json:
        print(json.dumps(out, allow_nan=False, default=lambda x: None if isinstance(x, float) and
                         not math.isfinite(x) else str(x)))
    return 0 if not out.get('errors') else 1


if __name__ == '__main__':
    raise SystemExit(main())
