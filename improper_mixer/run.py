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
and its output in ``DIR/logs/<node>.log`` (``DIR/pids.json``: each node's PID). The mixer stops by itself after ``--iterations``
updates; the orchestrator then stops the other processes (SIGINT, then SIGTERM, then SIGKILL, by
process group), writes ``DIR/result.json`` and prints the final probabilities. It exits 0 when
every node exited 0; 2 for a bad command line, scenario file, path, environment or parameter
(one line: before any node starts when it can be seen from here, otherwise the refusing node's
own error line, once); otherwise (a node died, failed to stop, or ``--timeout`` passed) it prints
the failing node's log tail and exits 1 (130 after SIGINT/SIGTERM, which stop everything cleanly).

Isolation: a run takes a ROS domain of its own, one that no other run holds (a lock file per
domain, :data:`DOMAIN_LOCK_DIR`) and no participant uses (no bound UDP port of the domain's RTPS
range), and prints it; two runs at once never hear each other's plant. ``--domain-id N`` shares
domain N instead, and says so. Every node gets SIGTERM when the orchestrator dies
(PR_SET_PDEATHSIG), and a watchdog process SIGKILLs a node that outlives that by
:data:`STOP_GRACE` s, so a SIGKILLed run leaves nothing running. The mixer checkpoints to
``DIR/checkpoint.json`` (unless the scenario names a checkpoint_path); if it dies without writing
its result, ``DIR/result.json`` is rebuilt from that checkpoint (``from_checkpoint``) and the run
exits 1. result.json is strict JSON: a non-finite value is written as null, flagged, and the run
exits non-zero. ``--dry-run`` makes every check and prints the plan without starting anything.

``DIR/result.json`` has the keys of the offline experiment's result (``controllers,
final_probabilities, final_probabilities_std`` (0: one trial), ``support, c_bar, c_bar_t,
env_steps, seed, theta_history``...) plus everything the mixer wrote (``probability_history,
mean_returns, ticks, episodes, selection_counts``...) and the run's settings. ``c_bar`` is the
minimum over updates of the smallest probability on the support of the best mixture (the
experiment's known support; otherwise the controllers the final mixture gives > 0.05).

``--layout single`` builds every node in this process on one executor (no recorder process: the
recorder node runs in-process too when it is importable), which is what bench/ros_loop.py measures;
with ``--plants N`` it makes each group one process (``fleet_group``: its plant, controllers and
mixer on one executor) beside the learner's.
"""
from __future__ import annotations

import argparse
import ctypes
import datetime
import fcntl
import json
import math
import os
import pathlib
import select
import signal
import subprocess
import sys
import tempfile
import time
import traceback

from . import plants, scenarios
from .estimators import ROLLOUT_ESTIMATORS
from .files import atomic_write_json, finite_or_none
from .graph_plan import GraphPlan, PlannedNode, coerce_like, namespace_of, parse_set, plan_fleet, plan_graph

__all__ = ['main', 'build_plan', 'NodeSpec', 'parse_set', 'topic_table', 'summarize', 'overrides_yaml', 'ros_args']

ROOT = pathlib.Path(__file__).resolve().parents[1]
DEFAULT_ITERATIONS = 20
GRAPH_TIMEOUT = 60.0     # s for the plant, controllers (and recorder) to appear on the graph
STOP_GRACE = 10.0        # s between SIGINT and SIGTERM (Fast DDS takes ~2 s to tear down)
TERM_GRACE = 5.0         # s between SIGTERM and SIGKILL
#: Stop the nodes one at a time, each after the previous one has exited, rather than all at once.
#: A node in destroy_node deletes its Fast DDS endpoints on its main thread; if its event thread is
#: then handling a remote participant (its removal, or the lease check of one), the two can take
#: each other's locks (eProsima/Fast-DDS#6502 and #6193: ResourceEvent::unregister_timer against
#: PDP::check_remote_participant_liveliness) and the node hangs in destroy_node until SIGTERM.
#: Stopping every node at once makes every teardown overlap every other node's departure; one at a
#: time, a node deletes its endpoints while its peers are alive and quiet.
SEQUENTIAL_STOP = True
#: Domains an isolated run picks from (the test fixtures use 1..100; 232 is the highest domain whose
#: Fast DDS ports fit in 16 bits).
AUTO_DOMAINS = range(101, 233)
#: Where a run holds the lock of its domain (one file per domain; flock, released at its exit).
DOMAIN_LOCK_DIR = pathlib.Path(tempfile.gettempdir()) / 'improper_mixer-domains'
INT32_MAX = (1 << 31) - 1


class UsageError(ValueError):
    """A bad command line, file or environment: one line, exit code 2, before any node starts."""


# -- planning ------------------------------------------------------------------------------------
#: One node of the run (the graph plan's :class:`~improper_mixer.graph_plan.PlannedNode`).
NodeSpec = PlannedNode


def topic_table(sc: scenarios.Scenario, namespace: str, plants: int | None = None):
    """(topic, type) of every topic of the scenario graph (docs/design.md), fully qualified."""
    cmd = sc.mixer['command_type']
    if plants:  # a fleet: every group's topics, its clock, and the learner's
        rows = []
        for i in range(plants):
            gns = f'{namespace}/group_{i}'
            rows += [r for r in topic_table(sc, gns) if r[0] != '/diagnostics' and r[0] != '/clock']
            rows.append((f'{gns}/clock', 'rosgraph_msgs/msg/Clock'))
        rows += [(f'{namespace}/learner/{t}', 'std_msgs/msg/String')
                 for t in ('theta', 'plans', 'results', 'group_status')]
        rows += [(f'{namespace}/learner/probabilities', 'std_msgs/msg/Float64MultiArray'),
                 (f'{namespace}/learner/progress', 'sensor_msgs/msg/JointState'),
                 ('/diagnostics', 'diagnostic_msgs/msg/DiagnosticArray')]
        return rows
    rows = [(f'{namespace}/plant/state', 'sensor_msgs/msg/JointState'),
            (f'{namespace}/plant/reward', 'sensor_msgs/msg/JointState'),
            (f'{namespace}/plant/command', cmd),
            (f'{namespace}/plant/admissible', 'std_msgs/msg/String')]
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
    names = ['plant', 'mixer', 'recorder', *sc.controller_names] + (['learner'] if args.plants else [])
    sets = parse_set(args.set, nodes=[*names, 'all'])
    scenarios.check_overrides(sc, sets)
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
    if args.plants:
        groups = str(pathlib.Path(result_path).parent / 'groups' / '{group}.json')
        plan = plan_fleet(sc, args.plants, namespace=namespace_of(sc.name), shared=shared,
                          node_params={'mixer': mixer}, sets=sets, group_results=groups,
                          one_process=args.layout == 'single')
    else:
        plan = plan_graph(sc, namespace=namespace_of(sc.name), shared=shared, node_params={'mixer': mixer},
                          sets=sets)
    if bag_dir:  # the recorder starts first; its record of the run holds every node's effective parameters
        rows = topic_table(sc, plan.namespace, args.plants)
        sections = {'plant': sc.plant, 'mixer': sc.mixer, **dict(sc.controllers)}
        first = 'group_0/' if args.plants else ''
        effective = {n.key: {**sections.get(n.name, {}), **n.params} for g in plan for n in (g.members or (g,))}
        run_params = {'scenario': sc.name, 'scenario_file': str(sc.path), 'plant': effective[first + 'plant'],
                      'mixer': effective[first + 'mixer'],
                      'controllers': {n: effective[first + n] for n in sc.controller_names},
                      'plants': args.plants or 1, 'learner': effective.get('learner'),
                      'overrides': sets, 'cli': {k: v for k, v in vars(args).items() if k != 'set'}}
        # a fleet has a sim time per group (each on its own clock topic): the recorder stamps by wall time
        recorder = {**shared, 'use_sim_time': not args.plants, 'bag': bag_dir, 'topics': [t for t, _ in rows],
                    'types': [ty for _, ty in rows], 'run_parameters': json.dumps(run_params, default=str)}
        if args.plants:  # transient-local by design (ros_util.HISTORY_QOS, LATCHED_QOS): subscribed so, a
            # writer the recorder matches late still hands it what it sent before
            recorder['latched'] = ['mixer/probabilities', 'learner/theta', 'learner/probabilities',
                                   'learner/progress', 'learner/plans', 'learner/results']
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


def node_error_line(log: pathlib.Path) -> str:
    """The error line a node printed when it refused its configuration (its last ``error:`` line)."""
    try:
        lines = log.read_text(errors='replace').splitlines()
    except OSError:
        return '(no log)'
    for line in reversed(lines):
        if 'error: ' in line and not line.startswith('$ '):
            return line.split('error: ', 1)[1].strip()
    return lines[-1].strip() if lines else '(empty log)'


def _tail(path: pathlib.Path, lines: int = 30) -> str:
    try:
        text = path.read_text(errors='replace').splitlines()
    except OSError:
        return '(no log)'
    return '\n'.join(text[-lines:])


# -- checks before anything starts ---------------------------------------------------------------
def check_writable_dir(path: pathlib.Path, what: str) -> pathlib.Path:
    """Create directory ``path`` (and its parents) and prove it writable with a temporary file.

    A user's ``--out`` on a read-only file system, under a file, or where a file of that name
    exists is a one-line :class:`UsageError`, before any node starts (not a traceback at the
    first write, or a node failing at its first update).
    """
    path = pathlib.Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix='.write-test-'):
            pass
    except FileExistsError:
        raise UsageError(f'{what} {path} exists and is not a directory') from None
    except OSError as exc:
        raise UsageError(f'{what} {path} is not a writable directory ({exc.strerror or exc})') from None
    return path


def check_new_dir(path: pathlib.Path, what: str) -> None:
    """``path`` is a directory the run may create (a bag): its parent is writable, and it is not a file."""
    path = pathlib.Path(path)
    if path.exists() and not path.is_dir():
        raise UsageError(f'{what} {path} exists and is not a directory')
    check_writable_dir(path.parent, f'the parent of {what}')


def check_file_target(path: str, what: str) -> None:
    """``path`` is a file the run may write (checkpoint, result): not a directory, parent writable."""
    target = pathlib.Path(path)
    if target.is_dir():
        raise UsageError(f'{what} {target} is a directory, not a file')
    check_writable_dir(target.parent, f'the directory of {what}')


def check_mixer_parameters(params: dict) -> None:
    """The mixer's start-up validation (:meth:`improper_mixer.config.MixerConfig.from_params`) on
    the run's mixer parameters, before any node starts: a bad value is the same one line the
    mixer would print, without starting (and stopping) a graph first."""
    from .config import MixerConfig
    flat = {}
    for key, value in params.items():
        if key == 'inputs' and isinstance(value, dict):
            for name, sub in value.items():
                for k, v in (sub.items() if isinstance(sub, dict) else ()):
                    flat[f'inputs.{name}.{k}'] = v
        else:
            flat[key] = value
    flat.pop('use_sim_time', None)
    try:
        MixerConfig.from_params(flat)
    except (ValueError, TypeError) as exc:
        raise UsageError(f'mixer: {str(exc).splitlines()[0]}') from None


def env_domain_id(env) -> int | None:
    """``ROS_DOMAIN_ID`` of ``env`` as an int (None when unset or empty); UsageError if malformed."""
    text = env.get('ROS_DOMAIN_ID', '').strip()
    if not text:
        return None
    try:
        value = int(text)
    except ValueError:
        value = -1
    if not 0 <= value <= 232:
        raise UsageError(f'ROS_DOMAIN_ID={text!r} is not a domain (an integer in 0..232); fix or unset it, '
                         'or pass --domain-id')
    return value


def domain_in_use(domain: int) -> bool:
    """Whether a DDS participant of ``domain`` is on this machine: a bound UDP port of the domain's range.

    Fast DDS (RTPS) ports are 7400 + 250 * domain + offsets below 250 (discovery 0/10, user
    data 1/11, plus 2 per participant), so a port of that range in /proc/net/udp{,6} is a
    participant of that domain -- a graph started by hand or by another tool, which the lock
    files of :func:`claim_domain` would not see.
    """
    lo, hi = 7400 + 250 * domain, 7400 + 250 * (domain + 1)
    for table in ('/proc/net/udp', '/proc/net/udp6'):
        try:
            lines = pathlib.Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            try:
                port = int(line.split()[1].rsplit(':', 1)[1], 16)
            except (IndexError, ValueError):
                continue
            if lo <= port < hi:
                return True
    return False


def claim_domain(domain: int):
    """The open, exclusively locked lock file of ``domain`` (None if another run holds it).

    The lock lives as long as the file stays open (this process); a killed run releases it.
    """
    DOMAIN_LOCK_DIR.mkdir(parents=True, exist_ok=True)
    f = open(DOMAIN_LOCK_DIR / f'{domain}.lock', 'a+')
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.close()
        return None
    f.seek(0)
    f.truncate()
    f.write(f'{os.getpid()}\n')
    f.flush()
    return f


def pick_free_domain(candidates=AUTO_DOMAINS):
    """(domain, lock file) of the first candidate no other run holds and no participant uses.

    Candidates are tried from an offset given by this process id, so that runs started at the
    same moment try different domains first; the lock settles any tie.
    """
    candidates = list(candidates)
    start = os.getpid() % len(candidates)
    for d in candidates[start:] + candidates[:start]:
        try:
            lock = claim_domain(d)
        except OSError as exc:
            raise UsageError(f'cannot create the domain lock directory {DOMAIN_LOCK_DIR}: {exc.strerror}') from None
        if lock is None:
            continue
        if domain_in_use(d):
            lock.close()
            continue
        return d, lock
    raise UsageError(f'no free ROS domain in {candidates[0]}..{candidates[-1]} (every one is locked by another '
                     'run or has participants); pass --domain-id to share one')


def meminfo_available() -> int | None:
    """MemAvailable of /proc/meminfo in bytes (None where there is no such file)."""
    try:
        for line in pathlib.Path('/proc/meminfo').read_text().splitlines():
            if line.startswith('MemAvailable:'):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def check_memory(need_bytes: float, what: str, hint: str) -> None:
    """UsageError when ``need_bytes`` (an estimate) exceed what /proc/meminfo says is available."""
    have = meminfo_available()
    if have is not None and not need_bytes <= have:
        raise UsageError(f'{what} needs about {need_bytes / 2**30:.3g} GiB, more than the '
                         f'{have / 2**30:.1f} GiB this machine has available (/proc/meminfo); {hint}')


def run_memory_estimate(sc, plan) -> float:
    """Bytes the biggest buffers of a run take: the plant's noise block of one episode and the
    mixer's record of one update's episodes (rewards, selections; a few doubles per tick)."""
    from .plant import noise_stride
    mixer = {**sc.mixer, **plan.node(plan.main).params}
    lt = int(mixer['episode_length'])
    try:
        plant = sc.build_plant()
        stride = noise_stride(plant, lt)
    except Exception:  # noqa: BLE001 - the plant node reports a bad model
        stride = lt
    try:  # an upper bound from the numbers alone (building the learner would allocate them)
        if mixer['estimator'] == 'score':
            per_update = max(1.0, float(mixer['episodes']))
        else:
            per_update = 2.0 * max(1.0, float(mixer['runs'])) * max(1.0, float(mixer['rollouts']))
    except (TypeError, ValueError, KeyError):  # the mixer's validation reports them
        per_update = 1.0
    return 8.0 * (2 * stride + 4 * lt * per_update)


def strict_json(data) -> str:
    """``data`` as strict JSON (no NaN/Infinity); ValueError naming the first non-finite entry."""
    def walk(x, where):
        if isinstance(x, float) and not math.isfinite(x):
            raise ValueError(f'{where or "the result"} is {x} (non-finite)')
        if isinstance(x, dict):
            for k, v in x.items():
                walk(v, f'{where}.{k}' if where else str(k))
        elif isinstance(x, (list, tuple)):
            for i, v in enumerate(x):
                walk(v, f'{where}[{i}]')
    walk(data, '')
    return json.dumps(data, indent=1, allow_nan=False) + '\n'


def result_from_checkpoint(sc, plan, path: pathlib.Path) -> dict | None:
    """What the mixer had learned at its last checkpoint, in the mixer's result layout (None if
    there is no readable checkpoint): the run's result when the mixer was killed."""
    try:
        state = json.loads(path.read_text())
        mixer = {**sc.mixer, **plan.node(plan.main).params}
        learner = scenarios.learner_from_params(len(sc.controllers), mixer)
        learner.load_state_dict(state['learner'])
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return {'controllers': list(state.get('controllers') or sc.controller_names),
            'theta_history': [list(map(float, t)) for t in learner.theta_history()],
            'probability_history': [list(map(float, q)) for q in learner.probability_history()],
            'final_probabilities': [float(q) for q in learner.probabilities],
            'mean_returns': [float(r.mean_return) for r in learner.history],
            'iterations': int(learner.iteration), 'ticks': int(state.get('ticks', 0)),
            'episodes': int(state.get('episodes', 0)), 'seed': mixer.get('seed'),
            'estimator': mixer.get('estimator'), 'from_checkpoint': str(path)}


