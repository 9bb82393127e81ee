"""Fault-injection harness (no tests here): start, kill, stall and restart real node processes.

Used by test/test_faults.py. Every node is the colcon-installed executable (what ``ros2 run
improper_mixer X`` runs), started in its own process group and stopped by PID / process group
only; every graph lives in the domain the ``ros_domain`` fixture hands out.

* :class:`Graph` starts the nodes of a scenario as its graph plan says
  (:func:`improper_mixer.graph_plan.plan_graph`, the plan improper-mixer-run starts: executables,
  ``config/<scenario>.yaml`` plus a per-start overrides file whose section names the node fully,
  ``/<ns>/<node>``, use_sim_time for all but the plant) and can kill, stop (SIGSTOP), continue and
  restart any of them.
* :class:`Probe` is an rclpy node in the test process, on its own context and executor thread,
  that records what the graph says: ``plant/command``, ``plant/state``, ``mixer/selected``,
  every controller's command, ``mixer/progress`` and ``/diagnostics``, each with its arrival
  time; it can publish on the lock topic and host fake nodes (a rogue controller, a fake plant).
"""
from __future__ import annotations

import json
import os
import pathlib
import signal
import struct
import subprocess
import threading
import time

import pytest
import yaml

ROOT = pathlib.Path(__file__).resolve().parents[1]
EXE_DIR = ROOT / 'install' / 'improper_mixer' / 'lib' / 'improper_mixer'
_STAMP = struct.Struct('<iI')


def exe(name: str) -> str:
    path = EXE_DIR / name
    if not path.exists():
        pytest.fail(f'{path} is missing: run scripts/setup.sh (colcon build) first')
    return str(path)


def raw_stamp(buf) -> int:
    """header.stamp (ns) of a serialized stamped message (JointState, WrenchStamped: header first)."""
    sec, nsec = _STAMP.unpack_from(buf, 4)
    return sec * 1_000_000_000 + nsec


def raw_position(buf) -> tuple:
    from sim_nodes.node_common import parse_joint_state
    return tuple(parse_joint_state(buf)[1])


def ros_env(domain: int) -> dict:
    return dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
                PYTHONUNBUFFERED='1')


class Proc:
    """One started node process (its own process group)."""

    def __init__(self, name: str, popen: subprocess.Popen, log: pathlib.Path):
        self.name, self.popen, self.log_path = name, popen, log
        self.pid = popen.pid

    def signal(self, sig) -> None:
        try:
            os.killpg(self.pid, sig)
        except ProcessLookupError:
            pass

    def alive(self) -> bool:
        return self.popen.poll() is None

    def wait(self, timeout: float) -> int:
        return self.popen.wait(timeout)

    def log(self) -> str:
        try:
            return self.log_path.read_text(errors='replace')
        except OSError:
            return ''


class Graph:
    """The processes of one scenario graph in one domain and namespace."""

    def __init__(self, tmp_path: pathlib.Path, domain: int, scenario: str = 'queues-equal', *,
                 shared: dict | None = None, namespace: str | None = None):
        from improper_mixer import scenarios
        self.sc = scenarios.load_scenario(scenario)
        self.dir = pathlib.Path(tmp_path)
        (self.dir / 'logs').mkdir(parents=True, exist_ok=True)
        self.domain = domain
        self.ns = namespace or '/' + scenario.replace('-', '_')
        self.env = ros_env(domain)
        self.shared = dict(shared or {})
        self.procs: dict[str, list[Proc]] = {}
        self.starts = 0

    def plan(self, params: dict | None = None):
        """The graph plan with this graph's shared overrides and ``params`` ({node: {param: value}})."""
        from improper_mixer.graph_plan import plan_graph
        return plan_graph(self.sc, namespace=self.ns, shared=self.shared, node_params=params)

    def executable(self, name: str) -> str:
        return exe(self.plan().node(name).executable)

    def command(self, name: str, params: dict, node_name: str | None = None) -> list:
        """The command line of ``name`` with ``params`` in an overrides file of its own."""
        node_name = node_name or name
        self.starts += 1
        plan = self.plan({name: params})
        node = plan.node(name)
        path = self.dir / f'overrides-{node_name}-{self.starts}.yaml'
        path.write_text(yaml.safe_dump({f'{self.ns}/{node_name}': {'ros__parameters': node.params}}))
        return [exe(node.executable), *plan.ros_args(node, path, node_name=node_name)]

    def start(self, name: str, **params) -> Proc:
        cmd = self.command(name, params)
        k = len(self.procs.get(name, []))
        log = self.dir / 'logs' / f'{name}-{k}.log'
        with open(log, 'w') as f:
            f.write('$ ' + ' '.join(cmd) + '\n')
            f.flush()
            popen = subprocess.Popen(cmd, env=self.env, stdout=f, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, start_new_session=True)
        proc = Proc(name, popen, log)
        self.procs.setdefault(name, []).append(proc)
        return proc

    def start_all(self, mixer: dict | None = None, plant: dict | None = None, skip=()) -> None:
        """Plant and controllers, then the mixer (it waits for them on the graph by itself)."""
        if 'plant' not in skip:
            self.start('plant', **(plant or {}))
        for n in self.sc.controller_names:
            if n not in skip:
                self.start(n)
        if 'mixer' not in skip:
            self.start('mixer', **(mixer or {}))

    def start_observed(self, probe: 'Probe', **mixer_params) -> Proc:
        """Start the mixer so that the probe misses none of its messages: the plant is stopped
        (SIGSTOP) until the probe has discovered the mixer's publishers; the mixer cannot start
        learning before that, since it waits for the plant on the graph."""
        probe.wait_matched(['plant/state', *[f'{n}/command' for n in self.sc.controller_names]], graph=self)
        plant = self['plant']
        plant.signal(signal.SIGSTOP)
        try:
            mixer = self.start('mixer', **mixer_params)
            probe.wait_matched(['mixer/selected', 'plant/command'], graph=self)
            time.sleep(0.3)  # and the mixer the probe's readers
        finally:
            plant.signal(signal.SIGCONT)
        return mixer

    def __getitem__(self, name: str) -> Proc:
        return self.procs[name][-1]

    def logs(self) -> str:
        parts = []
        for plist in self.procs.values():
            for p in plist:
                parts.append(f'--- {p.log_path.name} (rc={p.popen.poll()}) ---\n' + p.log()[-3000:])
        return '\n'.join(parts)

    def stop(self, grace: float = 10.0) -> None:
        """SIGCONT (in case one is stopped) and SIGINT every live process, then SIGKILL stragglers."""
        live = [p for plist in self.procs.values() for p in plist if p.alive()]
        for p in live:
            p.signal(signal.SIGCONT)
            p.signal(signal.SIGINT)
        deadline = time.monotonic() + grace
        for p in live:
            try:
                p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.signal(signal.SIGKILL)
                p.wait(5)


