"""Soak: N lockstep ticks through the real graph, then memory growth and dropped commands.

    python bench/soak.py [--ticks 1000000] [--scenario queues-equal] [--domain-id D] [--json]

Starts the scenario's plant, its base controllers and the mixer as separate processes (the
colcon-installed executables with ``config/<scenario>.yaml`` and an overrides file, each in its own
process group and namespace, as ``improper-mixer-run`` does), with the score estimator and
``iterations: 0`` (unbounded), and lets the lockstep loop run until the mixer's tick count (the
``ticks`` field of ``mixer/progress``, one message per update) reaches N. Then it stops every
process by process group (SIGINT, the mixer first so that it writes its result) and reports:

* resident memory (VmRSS from /proc/<pid>/status) of every process when learning started (after
  the first update) and at the end, and the growth (target < 10 MB);
* dropped or unmatched commands (target 0): the plant's ignored commands (a stamp that did not
  answer its current state) and rejected ones, the mixer's missed ticks (a controller past its
  deadline), safe commands and rejected commands, and whether the plant stepped exactly as many
  times as the mixer forwarded. ``in_flight`` is the one command the mixer may have forwarded
  whose reward it had not yet recorded when it stopped: the plant then stepped ``ticks + 1``
  times, which is not a dropped command;
* ticks per second between the first and the last update.

With ``--json`` the last line is one JSON object with all of these figures.
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import tempfile
import time

import yaml

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from improper_mixer import scenarios  # noqa: E402

EXE_DIR = ROOT / 'install' / 'improper_mixer' / 'lib' / 'improper_mixer'


def rss_kb(pid: int):
    """VmRSS of a process in kB (None once it is gone)."""
    try:
        with open(f'/proc/{pid}/status') as f:
            for line in f:
                if line.startswith('VmRSS:'):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def plant_stats(log_text: str) -> dict:
    """The counters the plant prints when it stops: resets, steps, ignored_commands, ..."""
    for line in reversed(log_text.splitlines()):
        if 'plant stats:' in line:
            return {k: int(v) for k, v in (kv.split('=') for kv in line.split('plant stats: ')[1].split(', '))}
    return {}


class Soak:
    def __init__(self, args):
        self.args = args
        self.sc = scenarios.load_scenario(args.scenario)
        self.ns = '/' + self.sc.name.replace('-', '_')
        self.out = pathlib.Path(args.out or tempfile.mkdtemp(prefix='improper-mixer-soak-'))
        (self.out / 'logs').mkdir(parents=True, exist_ok=True)
        self.env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
        if args.domain_id is not None:
            self.env['ROS_DOMAIN_ID'] = str(args.domain_id)
        self.domain = int(self.env.get('ROS_DOMAIN_ID', '0'))
        self.procs = {}
        self.result_path = self.out / 'mixer_result.json'

    def say(self, text):
        if not self.args.quiet:
            print(f'[soak] {text}', file=sys.stderr if self.args.json else sys.stdout, flush=True)

    # -- processes -----------------------------------------------------------------------------
    def overrides(self) -> pathlib.Path:
        mixer = {'use_sim_time': True, 'estimator': 'score', 'episodes': self.args.episodes,
                 'learning_rate': self.args.learning_rate, 'iterations': 0, 'result_path': str(self.result_path)}
        doc = {f'{self.ns}/plant': {'ros__parameters': {'seed': self.args.seed}},
               f'{self.ns}/mixer': {'ros__parameters': {'seed': self.args.seed, **mixer}}}
        for n in self.sc.controller_names:
            doc[f'{self.ns}/{n}'] = {'ros__parameters': {'use_sim_time': True}}
        path = self.out / 'overrides.yaml'
        path.write_text(yaml.safe_dump(doc))
        return path

    def start(self, name: str, exe: str, overrides: pathlib.Path):
        path = EXE_DIR / exe
        if not path.exists():
            raise SystemExit(f'{path} is missing: run scripts/setup.sh (colcon build) first')
        cmd = [str(path), '--ros-args', '--params-file', str(self.sc.path), '--params-file', str(overrides),
               '-r', f'__ns:={self.ns}', '-r', f'__node:={name}']
        log = open(self.out / 'logs' / f'{name}.log', 'w')
        self.procs[name] = (subprocess.Popen(cmd, env=self.env, stdout=log, stderr=subprocess.STDOUT,
                                             stdin=subprocess.DEVNULL, start_new_session=True), log)

    def stop(self, names, grace=15.0):
        for n in names:
            p = self.procs[n][0]
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGINT)
        deadline = time.monotonic() + grace
        for n in names:
            p = self.procs[n][0]
            try:
                p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(5)

    def memory(self) -> dict:
        return {n: rss_kb(p.pid) for n, (p, _) in self.procs.items()}

    # -- the run -------------------------------------------------------------------------------
    def run(self) -> dict:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.executors import SingleThreadedExecutor
        from sensor_msgs.msg import JointState

        from improper_mixer.ros_util import LATCHED_QOS

        overrides = self.overrides()
        from improper_mixer.graph_plan import plan_graph
        for node in plan_graph(self.sc, namespace=self.ns):  # plant, controllers, mixer
            self.start(node.name, node.executable, overrides)
        self.say(f'{self.sc.name}: plant, {", ".join(self.sc.controller_names)} and mixer started in '
                 f'{self.ns} (ROS_DOMAIN_ID={self.domain}); logs in {self.out / "logs"}')

        ctx = rclpy.Context()
        rclpy.init(context=ctx, domain_id=self.domain)
        node = rclpy.create_node('soak_probe', namespace=self.ns, context=ctx)
        marks = []   # (monotonic time, ticks, iteration)

        def on_progress(msg):
            v = dict(zip(msg.name, msg.position))
            marks.append((time.monotonic(), int(v['ticks']), int(v['iteration'])))
        node.create_subscription(JointState, 'mixer/progress', on_progress, LATCHED_QOS)
        learner_diag = {}

        def on_diag(msg):
            for st in msg.status:
                if st.name == 'mixer: learner':
                    learner_diag.update({kv.key: kv.value for kv in st.values}, message=st.message)
        node.create_subscription(DiagnosticArray, '/diagnostics', on_diag, 10)
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        t0 = time.monotonic()
        mem_start = mem_end = None
        last_report = t0
        failed = None
        try:
            while True:
                ex.spin_once(timeout_sec=0.1)
                dead = [n for n, (p, _) in self.procs.items() if p.poll() is not None]
                if dead:
                    failed = f'{", ".join(dead)} exited before the soak finished'
                    break
                if not marks:
                    if time.monotonic() - t0 > self.args.start_timeout:
                        failed = f'no update within {self.args.start_timeout:.0f} s'
                        break
                    continue
                if mem_start is None:
                    mem_start = self.memory()
                    self.say(f'learning; memory at the first update: {fmt_mem(mem_start)}')
                ticks = marks[-1][1]
                now = time.monotonic()
                if now - last_report > self.args.report_every:
                    last_report = now
                    self.say(f'{ticks} ticks ({ticks / max(1e-9, now - marks[0][0]):.0f}/s), '
                             f'memory {fmt_mem(self.memory())}')
                if ticks >= self.args.ticks:
                    mem_end = self.memory()
                    break
        finally:
            wall = time.monotonic() - t0
            # the mixer first (it writes its result), then the plant (its stats) and the controllers
            self.stop(['mixer'])
            self.stop([n for n in self.procs if n != 'mixer'])
            for _, log in self.procs.values():
                log.close()
            ex.shutdown()
            node.destroy_node()
            rclpy.shutdown(context=ctx)
        return self.report(marks, mem_start, mem_end, wall, failed, learner_diag)

    def report(self, marks, mem_start, mem_end, wall, failed, learner_diag) -> dict:
        logs = {n: (self.out / 'logs' / f'{n}.log').read_text(errors='replace') for n in self.procs}
        plant = plant_stats(logs['plant'])
        try:
            mixer = json.loads(self.result_path.read_text())
        except (OSError, ValueError):
            mixer = {}
        forwarded = int(sum(mixer.get('selection_counts', []))) + int(mixer.get('safe_commands', 0))
        ticks = int(mixer.get('ticks', 0))
        steps = int(plant.get('steps', -1))
        in_flight = forwarded - ticks            # forwarded, reward not yet recorded at the stop
        unmatched = {
            'plant_ignored_commands': plant.get('ignored_commands'),
            'plant_rejected_commands': plant.get('rejected_commands'),
            'mixer_missed_ticks': int(sum(mixer.get('missed_ticks', []))),
            'mixer_safe_commands': int(mixer.get('safe_commands', 0)),
            'mixer_rejected_commands': int(sum(mixer.get('rejected_commands', []))),
            # the plant steps once per forwarded command: anything else is a lost or extra step
            'forwarded_minus_plant_steps': forwarded - steps,
        }
        dropped = sum(abs(v) for v in unmatched.values() if v is not None)
        rate = None
        if len(marks) >= 2 and marks[-1][0] > marks[0][0]:
            rate = (marks[-1][1] - marks[0][1]) / (marks[-1][0] - marks[0][0])
        growth = {n: (mem_end[n] - mem_start[n]) / 1024.0 if mem_start and mem_end and mem_end.get(n) and
                  mem_start.get(n) else None for n in self.procs}
        exit_codes = {n: p.returncode for n, (p, _) in self.procs.items()}
        out = {
            'scenario': self.sc.name, 'target_ticks': self.args.ticks, 'ticks': ticks,
            'iterations': mixer.get('iterations'), 'episodes': mixer.get('episodes'),
            'plant_steps': steps, 'plant_resets': plant.get('resets'), 'forwarded': forwarded,
            'in_flight': in_flight, 'ticks_per_s': rate, 'wall_time_s': wall,
            'rss_start_mb': {n: v / 1024.0 if v else None for n, v in (mem_start or {}).items()},
            'rss_end_mb': {n: v / 1024.0 if v else None for n, v in (mem_end or {}).items()},
            'rss_growth_mb': growth,
            'max_rss_growth_mb': max((g for g in growth.values() if g is not None), default=None),
            'unmatched': unmatched, 'dropped_or_unmatched': dropped,
            'final_probabilities': mixer.get('final_probabilities'),
            'exit_codes': exit_codes, 'failed': failed, 'out': str(self.out),
        }
        out['ok'] = (failed is None and ticks >= self.args.ticks and dropped == 0 and
                     out['max_rss_growth_mb'] is not None and out['max_rss_growth_mb'] < 10.0 and
                     all(c == 0 for c in exit_codes.values()))
        return out


def fmt_mem(mem: dict) -> str:
    return ', '.join(f'{n} {v / 1024:.1f} MB' if v else f'{n} ?' for n, v in mem.items())


def print_report(r: dict, file=sys.stdout):
    p = lambda *a: print(*a, file=file)  # noqa: E731
    p(f'soak {r["scenario"]}: {r["ticks"]} ticks ({r["target_ticks"]} asked), {r["iterations"]} updates, '
      f'{r["episodes"]} episodes in {r["wall_time_s"]:.0f} s'
      + (f', {r["ticks_per_s"]:.0f} ticks/s' if r['ticks_per_s'] else ''))
    p(f'{"process":>12} {"RSS start MB":>13} {"RSS end MB":>11} {"growth MB":>10}')
    for n in r['rss_growth_mb']:
        s, e, g = r['rss_start_mb'].get(n), r['rss_end_mb'].get(n), r['rss_growth_mb'][n]
        p(f'{n:>12} {s if s is None else round(s, 1):>13} {e if e is None else round(e, 1):>11} '
          f'{g if g is None else round(g, 2):>10}')
    p(f'plant steps {r["plant_steps"]}, mixer forwarded {r["forwarded"]} (in flight at the stop: '
      f'{r["in_flight"]}), plant resets {r["plant_resets"]}')
    p('dropped or unmatched: ' + ', '.join(f'{k}={v}' for k, v in r['unmatched'].items())
      + f' -> total {r["dropped_or_unmatched"]} (target 0)')
    p(f'max RSS growth {r["max_rss_growth_mb"]} MB (target < 10); exit codes {r["exit_codes"]}'
      + (f'; FAILED: {r["failed"]}' if r['failed'] else ''))
    p('OK' if r['ok'] else 'NOT OK')


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--ticks', type=int, default=1_000_000, help='lockstep ticks to run (default 1000000)')
    ap.add_argument('--scenario', default='queues-equal')
    ap.add_argument('--episodes', type=int, default=10, help='episodes per update of the score estimator')
    ap.add_argument('--learning-rate', type=float, default=0.004)
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--domain-id', type=int, help="ROS_DOMAIN_ID (default: the environment's)")
    ap.add_argument('--out', help='directory for logs and the mixer result (default: a new temporary one)')
    ap.add_argument('--keep', action='store_true', help='keep the temporary directory')
    ap.add_argument('--start-timeout', type=float, default=120.0)
    ap.add_argument('--report-every', type=float, default=30.0, help='seconds between progress lines')
    ap.add_argument('--json', action='store_true', help='print one JSON object as the last line')
    ap.add_argument('--quiet', action='store_true')
    args = ap.parse_args(argv)
    if args.ticks < 1:
        ap.error('--ticks must be >= 1')
    soak = Soak(args)
    result = soak.run()
    print_report(result, file=sys.stderr if args.json else sys.stdout)
    if args.json:
        print(json.dumps(result), flush=True)
    if not args.out and not args.keep and result['ok']:
        shutil.rmtree(soak.out, ignore_errors=True)
    return 0 if result['ok'] else 1


if __name__ == '__main__':
    raise SystemExit(main())