# -- children that die with the run --------------------------------------------------------------
PR_SET_PDEATHSIG = 1
_libc = None


def die_with_parent(parent_pid: int):
    """A Popen ``preexec_fn``: the child gets SIGTERM when its parent dies (prctl
    PR_SET_PDEATHSIG), so that a SIGKILLed orchestrator leaves no node running (a node stops
    cleanly on SIGTERM; the :class:`Watchdog` kills one that does not)."""
    def preexec():
        if _libc is not None:
            _libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
        if os.getppid() != parent_pid:  # the parent died before prctl took effect
            os.kill(os.getpid(), signal.SIGTERM)
    return preexec


try:
    _libc = ctypes.CDLL(None, use_errno=True)
except OSError:  # pragma: no cover - no libc (not Linux)
    _libc = None

# The watchdog process: reads the pids of the run's nodes on stdin, one a line, and holds a pidfd
# of each; end of input without the line "done" means the run died (SIGKILL): then it sends
# SIGTERM to every node still alive, waits TERM_GRACE + STOP_GRACE for them (pidfds: no polling,
# no pid reuse) and SIGKILLs the rest. Children of the nodes share their session and are killed
# with them (os.killpg by the node's pid, which is its process group).
WATCHDOG = r"""
import os, select, signal, sys
fds, done = {}, False
for line in sys.stdin:
    line = line.strip()
    if line == 'done':
        done = True
        break
    try:
        fds[int(line)] = os.pidfd_open(int(line))
    except (ValueError, OSError):
        pass
if done:
    sys.exit(0)
def alive(pid):
    try:
        signal.pidfd_send_signal(fds[pid], 0)
        return True
    except OSError:
        return False
for sig, grace in ((signal.SIGTERM, float(sys.argv[1])), (signal.SIGKILL, 5.0)):
    live = [p for p in fds if alive(p)]
    for p in live:
        try:
            os.killpg(p, sig)
        except OSError:
            signal.pidfd_send_signal(fds[p], sig)
    pending = {fds[p] for p in live}
    while pending:
        ready, _, _ = select.select(list(pending), [], [], grace)
        if not ready:
            break
        pending -= set(ready)
    if not pending:
        break
"""


