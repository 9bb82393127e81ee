"""The scenario orchestrator: ``improper-mixer-run SCENARIO``, a learning run through the real ROS 2 graph.

    improper-mixer-run queues-lqf --iterations 20 --out results/queues-lqf
    improper-mixer-run queues-equal --iterations 3 --runs 2 --rollouts 2 --no-bag --domain-id 70
    improper-mixer-run cartpole-symmetric --set plant.reward=alive --set mixer.dwell_ticks=2
    improper-mixer-run queues-equal --layout single          # every node in this one process

It loads ``config/<scenario>.yaml`` (:func:`improper_mixer.scenarios.load_scenario`), plans the
graph (:func:`improper_mixer.graph_plan.plan_graph`, the plant registry naming the executables) and
starts, each as its own process in its own process group, from
``install/improper_mixer/lib/improper_mixer``:
the recorder (unless ``--no-bag``), the simulator ``plant``, one process per base controller and,
once those are on the graph, the ``mixer``; every one with

    --ros-args --params-file config/<scenario>.yaml --params-file DIR/overrides.yaml
               -r __ns:=/<scenario_with_underscores> -r __node:=<name>

where DIR/overrides.yaml holds this run's overrides (the CLI flags, ``--set``, use_sim_time:=true
for all but the plant) in one section per node named ``/<ns>/<node>`` (see
:meth:`improper_mixer.graph_plan.GraphPlan.overrides_yaml` for why not ``-p``),
and its output in ``DIR/logs/<node>.log``. The mixer stops by itself after ``--iterations``
updates; the orchestrator then stops the other processes (SIGINT, then SIGTERM, then SIGKILL, by
process group), writes ``DIR/result.json`` and prints the final probabilities. It exits 0 when
every node exited 0; otherwise (a node died, failed to stop, or ``--timeout`` passed) it prints
the failing node's log tail and exits 1 (130 after SIGINT/SIGTERM, which stop everything cleanly).

``DIR/result.json`` has the keys of the offline experiment's result (``controllers,
final_probabilities, final_probabilities_std`` (0: one trial), ``support, c_bar, c_bar_t,
env_steps, seed, theta_history``...) plus everything the mixer wrote (``probability_history,
mean_returns, ticks, episodes, selection_counts``...) and the run's settings. ``c_bar`` is the
minimum over updates of the smallest probability on the support of the best mixture (the
experiment's known support; otherwise the controllers the final mixture gives > 0.05).

``--layout single`` builds every node in this process on one executor (no recorder process: the
recorder node runs in-process too when it is importable), which is what bench/ros_loop.py measures.
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import pathlib
import signal
import subprocess
import sys
import time
import traceback

from . import plants, scenarios
from .estimators import ROLLOUT_ESTIMATORS
from .graph_plan import GraphPlan, PlannedNode, coerce_like, namespace_of, parse_set, plan_graph

__all__ = ['main', 'build_plan', 'NodeSpec', 'parse_set', 'topic_table', 'summarize', 'overrides_yaml', 'ros_args']

ROOT = pathlib.Path(__file__).resolve().parents[1]
DEFAULT_ITERATIONS = 20
GRAPH_TIMEOUT = 60.0     # s for the plant, controllers (and recorder) to appear on the graph
STOP_GRACE = 10.0        # s between SIGINT and SIGTERM (Fast DDS takes ~2 s to tear down)
TERM_GRACE = 5.0         # s between SIGTERM and SIGKILL


# -- planning ------------------------------------------------------------------------------------
#: One node of the run (the graph plan's :class:`~improper_mixer.graph_plan.PlannedNode`).
NodeSpec = PlannedNode


def topic_table(sc: scenarios.Scenario, namespace: str):
    """(topic, type) of every topic of the scenario graph (docs/design.md), fully qualified."""
    cmd = sc.mixer['command_type']
    rows = [(f'{namespace}/plant/state', 'sensor_msgs/msg/JointState'),
            (f'{namespace}/plant/reward', 'sensor_msgs/msg/JointState'),
            (f'{namespace}/plant/command', cmd)]
    rows += [(f'{namespace}/{n}/command', cmd) for n in sc.controller_names]
    rows += [(f'{namespace}/mixer/selected', 'sensor_msgs/msg/JointState'),
             (f'{namespace}/mixer/probabilities', 'std_msgs/msg/Float64MultiArray'),
             (f'{namespace}/mixer/progress', 'sensor_msgs/msg/JointState'),
             ('/diagnostics', 'diagnostic_msgs/msg/DiagnosticArray'),
             ('/clock', 'rosgraph_msgs/msg/Clock')]
    return rows


def build_plan(sc: scenarios.Scenario, args, result_path: str, bag_dir: str | None) -> GraphPlan:
    """The run's graph plan (:func:`~improper_mixer.graph_plan.plan_graph`) with the CLI's overrides,
    plus the recorder first when recording: recorder, plant, controllers, mixer."""
    names = ['plant', 'mixer', 'recorder', *sc.controller_names]
    sets = parse_set(args.set, nodes=[*names, 'all'])
    shared = {}
    if args.seed is not None:
        shared['seed'] = int(args.seed)
    if args.episode_length is not None:
        shared['episode_length'] = int(args.episode_length)
    mixer = {'iterations': int(args.iterations), 'result_path': result_path}
    for key in ('estimator', 'learning_rate', 'episodes', 'runs', 'rollouts'):
        v = getattr(args, key)
        if v is not None:
            mixer[key] = v
    if bag_dir:  # start learning only once the recorder hears the mixer: the bag misses no tick
        mixer['wait_for_observers'] = 1
    mixer = {k: coerce_like(v, scenarios.MIXER_DEFAULTS.get(k)) for k, v in mixer.items()}
    plan = plan_graph(sc, namespace=namespace_of(sc.name), shared=shared, node_params={'mixer': mixer},
                      sets=sets)
    if bag_dir:  # the recorder starts first; its record of the run holds every node's effective parameters
        rows = topic_table(sc, plan.namespace)
        sections = {'plant': sc.plant, 'mixer': sc.mixer, **dict(sc.controllers)}
        effective = {n.name: {**sections.get(n.name, {}), **n.params} for n in plan}
        run_params = {'scenario': sc.name, 'scenario_file': str(sc.path), 'plant': effective['plant'],
                      'mixer': effective['mixer'], 'controllers': {n: effective[n] for n in sc.controller_names},
                      'overrides': sets, 'cli': {k: v for k, v in vars(args).items() if k != 'set'}}
        recorder = {**shared, 'use_sim_time': True, 'bag': bag_dir, 'topics': [t for t, _ in rows],
                    'types': [ty for _, ty in rows], 'run_parameters': json.dumps(run_params, default=str)}
        for src in (sets.get('all', {}), sets.get('recorder', {})):
            recorder.update(src)
        plan.nodes.insert(0, PlannedNode('recorder', 'recorder', 'recorder', recorder))
    return plan


def overrides_yaml(plan, namespace: str) -> str:
    """The run's overrides as a parameters file (see :meth:`GraphPlan.overrides_yaml`)."""
    nodes = list(plan)
    return GraphPlan(None, namespace, nodes).overrides_yaml()


