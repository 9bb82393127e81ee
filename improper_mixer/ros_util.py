"""Small rclpy helpers shared by the project's nodes (the only place executors are chosen)."""
from __future__ import annotations

import faulthandler
import os
import signal
import sys
import threading
import time

import rclpy
import yaml
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from .files import load_yaml_strict

__all__ = ['check_params_files', 'with_cli_overrides', 'params_files', 'cli_parameter_overrides', 'node_specific_keys',
           'check_known_parameters', 'node_name_from_args', 'shared_section_keys', 'check_node_parameters',
           'section_node_names', 'make_executor', 'spin', 'spin_nodes', 'stamp_ns', 'set_stamp', 'fail', 'STREAM_QOS', 'LATCHED_QOS',
           'CLOCK_QOS', 'DEFAULT_EXECUTOR']

# Lockstep traffic: reliable, and a publisher history deep enough to resend what a starved
# subscriber (the recorder on a loaded 2-core machine) missed: at 1000+ ticks/s a depth of 100
# covers only 0.1 s and whole blocks of ticks were lost from bags; 5000 covers seconds.
STREAM_QOS = QoSProfile(depth=5000, reliability=ReliabilityPolicy.RELIABLE,
                        history=HistoryPolicy.KEEP_LAST, durability=DurabilityPolicy.VOLATILE)
# The fleet's plans and results: like STREAM_QOS, but the writer keeps its last HISTORY_DEPTH
# messages for transient-local readers (the recorder). A volatile reader drops what a writer sent
# before the reader itself had matched that writer, and the writer's matched count, which the
# groups wait on, says only that the writer has matched the reader: a recorder that matched one
# group's results writer late had lost all of that group's results of a short run. The protocol's
# own readers (learner, groups) stay volatile: live messages only.
HISTORY_DEPTH = 1000
HISTORY_QOS = QoSProfile(depth=HISTORY_DEPTH, reliability=ReliabilityPolicy.RELIABLE,
                         history=HistoryPolicy.KEEP_LAST, durability=DurabilityPolicy.TRANSIENT_LOCAL)
# Latched: late joiners (ros2 topic echo, the recorder) get the last value.
LATCHED_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         history=HistoryPolicy.KEEP_LAST, durability=DurabilityPolicy.TRANSIENT_LOCAL)
# rclpy's TimeSource subscribes best-effort depth 1; a reliable publisher serves it too.
CLOCK_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE)

DEFAULT_EXECUTOR = 'events'


def make_executor(kind: str | None = None, context=None):
    """The executor for our nodes: ``events`` (rclpy.experimental.EventsExecutor) or ``single``.

    Chosen by measurement (bench/ros_loop.py): the EventsExecutor is several times faster here.
    The environment variable IMPROPER_MIXER_EXECUTOR overrides the default.
    """
    kind = kind or os.environ.get('IMPROPER_MIXER_EXECUTOR', DEFAULT_EXECUTOR)
    if kind == 'events':
        from rclpy.experimental import EventsExecutor
        return EventsExecutor(context=context)
    if kind == 'single':
        return SingleThreadedExecutor(context=context)
    raise ValueError(f"executor must be 'events' or 'single', got {kind!r}")


_stop_requested = False


# A node that has not exited this long after SIGINT/SIGTERM prints every thread's stack to stderr
# (its log): improper-mixer-run gives a node 10 s, and a stop that hangs is otherwise silent.
STOP_HANG_DUMP_S = 8.0


def subscribe_with_info(node, msg_type, topic: str, callback, qos, raw: bool = False):
    """A subscription whose ``callback(message, info)`` gets the rmw message info (a dict:
    ``publication_sequence_number``, ``source_timestamp``, ...) under every executor.

    rclpy takes any callback that accepts one argument for "message only", and rclpy 7.1.6's
    EventsExecutor calls a with-info callback with the (message, info) tuple as a single
    argument where the other executors pass two. So the callback type is set here and both call
    forms are accepted.
    """
    from rclpy.subscription import Subscription

    def message_and_info(*args):
        message, info = args if len(args) == 2 else args[0]
        callback(message, info)
    sub = node.create_subscription(msg_type, topic, message_and_info, qos, raw=raw)
    sub._callback_type = Subscription.CallbackType.WithMessageInfo
    return sub