class Watchdog:
    """The orchestrator's watchdog (:data:`WATCHDOG`): ends the nodes if the orchestrator dies."""

    def __init__(self, env):
        self.proc = subprocess.Popen([sys.executable, '-c', WATCHDOG, str(STOP_GRACE)], stdin=subprocess.PIPE,
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, text=True,
                                     start_new_session=True, env=env)

    def watch(self, pid: int) -> None:
        try:
            self.proc.stdin.write(f'{pid}\n')
            self.proc.stdin.flush()
        except (BrokenPipeError, ValueError, OSError):
            pass

    def close(self) -> None:
        """Every node is stopped: let the watchdog exit."""
        try:
            self.proc.stdin.write('done\n')
            self.proc.stdin.close()
        except (BrokenPipeError, ValueError, OSError):
            pass
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


# -- the processes layout ------------------------------------------------------------------------
class _Stop(Exception):
    pass


class ProcessGraph:
    """Starts, watches and stops the graph's processes (by PID / process group only)."""

    def __init__(self, sc, plan: GraphPlan, namespace, out: pathlib.Path, env, timeout: float, quiet: bool = False,
                 watchdog: Watchdog | None = None):
        self.watchdog = watchdog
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
        self.config_errors: list = []  # (node, its error line): a node refused its parameters
        self.stop_seconds: dict = {}  # node -> s from SIGINT to its exit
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
        cmd = [str(exe), *spec.argv, *self.plan.ros_args(spec, self.overrides_file)]
        path = self.logs / f'{spec.key}.log'   # a fleet group's nodes: logs/group_<i>/<node>.log
        path.parent.mkdir(parents=True, exist_ok=True)
        log = open(path, 'w')
        log.write('$ ' + ' '.join(cmd) + '\n')
        log.flush()
        self.files[spec.key] = log
        self.procs[spec.key] = subprocess.Popen(cmd, env=self.env, stdout=log, stderr=subprocess.STDOUT,
                                                stdin=subprocess.DEVNULL, start_new_session=True,
                                                preexec_fn=die_with_parent(os.getpid()))
        if self.watchdog is not None:
            self.watchdog.watch(self.procs[spec.key].pid)
        # which process is which node, for whoever must signal one of them (by PID, never by name)
        atomic_write_json(self.out / 'pids.json', {k: p.pid for k, p in self.procs.items()})

    def plan_groups(self) -> int:
        return len({s.group for s in self.plan if s.group})

    def _check_alive(self, names):
        for n in names:
            rc = self.procs[n].poll()
            if rc is not None:
                self.failures.append((n, f'exited with code {rc} before the run finished'))
                if rc == 2:  # the nodes' configuration errors (ros_util.fail): one line in the log
                    self.config_errors.append((n, node_error_line(self.logs / f'{n}.log')))
                return False
        return True

    def _deadline_passed(self):
        return self.timeout > 0 and time.monotonic() - self.t0 > self.timeout

    def wait_graph(self, specs) -> bool:
        """Until every node of ``specs`` is on the graph and each plant's state has its readers
        (the controllers of its graph, and the recorder)."""
        specs = [m for s in specs for m in (s.members or (s,))]  # a group process: its nodes
        names = [s.key for s in specs]
        recorders = sum(1 for s in specs if s.role == 'recorder')
        readers = {}  # state topic -> readers it needs
        for s in specs:
            if s.role == 'plant':
                readers.setdefault(f'{self.plan.namespace_of(s)}/plant/state', recorders)
        for s in specs:
            if s.role == 'controller':
                readers[f'{self.plan.namespace_of(s)}/plant/state'] += 1
        where = {s.key: (self.plan.namespace_of(s), s.name) for s in specs}
        import rclpy
        from rclpy.signals import SignalHandlerOptions
        ctx = rclpy.Context()
        rclpy.init(context=ctx, domain_id=int(self.env.get('ROS_DOMAIN_ID', 0)),
                   signal_handler_options=SignalHandlerOptions.NO)
        node = rclpy.create_node('_improper_mixer_run', namespace=self.namespace, context=ctx,
                                 start_parameter_services=False, enable_rosout=False)
        try:
            t_start = time.monotonic()
            while True:
                if not self._check_alive(self.procs):
                    return False
                seen = {(ns, n) for n, ns in node.get_node_names_and_namespaces()}
                missing = [n for n in names if where[n] not in seen]
                short = [t for t, k in readers.items() if node.count_subscribers(t) < k]
                if not missing and not short:
                    time.sleep(0.5)  # the reverse matches (plant -> readers) settle too
                    return True
                if time.monotonic() - t_start > GRAPH_TIMEOUT or self._deadline_passed():
                    self.failures.append((missing[0] if missing else 'plant',
                                          f'not on the graph after {time.monotonic() - t_start:.0f} s '
                                          f'(missing: {missing or ["readers of " + t for t in short]})'))
                    return False
                time.sleep(0.1)
        finally:
            node.destroy_node()
            rclpy.shutdown(context=ctx)

    def stop(self, names):
        """SIGINT every process group, then SIGTERM, then SIGKILL (by PID; never by name).

        How long each node took to exit after SIGINT is kept in :attr:`stop_seconds` (result.json
        ``settings.stop_seconds``): a node that comes near :data:`STOP_GRACE` shows there first.
        """
        live = [n for n in names if n in self.procs and self.procs[n].poll() is None]
        t_signal = time.monotonic()
        for n in live:
            self._signal(n, signal.SIGINT)
        self._wait(live, STOP_GRACE, t_signal)
        still = [n for n in live if self.procs[n].poll() is None]
        for n in still:
            self.failures.append((n, f'did not stop within {STOP_GRACE:.0f} s of SIGINT'))
            self._signal(n, signal.SIGTERM)
        self._wait(still, TERM_GRACE, t_signal)
        for n in still:
            if self.procs[n].poll() is None:
                self._signal(n, signal.SIGKILL)
                self.procs[n].wait()
                self.stop_seconds[n] = time.monotonic() - t_signal

    def _signal(self, name, sig):
        try:
            os.killpg(self.procs[name].pid, sig)
        except ProcessLookupError:
            pass

    def _wait(self, names, grace, t_signal):
        """Until every one of ``names`` has exited or ``grace`` s passed (woken by each exit: pidfds)."""
        fds = {}
        for n in names:
            try:
                fds[os.pidfd_open(self.procs[n].pid)] = n
            except OSError:  # already gone (and reaped)
                self.procs[n].poll()
        try:
            pending = set(fds)
            deadline = time.monotonic() + grace
            while pending:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                ready, _, _ = select.select(list(pending), [], [], left)
                for fd in ready:
                    self.procs[fds[fd]].wait()
                    self.stop_seconds[fds[fd]] = round(time.monotonic() - t_signal, 3)
                pending -= set(ready)
        finally:
            for fd in fds:
                os.close(fd)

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
        names = [s.key for s in self.plan]
        main = self.plan.main   # the mixer, or a fleet's learner
        fleet = self.plan.fleet
        try:
            first = [s for s in self.plan if s.role != 'mixer']
            for s in first:
                self.start(s)
            where = self.namespace if not fleet else f'{self.namespace} and {self.namespace}/group_0..{self.plan_groups() - 1}'
            self.say(f'started {", ".join(s.key for s in first)} in {where} '
                     f'(ROS_DOMAIN_ID={self.env.get("ROS_DOMAIN_ID", "0")}); logs in {self.logs}')
            if not self.wait_graph(first):
                return None
            mixers = [s for s in self.plan if s.role == 'mixer']
            for mixer in mixers:
                self.start(mixer)
            self.say(f'graph is up after {time.monotonic() - self.t0:.1f} s; started '
                     + (f'{len(mixers)} group mixers' if fleet and mixers else
                        'learning (each group is one process)' if fleet else 'the mixer')
                     + f' ({self.plan.node(main).params.get("iterations")} updates)')
            pos = 0
            # A controller that dies does not stop the run: the mixer masks it and learns with the
            # others (it is still reported, and makes the exit code non-zero, at the end). The plant
            # and the recorder are essential; in a fleet only the learner and the recorder are (a
            # group that dies loses its plan to the others).
            controllers = [s.key for s in self.plan if s.role == 'controller']
            if fleet:
                essential = [s.key for s in self.plan if s.role in ('learner', 'recorder')]
            else:
                essential = [n for n in names if n != 'mixer' and n not in controllers]
            reported = set()
            while True:
                mixer_rc = self.procs[main].poll()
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
                # the mixer (or learner) first: it writes what it has learned; a fleet's mixers
                # next; then the rest one at a time (controllers, plant, recorder last: it records
                # until the end); see :data:`SEQUENTIAL_STOP` for why not all at once
                self.stop([main])
                group_mixers = [s.key for s in self.plan if s.role in ('mixer', 'group') and s.key != main]
                finishing = [n for n in group_mixers if self.procs[n].poll() is None]
                if finishing and self.procs[main].returncode == 0:
                    # a learner that finished has told its groups: they are on their way out
                    self._wait(finishing, STOP_GRACE, time.monotonic())
                if group_mixers:
                    self.stop(group_mixers)
                rest = [n for n in reversed(names) if n != main and n not in group_mixers]
                if SEQUENTIAL_STOP:
                    for n in rest:
                        self.stop([n])
                else:
                    self.stop(rest)
            finally:
                for s, h in old.items():
                    signal.signal(s, h)
                self.close_logs()
        if main in self.procs:
            mixer_rc = self.procs[main].returncode
        for n, p in self.procs.items():
            if p.returncode not in (0, None) and not any(f[0] == n for f in self.failures):
                self.failures.append((n, f'exited with code {p.returncode}'))
            if p.returncode == 2 and not any(c[0] == n for c in self.config_errors):
                self.config_errors.append((n, node_error_line(self.logs / f'{n}.log')))
        return mixer_rc

    def _echo_progress(self, pos: int) -> int:
        """Print the mixer's (a fleet's learner's) per-update log lines as they come."""
        path = self.logs / f'{self.plan.main}.log'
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
                self.say(f'{self.plan.main}: ' + line.split(']: ', 1)[-1])
        return pos + len(chunk[:keep].encode())