class Probe:
    """An rclpy node in the test process that records the graph's traffic (own context and thread)."""

    def __init__(self, domain: int, namespace: str, controllers=(), *, command_type: str = 'sensor_msgs/msg/JointState',
                 lock_topic: str | None = None, record: bool = True):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.experimental import EventsExecutor
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Bool

        from improper_mixer.ros_types import message_class
        from improper_mixer.ros_util import LATCHED_QOS, STREAM_QOS

        self.rclpy = rclpy
        self.domain = domain
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx, domain_id=domain)
        self.node = rclpy.create_node('probe', namespace=namespace, context=self.ctx)
        self.extra_nodes = []
        self.commands = []      # (t, raw) on plant/command, in arrival order
        self.states = []        # (t, raw) on plant/state
        self.selected = []      # (t, raw) on mixer/selected
        self.ctrl = {n: [] for n in controllers}   # name -> [(t, raw)]
        self.progress = []      # (t, iteration, episode, ticks)
        self.diagnostics = []   # (t, {status name: (level, message, {key: value})})
        cmd_cls = message_class(command_type)
        n = self.node
        if record:
            n.create_subscription(cmd_cls, 'plant/command', lambda b: self.commands.append((time.monotonic(), b)),
                                  STREAM_QOS, raw=True)
            n.create_subscription(JointState, 'plant/state', lambda b: self.states.append((time.monotonic(), b)),
                                  STREAM_QOS, raw=True)
            n.create_subscription(JointState, 'mixer/selected', lambda b: self.selected.append((time.monotonic(), b)),
                                  STREAM_QOS, raw=True)
            for name in controllers:
                n.create_subscription(cmd_cls, f'{name}/command',
                                      lambda b, name=name: self.ctrl[name].append((time.monotonic(), b)),
                                      STREAM_QOS, raw=True)
        n.create_subscription(JointState, 'mixer/progress', self._on_progress, LATCHED_QOS)
        n.create_subscription(DiagnosticArray, '/diagnostics', self._on_diagnostics, 10)
        self.lock_pub = n.create_publisher(Bool, lock_topic, 10) if lock_topic else None
        self._bool = Bool
        self.heartbeat = None   # None: silent; True/False: published on the lock topic at 20 Hz
        if lock_topic:
            n.create_timer(0.05, lambda: self.heartbeat is not None and self.lock(self.heartbeat))
        self.executor = EventsExecutor(context=self.ctx)  # keeps up with the lockstep loop; the
        # SingleThreadedExecutor dropped ~10 % of a 500 ticks/s graph's messages here
        self.executor.add_node(n)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self):
        while not self._stop.is_set() and self.ctx.ok():
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception:  # noqa: BLE001 - shutting down
                if self._stop.is_set():
                    return
                raise

    def add_node(self, node) -> None:
        self.extra_nodes.append(node)
        self.executor.add_node(node)

    def _on_progress(self, msg):
        v = dict(zip(msg.name, msg.position))
        self.progress.append((time.monotonic(), int(v['iteration']), int(v['episode']), int(v.get('ticks', -1))))

    def _on_diagnostics(self, msg):
        status = {s.name: (int.from_bytes(s.level, 'little') if isinstance(s.level, bytes) else int(s.level),
                           s.message, {kv.key: kv.value for kv in s.values}) for s in msg.status}
        self.diagnostics.append((time.monotonic(), status))

    # -- queries ---------------------------------------------------------------------------------
    def lock(self, value: bool) -> None:
        self.lock_pub.publish(self._bool(data=bool(value)))

    def diag(self, name: str, since: float = 0.0):
        """The latest (level, message, values) of a /diagnostics status received after ``since``."""
        for t, status in reversed(self.diagnostics):
            if t < since:
                return None
            if name in status:
                return status[name]
        return None

    def iteration(self) -> int:
        return self.progress[-1][1] if self.progress else 0

    def wait_for(self, cond, timeout: float, what: str, graph: Graph | None = None):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            value = cond()
            if value:
                return value
            if graph is not None and 'mixer' in graph.procs and not graph['mixer'].alive():
                if cond():
                    return cond()
                pytest.fail(f'the mixer exited ({graph["mixer"].popen.poll()}) while waiting for {what}\n'
                            + graph.logs())
            time.sleep(0.02)
        pytest.fail(f'timed out after {timeout} s waiting for {what}' + ('\n' + graph.logs() if graph else ''))

    def publishers(self, topic: str) -> int:
        return self.node.count_publishers(self.node.resolve_topic_name(topic))

    def publisher_gids(self, topic: str) -> set:
        """Endpoint GIDs of the publishers on ``topic`` (a restarted process has new ones)."""
        infos = self.node.get_publishers_info_by_topic(self.node.resolve_topic_name(topic))
        return {bytes(i.endpoint_gid) for i in infos}

    def wait_matched(self, topics, timeout: float = 30.0, graph: Graph | None = None) -> None:
        """Until every topic has a publisher the probe has discovered (its first messages are not lost)."""
        self.wait_for(lambda: all(self.publishers(t) >= 1 for t in topics), timeout,
                      f'publishers on {list(topics)}', graph)

    def subscribers(self, topic: str) -> list:
        return [i.node_name for i in self.node.get_subscriptions_info_by_topic(self.node.resolve_topic_name(topic))]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.executor.shutdown()
        for n in [*self.extra_nodes, self.node]:
            n.destroy_node()
        self.rclpy.shutdown(context=self.ctx)