def ros_args(spec: NodeSpec, sc: scenarios.Scenario, namespace: str, overrides_file=None) -> list:
    """``--ros-args --params-file <scenario> [--params-file <overrides>] -r __ns:=... -r __node:=...``"""
    return GraphPlan(sc, namespace, [spec]).ros_args(spec, overrides_file)


def executable_dir() -> pathlib.Path:
    """Where colcon installed the package's executables (what ``ros2 run improper_mixer`` runs)."""
    try:
        from ament_index_python.packages import get_package_prefix
        d = pathlib.Path(get_package_prefix('improper_mixer')) / 'lib' / 'improper_mixer'
        if d.is_dir():
            return d
    except Exception:  # noqa: BLE001 - not sourced: fall back to this checkout's install/
        pass
    return ROOT / 'install' / 'improper_mixer' / 'lib' / 'improper_mixer'


# -- results -------------------------------------------------------------------------------------
def summarize(sc: scenarios.Scenario, mixer_result: dict, settings: dict) -> dict:
    """result.json: the offline experiment's keys computed from the mixer's result, plus the mixer's."""
    names = list(mixer_result.get('controllers') or sc.controller_names)
    probs = mixer_result.get('probability_history') or []
    final = mixer_result.get('final_probabilities') or (probs[-1] if probs else [])
    support = None
    try:
        from .experiments import SPECS
        spec = SPECS.get(sc.name)
        if spec is not None and spec.support:
            support = [names.index(n) for n in spec.support if n in names]
    except Exception:  # noqa: BLE001 - the offline module is optional here
        support = None
    if not support:
        support = [i for i, p in enumerate(final) if p > 0.05] or list(range(len(names)))
    running, c_bar_t = float('inf'), []
    for p in probs:
        running = min(running, min(p[i] for i in support))
        c_bar_t.append(running)
    out = dict(mixer_result)
    out.update({
        'experiment': sc.name, 'scenario': sc.name, 'controllers': names,
        'final_probabilities': list(final), 'final_probabilities_std': [0.0] * len(final),
        'support': [names[i] for i in support],
        'c_bar': c_bar_t[-1] if c_bar_t else None, 'c_bar_t': c_bar_t,
        'env_steps': int(mixer_result.get('ticks', 0)), 'seed': mixer_result.get('seed', sc.mixer.get('seed')),
        'theta_history': mixer_result.get('theta_history', []),
        'trials': 1, 'iterations': mixer_result.get('iterations', max(0, len(probs) - 1)),
        'settings': settings,
    })
    return out