# -- the single-process layout -------------------------------------------------------------------
def build_node(sc, spec: PlannedNode, **kwargs):
    """The node object of ``spec`` (its role's class, as its executable builds it) for a graph in
    one process; ``kwargs`` go to the node (namespace, parameter_overrides...)."""
    if spec.role == 'plant':  # the registry names the node class the executable runs
        return plants.import_object(sc.plant_spec.node_class)('plant', default_plant=spec.kind, **kwargs)
    if spec.role == 'controller':
        return plants.import_object(sc.controller_kind(spec.name).node_class)(spec.name, kind=spec.kind, **kwargs)
    if spec.role == 'recorder':
        from .bag import recorder as recorder_mod
        return getattr(recorder_mod, 'Recorder')(**kwargs)
    from .mixer_node import MixerNode
    return MixerNode(**kwargs)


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
            try:
                node = build_node(sc, spec, namespace=namespace, parameter_overrides=overrides(spec))
            except (ImportError, AttributeError) as exc:  # the recorder only
                print(f'[improper-mixer-run] no in-process recorder ({exc}); not recording', flush=True)
                continue
            nodes.append(node)
            if isinstance(node, MixerNode):
                mixer = node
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
class _Parser(argparse.ArgumentParser):
    """argparse that reports a bad command line in one line (no usage block), exit code 2."""

    def error(self, message):
        self.exit(2, f'{self.prog}: error: {message} (see --help)\n')