# How long a stopping node waits for its reliable subscribers to acknowledge what it published:
# the transient-local publishers first (what late joiners and recorders rely on: the fleet's plans
# and results, theta, admissible commands; few samples, acknowledged long ago unless a reader's
# side of the match is late), then the streams.
FLUSH_HISTORY_S = 2.0
FLUSH_S = 1.0


def flush_publishers(nodes, timeout: float = FLUSH_S, history_timeout: float = FLUSH_HISTORY_S) -> bool:
    """Wait until every reliable publisher of ``nodes`` has been acknowledged by its matched
    subscribers: at most ``history_timeout`` s for the transient-local ones, then ``timeout`` s
    for the others. True when all were; otherwise one line on stderr names the topics left.

    A process that exits right after its last publish loses what a slow reader (a recorder, a
    probe, ``ros2 bag record``) had not yet received: the samples die with the writer. Seen as
    the tail of a run missing from an observer, and a bag without the learner's final theta.
    """
    from rclpy.duration import Duration
    nodes = list(nodes)
    pubs = [pub for node in nodes for pub in list(node.publishers)]
    try:
        pubs = [p for p in pubs if p.qos_profile.reliability == ReliabilityPolicy.RELIABLE]
    except Exception:  # noqa: BLE001 - a context already shut down: nothing left to flush
        return False
    latched, streams = [], []
    for p in pubs:
        (latched if p.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL else streams).append(p)
    left_unacked = []
    for group, budget in ((latched, history_timeout), (streams, timeout)):
        deadline = time.monotonic() + budget
        for pub in group:
            left = deadline - time.monotonic()
            try:
                if pub.get_subscription_count() and (
                        left <= 0 or not pub.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9)))):
                    left_unacked.append(pub.topic_name)
            except Exception:  # noqa: BLE001 - a context already shut down: nothing left to flush
                return False
    if left_unacked:
        print(f'[{nodes[0].get_name() if nodes else "node"}] stopping: not every subscriber acknowledged '
              f'{", ".join(left_unacked)} (a reader that matched late or is gone); it may miss the last '
              'messages', file=sys.stderr, flush=True)
    return not left_unacked


def _request_stop(signum, frame):  # noqa: ARG001 - signal handler signature
    global _stop_requested
    if not _stop_requested:
        faulthandler.dump_traceback_later(STOP_HANG_DUMP_S, exit=False, file=sys.stderr)
    _stop_requested = True