def _tail(path: pathlib.Path, lines: int = 30) -> str:
    try:
        text = path.read_text(errors='replace').splitlines()
    except OSError:
        return '(no log)'
    return '\n'.join(text[-lines:])


# -- the processes layout ------------------------------------------------------------------------
class _Stop(Exception):
    pass


class ProcessGraph:
    """Starts, watches and stops the graph's processes (by PID / process group only)."""

    def __init__(self, sc, plan: GraphPlan, namespace, out: pathlib.Path, env, timeout: float, quiet: bool = False):
        self.sc = sc
        self.plan = plan
        self.nodes = list(plan)
        self.namespace = namespace
        self.out = out
        self.logs = out / 'logs'
        self.env = env
        self.timeout = timeout
        self.quiet = quiet
        self.procs: dict = {}
        self.files: dict = {}
        self.exe_dir = executable_dir()
        self.overrides_file = None
        self.interrupted = False
        self.failures: list = []   # (node, reason)
        self.t0 = time.monotonic()

    def say(self, text):
        if not self.quiet:
            print(f'[improper-mixer-run] {text}', flush=True)

    def _on_signal(self, signum, frame):
        self.interrupted = True
        raise _Stop()

    def start(self, spec: NodeSpec):
        exe = self.exe_dir / spec.exe
        if not exe.exists():
            raise FileNotFoundError(f'{exe} is missing: run scripts/setup.sh (colcon build) first')
        cmd = [str(exe), *self.plan.ros_args(spec, self.overrides_file)]
        log = open(self.logs / f'{spec.name}.log', 'w')
        log.write('$ ' + ' '.join(cmd) + '\n')
        log.flush()
        self.files[spec.name] = log
        self.procs[spec.name] = subprocess.Popen(cmd, env=self.env, stdout=log, stderr=subprocess.STDOUT,
                                                 stdin=subprocess.DEVNULL, start_new_session=True)

    def _check_alive(self, names):
        for n in names:
            rc = self.procs[n].poll()
            if rc is not None:
                self.failures.append((n, f'exited with code {rc} before the run finished'))
                return False
        return True

    def _deadline_passed(self):
        return self.timeout > 0 and time.monotonic() - self.t0 > self.timeout

    def wait_graph(self, names, expect_subscribers: int) -> bool:
        """Until every node is on the graph and the plant's state has its readers."""
        import rclpy
        from rclpy.signals import SignalHandlerOptions
        ctx = rclpy.Context()
        rclpy.init(context=ctx, domain_id=int(self.env.get('ROS_DOMAIN_ID', 0)),
                   signal_handler_options=SignalHandlerOptions.NO)
        node = rclpy.create_node('_improper_mixer_run', namespace=self.namespace, context=ctx,
                                 start_parameter_services=False, enable_rosout=False)
        state_topic = f'{self.namespace}/plant/state'
        try:
            t_start = time.monotonic()
            while True:
                if not self._check_alive(self.procs):
                    return False
                seen = {(ns, n) for n, ns in node.get_node_names_and_namespaces()}
                missing = [n for n in names if (self.namespace, n) not in seen]
                if not missing and node.count_subscribers(state_topic) >= expect_subscribers:
                    time.sleep(0.5)  # the reverse matches (plant -> readers) settle too
                    return True
                if time.monotonic() - t_start > GRAPH_TIMEOUT or self._deadline_passed():
                    self.failures.append((missing[0] if missing else 'plant',
                                          f'not on the graph after {time.monotonic() - t_start:.0f} s '
                                          f'(missing: {missing or "readers of " + state_topic})'))
                    return False
                time.sleep(0.1)
        finally:
            node.destroy_node()
            rclpy.shutdown(context=ctx)

    def stop(self, names):
        """SIGINT every process group, then SIGTERM, then SIGKILL (by PID; never by name)."""
        live = [n for n in names if n in self.procs and self.procs[n].poll() is None]
        for n in live:
            self._signal(n, signal.SIGINT)
        self._wait(live, STOP_GRACE)
        still = [n for n in live if self.procs[n].poll() is None]
        for n in still:
            self.failures.append((n, f'did not stop within {STOP_GRACE:.0f} s of SIGINT'))
            self._signal(n, signal.SIGTERM)
        self._wait(still, TERM_GRACE)
        for n in still:
            if self.procs[n].poll() is None:
                self._signal(n, signal.SIGKILL)
                self.procs[n].wait()

    def _signal(self, name, sig):
        try:
            os.killpg(self.procs[name].pid, sig)
        except ProcessLookupError:
            pass

    def _wait(self, names, grace):
        deadline = time.monotonic() + grace
        for n in names:
            try:
                self.procs[n].wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass

    def close_logs(self):
        for f in self.files.values():
            f.close()

    def run(self) -> int | None:
        """Run the graph until the mixer exits. Returns the mixer's exit code (None if it never ran)."""
        old = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        self.logs.mkdir(parents=True, exist_ok=True)
        self.overrides_file = self.out / 'overrides.yaml'
        self.overrides_file.write_text(self.plan.overrides_yaml())
        mixer_rc = None
        names = [s.name for s in self.plan]
        try:
            first = [s for s in self.plan if s.role != 'mixer']
            for s in first:
                self.start(s)
            self.say(f'started {", ".join(s.name for s in first)} in {self.namespace} '
                     f'(ROS_DOMAIN_ID={self.env.get("ROS_DOMAIN_ID", "0")}); logs in {self.logs}')
            readers = sum(1 for s in first if s.role in ('controller', 'recorder'))
            if not self.wait_graph([s.name for s in first], readers):
                return None
            mixer = next(s for s in self.plan if s.role == 'mixer')
            self.start(mixer)
            self.say(f'graph is up after {time.monotonic() - self.t0:.1f} s; started the mixer '
                     f'({mixer.params.get("iterations")} updates)')
            pos = 0
            # A controller that dies does not stop the run: the mixer masks it and learns with the
            # others (it is still reported, and makes the exit code non-zero, at the end). The plant
            # and the recorder are essential.
            controllers = [s.name for s in self.plan if s.role == 'controller']
            essential = [n for n in names if n != 'mixer' and n not in controllers]
            reported = set()
            while True:
                mixer_rc = self.procs['mixer'].poll()
                pos = self._echo_progress(pos)
                if mixer_rc is not None:
                    break
                if not self._check_alive(essential):
                    break
                for n in controllers:
                    rc_n = self.procs[n].poll()
                    if rc_n is not None and n not in reported:
                        reported.add(n)
                        self.say(f'controller {n!r} exited with code {rc_n}; the mixer masks it and goes on')
                if self._deadline_passed():
                    self.failures.append(('mixer', f'--timeout {self.timeout:.0f} s passed before the run finished'))
                    break
                time.sleep(0.1)
            self._echo_progress(pos)
        except _Stop:
            self.say('interrupted: stopping every node')
        finally:
            signal.signal(signal.SIGINT, signal.SIG_IGN)
            signal.signal(signal.SIGTERM, signal.SIG_IGN)
            try:
                # the mixer first (it writes what it has learned), then the rest
                self.stop(['mixer'])
                self.stop([n for n in reversed(names) if n != 'mixer'])
            finally:
                for s, h in old.items():
                    signal.signal(s, h)
                self.close_logs()
        if 'mixer' in self.procs:
            mixer_rc = self.procs['mixer'].returncode
        for n, p in self.procs.items():
            if p.returncode not in (0, None) and not any(f[0] == n for f in self.failures):
                self.failures.append((n, f'exited with code {p.returncode}'))
        return mixer_rc

    def _echo_progress(self, pos: int) -> int:
        """Print the mixer's per-update log lines as they come."""
        path = self.logs / 'mixer.log'
        try:
            with open(path, errors='replace') as f:
                f.seek(pos)
                chunk = f.read()
        except OSError:
            return pos
        if not chunk:
            return pos
        keep = chunk.rfind('\n') + 1
        for line in chunk[:keep].splitlines():
            if ']: update ' in line or '[ERROR]' in line or 'finished' in line:
                self.say('mixer: ' + line.split(']: ', 1)[-1])
        return pos + len(chunk[:keep].encode())