def positive_int(text) -> int:
    """An integer in 1..2**31-1 (what the nodes' int parameters and the buffers can take)."""
    try:
        value = int(text)
    except (TypeError, ValueError):
        raise argparse.ArgumentTypeError(f'not an integer: {text!r}') from None
    if not 1 <= value <= INT32_MAX:
        raise argparse.ArgumentTypeError(f'must be in 1..{INT32_MAX}, got {value}')
    return value


def seed_int(text) -> int:
    """A seed: an integer in 0..2**31-1 (numpy's SeedSequence takes no negative seed)."""
    try:
        value = int(text)
    except (TypeError, ValueError):
        raise argparse.ArgumentTypeError(f'not an integer: {text!r}') from None
    if not 0 <= value <= INT32_MAX:
        raise argparse.ArgumentTypeError(f'must be in 0..{INT32_MAX}, got {value}')
    return value


def positive_float(text) -> float:
    """A finite number > 0 (a learning rate: inf or nan would only diverge)."""
    try:
        value = float(text)
    except (TypeError, ValueError):
        raise argparse.ArgumentTypeError(f'not a number: {text!r}') from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f'must be a finite number > 0, got {text}')
    return value


def nonnegative_float(text) -> float:
    try:
        value = float(text)
    except (TypeError, ValueError):
        raise argparse.ArgumentTypeError(f'not a number: {text!r}') from None
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f'must be a finite number >= 0, got {text}')
    return value