def spin_nodes(nodes, executor=None, until=None) -> None:
    """Spin ``nodes`` on one executor until SIGINT/SIGTERM or shutdown, or until ``until`` (a
    callable returning True, or a Future that is done).

    While spinning, SIGINT and SIGTERM only set a flag that the loop checks between slices. rclpy's
    own handler raises KeyboardInterrupt wherever the main thread is, and inside a callback called
    from the EventsExecutor's C++ loop that surfaces as a pybind11 RuntimeError ("Unable to convert
    call argument"), which made a cleanly stopped node exit non-zero.
    """
    global _stop_requested
    if not hasattr(executor, 'spin_once'):
        executor = make_executor(executor)
    for n in nodes:
        executor.add_node(n)
    if until is not None and hasattr(until, 'done'):
        until = until.done
    previous = {}
    if threading.current_thread() is threading.main_thread():
        _stop_requested = False
        faulthandler.cancel_dump_traceback_later()  # a new spin: nothing armed by an earlier stop
        previous = {sig: signal.signal(sig, _request_stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    # A spin_once loop, never executor.spin(): rclpy 7.1.6's EventsExecutor.spin() busy-waits
    # (a core at 30-100 % while idle) and ignores the context's shutdown; spin_once(timeout) blocks
    # properly and returns on shutdown.
    context = executor.context if hasattr(executor, 'context') else None
    ok = (lambda: context.ok()) if context is not None else rclpy.ok
    try:
        while ok() and not _stop_requested and (until is None or not until()):
            try:
                executor.spin_once(timeout_sec=0.1)
            except Exception:  # noqa: BLE001
                # a callback queued when the context was shut down fails on its first rcl call
                if ok() and not _stop_requested:
                    raise
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        for n in nodes:
            executor.remove_node(n)
        shutdown = getattr(executor, 'shutdown', None)
        if shutdown is not None:
            shutdown()


def spin(nodes, executor: str | None = None, until=None) -> None:
    """Alias of :func:`spin_nodes` taking the executor by name."""
    spin_nodes(nodes, executor, until)


def stamp_ns(stamp) -> int:
    """builtin_interfaces/Time as integer nanoseconds (exact, unlike float seconds)."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def set_stamp(stamp, ns: int) -> None:
    stamp.sec, stamp.nanosec = divmod(int(ns), 1_000_000_000)


# How long a process that failed to configure may take to let go of DDS before it is ended anyway,
# printing every thread's stack: Fast DDS teardown in the interpreter's exit, in whatever order the
# garbage arrives, is known to deadlock now and then (eProsima/Fast-DDS#235, #6193), and a process
# that cannot run must still exit.
FAIL_EXIT_DEADLINE_S = 15.0


def init_or_fail(name: str, argv) -> None:
    """``rclpy.init`` for a node process: a bad parameters file or bad ``--ros-args`` is one line
    ``[<name>] error: ...`` and exit code 2 (:func:`fail`)."""
    try:
        check_params_files(argv)
        rclpy.init(args=argv)
    except ValueError as exc:
        fail(name, str(exc))
    except Exception as exc:  # noqa: BLE001 - rcl's argument errors (RCLError)
        fail(name, f'cannot start with these arguments: {str(exc).splitlines()[0]}')


def release_nodes(nodes) -> None:
    """A node process's last step: flush the reliable publishers (:func:`flush_publishers`),
    destroy the nodes, last built first, and shut rclpy down."""
    flush_publishers(nodes)
    for node in reversed(list(nodes)):
        node.destroy_node()
    rclpy.try_shutdown()


def fail(node_name: str, message: str, code: int = 2):
    """Print a configuration error the way a user sees it, and exit with ``code``.

    Such a process has nothing to keep, so it releases ROS in a fixed order (its nodes were
    destroyed by their constructors, then the context and with it the participant) before the
    interpreter exits, and a watchdog bounds that release.
    """
    print(f'[{node_name}] error: {message}', file=sys.stderr, flush=True)
    faulthandler.dump_traceback_later(FAIL_EXIT_DEADLINE_S, exit=True, file=sys.stderr)
    context = rclpy.get_default_context()
    context.try_shutdown()
    context.destroy()
    sys.exit(code)


def _ros_args_items(argv):
    """(flag, value) pairs of every ``--ros-args ... [--]`` section of ``argv``."""
    argv = list(argv or [])
    out, inside, i = [], False, 0
    while i < len(argv):
        a = argv[i]
        if a == '--ros-args':
            inside = True
        elif a == '--':
            inside = False
        elif inside and i + 1 < len(argv) and a in ('-p', '--param', '--params-file', '-r', '--remap'):
            out.append((a, argv[i + 1]))
            i += 1
        i += 1
    return out


def params_files(argv) -> list:
    """The ``--params-file`` paths of ``argv``'s --ros-args sections, in order."""
    return [v for f, v in _ros_args_items(argv) if f == '--params-file']


def check_params_files(argv) -> None:
    """Every ``--params-file`` is readable YAML without a repeated key (rcl would only say
    "Couldn't parse params file", and keeps the last of two equal keys silently)."""
    for path in params_files(argv):
        try:
            with open(path) as f:
                load_yaml_strict(f.read())
        except OSError as exc:
            raise ValueError(f'cannot read the parameters file {path}: {exc.strerror}') from None
        except yaml.YAMLError as exc:
            mark = getattr(exc, 'problem_mark', None)
            where = f' at line {mark.line + 1}, column {mark.column + 1}' if mark is not None else ''
            raise ValueError(f'the parameters file {path} is not valid YAML: '
                             f"{getattr(exc, 'problem', None) or exc}{where}") from None


def _yaml_value(text: str):
    try:
        value = yaml.safe_load(text) if text != '' else ''
    except yaml.YAMLError:
        return text
    if isinstance(value, list) and any(isinstance(v, float) for v in value):
        value = [float(v) if isinstance(v, int) and not isinstance(v, bool) else v for v in value]
    return value


def cli_parameter_overrides(argv, node_name: str | None = None) -> list:
    """The ``-p name:=value`` (``--param``) of ``argv``'s --ros-args, as rclpy Parameters.

    Passed as a node's ``parameter_overrides`` they beat every parameters file: rcl files ``-p``
    under ``/**``, which a file's ``/**/<node>`` section beats, so without this a user's ``-p``
    after ``--params-file`` would be silently lost. ``node:name:=value`` applies to that node only.
    """
    from rclpy.parameter import Parameter
    out = []
    for flag, item in _ros_args_items(argv):
        if flag not in ('-p', '--param') or ':=' not in item:
            continue
        name, text = item.split(':=', 1)
        if ':' in name:
            node, name = name.split(':', 1)
            if node_name is not None and node != node_name:
                continue
        out.append(Parameter(name, value=_yaml_value(text)))
    return out


def with_cli_overrides(kwargs: dict, argv, node_name: str) -> dict:
    """A node's constructor ``kwargs`` with ``argv``'s ``-p`` values (for ``node_name`` after the
    remaps) appended to its ``parameter_overrides``, where they beat every parameters file."""
    cli = cli_parameter_overrides(argv, node_name_from_args(argv, node_name))
    if not cli:
        return kwargs
    return {**kwargs, 'parameter_overrides': list(kwargs.get('parameter_overrides') or []) + cli}


def _flatten(d: dict, prefix: str = '') -> dict:
    out = {}
    for k, v in d.items():
        key = f'{prefix}{k}'
        if isinstance(v, dict):
            out.update(_flatten(v, key + '.'))
        else:
            out[key] = v
    return out


def node_specific_keys(argv, node_name: str) -> dict:
    """{parameter: where} of every key set for ``node_name`` by name: the sections of the
    parameters files whose last path element is the node's name, and the ``-p`` overrides.
    (Keys of wildcard sections such as ``/**`` are shared by every node and not listed.)"""
    keys = {}
    for path, section, params in _sections(argv):
        if section.rstrip('/').split('/')[-1] == node_name:
            for k in params:
                keys.setdefault(k, f'{path} [{section}]')
    for p in cli_parameter_overrides(argv, node_name):
        keys.setdefault(p.name, f'-p {p.name}')
    return keys


def check_known_parameters(node, argv, allow_shared: bool = False) -> None:
    """ValueError naming the first parameter set for ``node`` that it does not declare, with the
    closest declared name (a typo such as ``learnng_rate`` would otherwise be ignored).

    ``allow_shared``: a key that the files' wildcard sections also set (:func:`shared_section_keys`)
    is not an error for a node that does not declare it: the graph plan writes the run's shared
    values (``--seed``, ``--episode-length``) into every node's own section, and a controller,
    which has no seed, must take that.
    """
    import difflib
    declared = list(node.get_parameters_by_prefix('').keys()) + ['use_sim_time']
    shared = shared_section_keys(argv) if allow_shared else set()
    for key, where in node_specific_keys(argv, node.get_name()).items():
        if key in declared or key.startswith('qos_overrides.') or key in shared:
            continue
        close = difflib.get_close_matches(key, declared, n=1)
        hint = f'; did you mean {close[0]!r}?' if close else ''
        raise ValueError(f'unknown parameter {key!r} for node {node.get_name()} (from {where}){hint}')


# -- added for the simulator and controller nodes (sim_nodes) -------------------------------------
def node_name_from_args(argv, default: str) -> str:
    """The node name after ``argv``'s remaps (``-r __node:=sim``, ``-r __name:=sim``, or
    ``<default>:__node:=sim``), else ``default``: the name rcl gives the node, known before it exists."""
    name = default
    for flag, item in _ros_args_items(argv):
        if flag not in ('-r', '--remap') or ':=' not in item:
            continue
        key, value = item.rsplit(':=', 1)
        target, _, key = key.rpartition(':')
        if key in ('__node', '__name') and target in ('', default):
            name = value
    return name


def _sections(argv):
    """(path, section name, flattened ros__parameters) of every section of argv's parameters files."""
    for path in params_files(argv):
        try:
            with open(path) as f:
                doc = load_yaml_strict(f.read()) or {}
        except (OSError, yaml.YAMLError):
            continue  # check_params_files reports it
        for section, body in (doc.items() if isinstance(doc, dict) else ()):
            if isinstance(body, dict):
                yield path, str(section), _flatten(body.get('ros__parameters') or {})


def shared_section_keys(argv) -> set:
    """Keys of the wildcard sections (last path element ``**`` or ``*``: ``/**``, ``/ns/*``) of
    argv's parameters files: the keys a scenario shares with every node (seed, episode_length,
    plant_module)."""
    return {k for _, section, keys in _sections(argv)
            if section.rstrip('/').split('/')[-1] in ('**', '*') for k in keys}


def section_node_names(argv) -> set:
    """The node names (last path element) of the non-wildcard sections of argv's parameters files."""
    return {section.rstrip('/').split('/')[-1] for _, section, _ in _sections(argv)} - {'**', '*'}


def check_node_parameters(node, argv) -> None:
    """:func:`check_known_parameters` for the simulator and controller nodes (shared keys allowed)."""
    check_known_parameters(node, argv, allow_shared=True)


# -- shared by the mixer and learner nodes ----------------------------------------------------------
class ThrottledLog:
    """``log(level, text, throttle_s=0.0, key=None)`` on a node's logger: level info | warn | error,
    at most once per ``throttle_s`` per ``key`` (default: the text)."""

    def __init__(self, logger):
        self.logger = logger
        self._last = {}

    def __call__(self, level: str, text: str, throttle_s: float = 0.0, key: str | None = None) -> None:
        if throttle_s:
            key = key or text
            now = time.monotonic()
            if now - self._last.get(key, -1e18) < throttle_s:
                return
            self._last[key] = now
        # one call site per severity: rclpy refuses a call site whose severity changes
        if level == 'info':
            self.logger.info(text)
        elif level == 'warn':
            self.logger.warning(text)
        else:
            self.logger.error(text)


def probabilities_message(names, probabilities):
    """std_msgs/Float64MultiArray of a mixture: ``layout.dim[0].label`` = the comma-joined names."""
    msg = Float64MultiArray(data=[float(x) for x in probabilities])
    msg.layout.dim = [MultiArrayDimension(label=','.join(names), size=len(names), stride=len(names))]
    return msg


def progress_message(stamp, iteration, episodes, mean_return, ticks):
    """sensor_msgs/JointState ``[iteration, episode, mean_return, ticks]`` stamped ``stamp`` (a Time msg)."""
    msg = JointState(name=['iteration', 'episode', 'mean_return', 'ticks'],
                     position=[float(iteration), float(episodes), float(mean_return), float(ticks)])
    msg.header.stamp = stamp
    return msg