# -- the single-process layout -------------------------------------------------------------------
def run_single(sc, plan, namespace, out: pathlib.Path, env, timeout: float, quiet=False):
    """Every node in this process on one executor; returns (exit code, mixer result or None, failures)."""
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.parameter import Parameter

    from .mixer_node import MixerNode
    from .ros_util import make_executor

    def overrides(spec):
        return [Parameter(k, value=v) for k, v in spec.params.items()
                if not (isinstance(v, (list, tuple)) and not v)]

    os.environ['ROS_DOMAIN_ID'] = env.get('ROS_DOMAIN_ID', os.environ.get('ROS_DOMAIN_ID', '0'))
    rclpy.init(args=['--ros-args', '--params-file', str(sc.path)])
    nodes, failures = [], []
    mixer = None
    rc = 0
    try:
        for spec in plan:
            kw = dict(namespace=namespace, parameter_overrides=overrides(spec))
            if spec.role == 'plant':  # the registry names the node class the executable runs
                cls = plants.import_object(sc.plant_spec.node_class)
                nodes.append(cls('plant', default_plant=spec.kind, **kw))
            elif spec.role == 'controller':
                cls = plants.import_object(sc.controller_kind(spec.name).node_class)
                nodes.append(cls(spec.name, kind=spec.kind, **kw))
            elif spec.role == 'recorder':
                try:
                    from .bag import recorder as recorder_mod
                    cls = getattr(recorder_mod, 'Recorder')
                except (ImportError, AttributeError) as exc:
                    print(f'[improper-mixer-run] no in-process recorder ({exc}); not recording', flush=True)
                    continue
                nodes.append(cls(**kw))
            else:
                mixer = MixerNode(**kw)
                nodes.append(mixer)
        if not quiet:
            print(f'[improper-mixer-run] single process: {", ".join(n.get_name() for n in nodes)} in {namespace}',
                  flush=True)
        t0 = time.monotonic()
        executor = make_executor()
        for n in nodes:
            executor.add_node(n)
        done = mixer.done
        style = os.environ.get('IMPROPER_MIXER_SPIN', 'once')
        try:
            while rclpy.ok() and not done.done():
                if style == 'future':
                    executor.spin_until_future_complete(done, timeout_sec=0.5)
                else:
                    # 200 events per ok()/timeout check: the checks cost more than a tick's callbacks
                    for _ in range(200):
                        executor.spin_once(timeout_sec=0.1)
                        if done.done():
                            break
                if timeout > 0 and time.monotonic() - t0 > timeout:
                    failures.append(('mixer', f'--timeout {timeout:.0f} s passed before the run finished'))
                    break
        finally:
            executor.shutdown()
        if not mixer.done.done():
            rc = 130 if not failures else 1
            mixer.write_result()
        elif mixer.exit_code:
            failures.append(('mixer', f'failed (exit code {mixer.exit_code})'))
    except (KeyboardInterrupt, ExternalShutdownException):
        rc = 130
        if mixer is not None:
            mixer.write_result()
    except Exception as exc:  # noqa: BLE001 - report the failing node's error
        failures.append(('single', f'{type(exc).__name__}: {exc}\n{traceback.format_exc()}'))
    finally:
        for n in nodes:
            closer = getattr(n, 'close', None)
            if closer is not None:
                closer()
            n.destroy_node()
        rclpy.try_shutdown()
    result = mixer.result() if mixer is not None else None
    return rc or (1 if failures else 0), result, failures