# -- analysis ---------------------------------------------------------------------------------------
class Ticks:
    """What the probe saw, indexed by tick stamp. :meth:`update` adds what came since (polls that
    re-parse the whole history hold the GIL long enough to starve the probe's spin thread)."""

    def __init__(self, probe: Probe, names):
        self.probe = probe
        self.names = list(names)
        self.forwarded = {}   # stamp -> [(t, position)]
        self.order = []       # (t, stamp, position) in arrival order
        self.selections = {}  # stamp -> [name, ...] in the order the mixer published them
        self.selection_t = {}  # stamp -> arrival time of its first selection
        self.ctrl = {n: {} for n in probe.ctrl}
        self.ctrl_times = {n: [] for n in probe.ctrl}
        self.states = []
        self._seen = {'commands': 0, 'selected': 0, 'states': 0, **{('ctrl', n): 0 for n in probe.ctrl}}
        self.update()

    def _new(self, key, seq):
        items = seq[self._seen[key]:]   # the probe's lists are append-only
        self._seen[key] += len(items)
        return items

    def update(self) -> 'Ticks':
        probe = self.probe
        for t, b in self._new('commands', probe.commands):
            s, pos = raw_stamp(b), raw_position(b)
            self.forwarded.setdefault(s, []).append((t, pos))
            self.order.append((t, s, pos))
        for t, b in self._new('selected', probe.selected):  # position = [index in the mixer's list]
            self.selections.setdefault(raw_stamp(b), []).append(self.names[int(raw_position(b)[0])])
            self.selection_t.setdefault(raw_stamp(b), t)
        for n, items in probe.ctrl.items():
            for t, b in self._new(('ctrl', n), items):
                self.ctrl[n][raw_stamp(b)] = raw_position(b)
                self.ctrl_times[n].append((t, raw_stamp(b)))
        self.states.extend((t, raw_stamp(b)) for t, b in self._new('states', probe.states))
        return self


def run_mixer_expecting_error(args, env, timeout: float = 30.0):
    """Run the mixer executable to its exit: (return code, stdout+stderr)."""
    p = subprocess.run([exe('mixer'), *args], env=env, capture_output=True, text=True, timeout=timeout,
                       stdin=subprocess.DEVNULL)
    return p.returncode, p.stdout + p.stderr


def read_json(path) -> dict:
    return json.loads(pathlib.Path(path).read_text())