def domain_int(text) -> int:
    try:
        value = int(text)
    except (TypeError, ValueError):
        raise argparse.ArgumentTypeError(f'not an integer: {text!r}') from None
    if not 0 <= value <= 232:
        raise argparse.ArgumentTypeError(f'must be in 0..232, got {value}')
    return value


def _parser():
    ap = _Parser(prog='improper-mixer-run', description=__doc__.split('\n\n')[0],
                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('scenario', help=f'one of {", ".join(scenarios.SCENARIOS)} (or a scenario .yaml)')
    ap.add_argument('--iterations', type=positive_int, default=DEFAULT_ITERATIONS,
                    help=f'gradient updates before the mixer stops (default {DEFAULT_ITERATIONS})')
    ap.add_argument('--seed', type=seed_int, help="the run's seed (all nodes; default: the scenario's)")
    ap.add_argument('--out', help='output directory (default results/<scenario>)')
    bag = ap.add_mutually_exclusive_group()
    bag.add_argument('--bag', help='bag directory (default bags/<scenario>-<UTC time>/)')
    bag.add_argument('--no-bag', action='store_true', help='do not record')
    ap.add_argument('--estimator', choices=ROLLOUT_ESTIMATORS)
    ap.add_argument('--learning-rate', type=positive_float)
    ap.add_argument('--episodes', type=positive_int, help='episodes per update (score estimator)')
    ap.add_argument('--runs', type=positive_int, help='GradEst runs per update (paper estimator)')
    ap.add_argument('--rollouts', type=positive_int, help='GradEst rollouts per run (paper estimator)')
    ap.add_argument('--episode-length', type=positive_int, help='ticks per episode (plant and mixer)')
    ap.add_argument('--set', action='append', default=[], metavar='NODE.PARAM=VALUE',
                    help='override a node parameter (YAML value; NODE may be "all"); repeatable')
    ap.add_argument('--layout', choices=('processes', 'single'), default='processes')
    ap.add_argument('--plants', type=positive_int,
                    help='N plant groups (plant, controllers, mixer; each in /<ns>/group_<i>) learning one mixture '
                         'through one learner node (/<ns>/learner); default: one plant and its mixer')
    ap.add_argument('--domain-id', type=domain_int,
                    help='share this ROS_DOMAIN_ID (default: a free domain of the run\'s own, printed)')
    ap.add_argument('--timeout', type=nonnegative_float, default=0.0, help='fail after this many seconds (0: none)')
    ap.add_argument('--quiet', action='store_true', help='print only the final probabilities')
    ap.add_argument('--dry-run', action='store_true',
                    help='check the scenario, the flags, the paths and the memory, print the plan, start nothing')
    ap.add_argument('--no-evaluate', dest='evaluate', action='store_false',
                    help="skip the offline evaluation of the learned mixture (falls table, delays, values)")
    return ap


def prepare(args):
    """Everything that can go wrong before a node starts, checked: the scenario, the plan, the
    paths, the environment and the memory. Returns ``(scenario, plan, out, bag_dir, checkpoint)``;
    raises :class:`UsageError` / ValueError with one line."""
    sc = scenarios.load_scenario(args.scenario)
    if args.domain_id is None:
        env_domain_id(os.environ)
    out = pathlib.Path(args.out or pathlib.Path('results') / sc.name).resolve()
    check_writable_dir(out, '--out')
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime('%Y%m%dT%H%M%SZ')
    bag_dir = None if args.no_bag else str(
        pathlib.Path(args.bag or pathlib.Path('bags') / f'{sc.name}-{stamp}').resolve())
    if bag_dir:
        check_new_dir(pathlib.Path(bag_dir), '--bag')
        if pathlib.Path(bag_dir) == out or out.is_relative_to(pathlib.Path(bag_dir)):
            raise UsageError(f'--bag {bag_dir} must not hold --out {out}')
    plan = build_plan(sc, args, str(out / 'mixer_result.json'), bag_dir)
    mixer = plan.node(plan.main)  # the node that learns: the mixer, or a fleet's learner
    checkpoint = {**sc.mixer, **mixer.params}.get('checkpoint_path') or ''
    if not checkpoint:  # a killed mixer's learning is kept: result.json is written from it
        checkpoint = str(out / 'checkpoint.json')
        mixer.params['checkpoint_path'] = checkpoint
    check_mixer_parameters({**sc.mixer, **mixer.params})
    check_file_target(checkpoint, 'checkpoint_path')
    result_path = mixer.params.get('result_path')
    if result_path:
        check_file_target(result_path, 'result_path')
    try:
        need = run_memory_estimate(sc, plan)
    except (OverflowError, ValueError, TypeError):  # sizes beyond any float: beyond any machine
        need = math.inf
    check_memory(need, 'one update of this run',
                 'use a shorter --episode-length or fewer episodes per update')
    return sc, plan, out, bag_dir, pathlib.Path(checkpoint)


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    try:
        sc, plan, out, bag_dir, checkpoint = prepare(args)
    except ValueError as exc:
        print(f'improper-mixer-run: error: {exc}', file=sys.stderr)
        return 2
    if args.dry_run:
        for node in plan:
            print(f'{node.key}: {node.executable} {json.dumps(node.params, default=str)}')
        print(f'improper-mixer-run: dry run of {sc.name}: every check passed; nothing started', flush=True)
        return 0
    mixer_result_path = out / 'mixer_result.json'
    if bag_dir and (args.layout == 'processes' or args.plants):
        import importlib.util
        if importlib.util.find_spec('improper_mixer.bag.recorder') is None:
            print('[improper-mixer-run] warning: the recorder (improper_mixer.bag.recorder) is not installed; '
                  'running without a bag', flush=True)
            plan.nodes = [s for s in plan if s.role != 'recorder']
            bag_dir = None
    resume = bool({**sc.mixer, **plan.node(plan.main).params}.get('resume'))
    for stale in (mixer_result_path, out / 'checkpoint.json'):  # this run's own files of an earlier run
        if stale.exists() and not (resume and stale == checkpoint):
            stale.unlink()
    env = dict(os.environ)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    domain_lock = None
    try:
        if args.domain_id is not None:
            env['ROS_DOMAIN_ID'] = str(args.domain_id)
            note = f'sharing ROS_DOMAIN_ID={args.domain_id} as --domain-id asks: any other graph in it cross-talks'
        else:
            domain, domain_lock = pick_free_domain()
            env['ROS_DOMAIN_ID'] = str(domain)
            note = (f'isolated: ROS_DOMAIN_ID={domain}, a free domain of its own (ROS_DOMAIN_ID={domain} '
                    'ros2 topic list to look in; --domain-id N to share one)')
    except ValueError as exc:
        print(f'improper-mixer-run: error: {exc}', file=sys.stderr)
        return 2
    if not args.quiet:
        print(f'[improper-mixer-run] {note}', flush=True)
    try:
        return _run(args, sc, plan, out, bag_dir, checkpoint, env)
    finally:
        if domain_lock is not None:
            domain_lock.close()


def _run(args, sc, plan, out, bag_dir, checkpoint, env) -> int:
    mixer_result_path = out / 'mixer_result.json'
    namespace = namespace_of(sc.name)
    settings = {'layout': args.layout, 'namespace': namespace, 'bag': bag_dir,
                'domain_id': env.get('ROS_DOMAIN_ID'), 'domain_shared': args.domain_id is not None,
                'nodes': {n.key: n.params for s in plan for n in (s.members or (s,))}, 'scenario_file': str(sc.path),
                'plants': args.plants or 1,
                'checkpoint': str(checkpoint)}
    t0 = time.monotonic()
    config_errors = []
    # a checkpoint of an earlier run (a user's checkpoint_path) is not this run's learning
    checkpoint_before = checkpoint.stat().st_mtime_ns if checkpoint.exists() else None
    if args.layout == 'single' and not args.plants:
        rc, mixer_result, failures = run_single(sc, plan, namespace, out, env, args.timeout, args.quiet)
        logs = None
    else:
        watchdog = Watchdog(env)
        try:
            graph = ProcessGraph(sc, plan, namespace, out, env, args.timeout, args.quiet, watchdog=watchdog)
            mixer_rc = graph.run()
        finally:
            watchdog.close()
        failures = graph.failures
        config_errors = graph.config_errors
        logs = graph.logs
        mixer_result = None
        if mixer_result_path.exists():
            try:
                mixer_result = json.loads(mixer_result_path.read_text())
            except (OSError, ValueError) as exc:
                failures.append(('mixer', f'unreadable result {mixer_result_path}: {exc}'))
        elif mixer_rc is not None:
            fresh = checkpoint.exists() and checkpoint.stat().st_mtime_ns != checkpoint_before
            mixer_result = result_from_checkpoint(sc, plan, checkpoint) if fresh else None
            if mixer_result is not None:
                failures.append(('mixer', f'wrote no result at {mixer_result_path}; result.json holds what it had '
                                          f'learned at its last checkpoint {checkpoint} '
                                          f'({mixer_result["iterations"]} updates)'))
            else:
                failures.append(('mixer', f'wrote no result at {mixer_result_path}' +
                                 (f' (its last checkpoint: {checkpoint})' if checkpoint.exists() else
                                  ' and no checkpoint')))
        rc = 130 if graph.interrupted else (1 if failures or mixer_rc not in (0,) else 0)
        if config_errors and not graph.interrupted:
            rc = 2
        settings['exit_codes'] = {n: p.returncode for n, p in graph.procs.items()}
        settings['stop_seconds'] = graph.stop_seconds
    settings['wall_time_s'] = time.monotonic() - t0
    if mixer_result is not None:
        result = summarize(sc, mixer_result, settings)
        result['complete'] = rc == 0
        if args.evaluate and result['final_probabilities']:
            # the experiment's own figures for the learned mixture (falls table, delays, values),
            # computed offline with the run's episode length and discount
            try:
                from .experiments import SPECS, evaluate_mixture
                mixer_params = {**sc.mixer, **plan.node(plan.main).params}
                result['figures'] = evaluate_mixture(
                    sc.name if sc.name in SPECS else str(sc.path), result['final_probabilities'],
                    int(result['seed'] or 0),
                    episode_length=int(mixer_params['episode_length']), gamma=float(mixer_params['gamma']))
            except Exception as exc:  # noqa: BLE001 - the run itself succeeded; say why there are no figures
                result['figures'] = {'error': f'{type(exc).__name__}: {exc}'}
        try:
            text = strict_json(result)
        except ValueError as exc:  # a diverged learner: never NaN in a file, and never exit 0
            failures.append(('mixer', f'the result is not finite: {exc}'))
            rc = rc if rc not in (0, 130) else 1
            result = finite_or_none(result)
            result['complete'] = False
            result['error'] = f'non-finite values (written as null): {exc}'
            text = json.dumps(result, indent=1, allow_nan=False) + '\n'
        try:
            (out / 'result.json').write_text(text)
        except OSError as exc:
            failures.append(('run', f'cannot write {out / "result.json"}: {exc.strerror}'))
            rc = rc or 1
        names = result['controllers']
        probs = ', '.join(f'{n}={p:.4f}' if p is not None else f'{n}=nan'
                          for n, p in zip(names, result['final_probabilities']))
        print(f'final probabilities after {result["iterations"]} updates ({result["ticks"]} ticks, '
              f'{settings["wall_time_s"]:.1f} s): {probs}', flush=True)
        c_bar = f'{result["c_bar"]:.4f}' if isinstance(result.get('c_bar'), float) else str(result.get('c_bar'))
        print(f'c_bar = {c_bar} on {result["support"]}; result in {out / "result.json"}'
              + (f'; bag in {bag_dir}' if bag_dir else ''), flush=True)
    if rc == 2:  # a node refused its parameters: its one line, once
        for node, line in config_errors:
            print(f'improper-mixer-run: error: node {node!r} refused its parameters: {line} '
                  f'(log: {logs / (node + ".log")})', file=sys.stderr)
        return rc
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