# -- CLI -----------------------------------------------------------------------------------------
def _parser():
    ap = argparse.ArgumentParser(prog='improper-mixer-run', description=__doc__.split('\n\n')[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('scenario', help=f'one of {", ".join(scenarios.SCENARIOS)} (or a scenario .yaml)')
    ap.add_argument('--iterations', type=int, default=DEFAULT_ITERATIONS,
                    help=f'gradient updates before the mixer stops (default {DEFAULT_ITERATIONS})')
    ap.add_argument('--seed', type=int, help="the run's seed (all nodes; default: the scenario's)")
    ap.add_argument('--out', help='output directory (default results/<scenario>)')
    bag = ap.add_mutually_exclusive_group()
    bag.add_argument('--bag', help='bag directory (default bags/<scenario>-<UTC time>/)')
    bag.add_argument('--no-bag', action='store_true', help='do not record')
    ap.add_argument('--estimator', choices=ROLLOUT_ESTIMATORS)
    ap.add_argument('--learning-rate', type=float)
    ap.add_argument('--episodes', type=int, help='episodes per update (score estimator)')
    ap.add_argument('--runs', type=int, help='GradEst runs per update (paper estimator)')
    ap.add_argument('--rollouts', type=int, help='GradEst rollouts per run (paper estimator)')
    ap.add_argument('--episode-length', type=int, help='ticks per episode (plant and mixer)')
    ap.add_argument('--set', action='append', default=[], metavar='NODE.PARAM=VALUE',
                    help='override a node parameter (YAML value; NODE may be "all"); repeatable')
    ap.add_argument('--layout', choices=('processes', 'single'), default='processes')
    ap.add_argument('--domain-id', type=int, help='ROS_DOMAIN_ID for the graph (default: the environment\'s)')
    ap.add_argument('--timeout', type=float, default=0.0, help='fail after this many seconds (0: none)')
    ap.add_argument('--quiet', action='store_true', help='print only the final probabilities')
    ap.add_argument('--no-evaluate', dest='evaluate', action='store_false',
                    help="skip the offline evaluation of the learned mixture (falls table, delays, values)")
    return ap


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    try:
        sc = scenarios.load_scenario(args.scenario)
        if args.iterations < 1:
            raise ValueError(f'--iterations must be >= 1, got {args.iterations}')
        if args.domain_id is not None and not (0 <= args.domain_id <= 232):
            raise ValueError(f'--domain-id must be in 0..232, got {args.domain_id}')
        out = pathlib.Path(args.out or pathlib.Path('results') / sc.name).resolve()
        stamp = datetime.datetime.now(datetime.timezone.utc).strftime('%Y%m%dT%H%M%SZ')
        bag_dir = None if args.no_bag else str(pathlib.Path(args.bag or pathlib.Path('bags') / f'{sc.name}-{stamp}').resolve())
        mixer_result_path = out / 'mixer_result.json'
        plan = build_plan(sc, args, str(mixer_result_path), bag_dir)
    except ValueError as exc:
        print(f'improper-mixer-run: error: {exc}', file=sys.stderr)
        return 2
    if bag_dir and args.layout == 'processes':
        import importlib.util
        if importlib.util.find_spec('improper_mixer.bag.recorder') is None:
            print('[improper-mixer-run] warning: the recorder (improper_mixer.bag.recorder) is not installed; '
                  'running without a bag', flush=True)
            plan.nodes = [s for s in plan if s.role != 'recorder']
            bag_dir = None
    out.mkdir(parents=True, exist_ok=True)
    if mixer_result_path.exists():
        mixer_result_path.unlink()
    env = dict(os.environ)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    if args.domain_id is not None:
        env['ROS_DOMAIN_ID'] = str(args.domain_id)
    namespace = namespace_of(sc.name)
    settings = {'layout': args.layout, 'namespace': namespace, 'bag': bag_dir,
                'domain_id': env.get('ROS_DOMAIN_ID'), 'nodes': {s.name: s.params for s in plan},
                'scenario_file': str(sc.path)}
    t0 = time.monotonic()
    if args.layout == 'single':
        rc, mixer_result, failures = run_single(sc, plan, namespace, out, env, args.timeout, args.quiet)
        logs = None
    else:
        graph = ProcessGraph(sc, plan, namespace, out, env, args.timeout, args.quiet)
        mixer_rc = graph.run()
        failures = graph.failures
        logs = graph.logs
        mixer_result = None
        if mixer_result_path.exists():
            try:
                mixer_result = json.loads(mixer_result_path.read_text())
            except (OSError, ValueError) as exc:
                failures.append(('mixer', f'unreadable result {mixer_result_path}: {exc}'))
        elif mixer_rc is not None:
            failures.append(('mixer', f'wrote no result at {mixer_result_path}'))
        rc = 130 if graph.interrupted else (1 if failures or mixer_rc not in (0,) else 0)
        settings['exit_codes'] = {n: p.returncode for n, p in graph.procs.items()}
    settings['wall_time_s'] = time.monotonic() - t0
    if mixer_result is not None:
        result = summarize(sc, mixer_result, settings)
        result['complete'] = rc == 0
        if args.evaluate and result['final_probabilities']:
            # the experiment's own figures for the learned mixture (falls table, delays, values),
            # computed offline with the run's episode length and discount
            try:
                from .experiments import SPECS, evaluate_mixture
                mixer_params = {**sc.mixer, **next(p.params for p in plan if p.role == 'mixer')}
                result['figures'] = evaluate_mixture(
                    sc.name if sc.name in SPECS else str(sc.path), result['final_probabilities'],
                    int(result['seed'] or 0),
                    episode_length=int(mixer_params['episode_length']), gamma=float(mixer_params['gamma']))
            except Exception as exc:  # noqa: BLE001 - the run itself succeeded; say why there are no figures
                result['figures'] = {'error': f'{type(exc).__name__}: {exc}'}
        (out / 'result.json').write_text(json.dumps(result, indent=1) + '\n')
        names = result['controllers']
        probs = ', '.join(f'{n}={p:.4f}' for n, p in zip(names, result['final_probabilities']))
        print(f'final probabilities after {result["iterations"]} updates ({result["ticks"]} ticks, '
              f'{settings["wall_time_s"]:.1f} s): {probs}', flush=True)
        print(f'c_bar = {result["c_bar"]:.4f} on {result["support"]}; result in {out / "result.json"}'
              + (f'; bag in {bag_dir}' if bag_dir else ''), flush=True)
    for node, reason in failures:
        print(f'improper-mixer-run: node {node!r} failed: {reason}', file=sys.stderr)
        if logs is not None and (logs / f'{node}.log').exists():
            print(f'--- last lines of {logs / (node + ".log")} ---\n{_tail(logs / (node + ".log"))}\n---',
                  file=sys.stderr)
    if rc == 130:
        print('improper-mixer-run: interrupted; every node was stopped', file=sys.stderr)
    return rc


if __name__ == '__main__':
    raise SystemExit(main())
