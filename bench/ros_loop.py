"""Ticks per second of the scenario graph against a bare rclpy loop with the same hops.

    python bench/ros_loop.py [--ticks 3000] [--repeat 3] [--scenario queues-equal] [--json]
                             [--executor events|single] [--layouts processes,single] [--protocol]

A tick of the scenario graph is: the plant publishes ``plant/state`` (+ ``/clock``), the two base
controllers answer on ``<c>/command``, the mixer forwards the selected one to ``plant/command``,
the plant steps and publishes ``plant/reward`` and the next state. The bare loop has the same
hops (state -> 2 controllers -> mixer -> plant) with minimal Python callbacks, the same message
types and QoS, and no physics, learning, clock or resets: the ceiling for rclpy on this machine.

Both are measured in the same run, interleaved (bare, graph, bare, graph...; ``--repeat`` times,
medians reported, since the machine's load drifts), in two layouts:

* ``processes``: plant, controllers and mixer are separate processes (the real graph via
  ``improper-mixer-run --layout processes``);
* ``single``: every node in one process on one executor (``improper-mixer-run --layout single``).

The scenario graph's rate comes from the mixer's ``mixer/progress`` messages (one per update,
with the tick count): ticks between the first and the last update divided by the wall time
between them, so process start-up and discovery are not counted. The bare loop times N ticks
after a warm-up. Prints the figures and the ratios graph/bare (target >= 0.5); with ``--json``
the last line is one JSON object with all of them. ``--protocol`` also times a bare loop that
carries the protocol's other traffic (reward, /clock read by the controllers and the mixer, the
state read by the mixer, mixer/selected) with no-op callbacks. The bare nodes take and publish
Python messages (rclpy deserialises every one), ours read and write the bytes
(improper_mixer/cdr.py), so graph / that figure can exceed 1: it is the cost of our nodes' Python
against that of message objects.

The figures measured on this project's machines are in the README (Benchmarks).

Executors (``--executor``, default: the nodes' default, the EventsExecutor): the rclpy
SingleThreadedExecutor is several times slower here (README), so every node of the project uses
``rclpy.experimental.EventsExecutor`` (driven by ``spin_once``: its ``spin()`` busy-waits in
rclpy 7.1.6).
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import signal
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

BARE_CONTROLLERS = ('c1', 'c2')


# -- the bare loop --------------------------------------------------------------------------------
def _bare_nodes(roles, ticks: int, warmup: int, namespace: str, full: bool = False):
    """Build the bare loop's nodes for ``roles`` (subset of plant, c1, c2, mixer).

    ``full``: also the rest of the protocol's traffic with no-op callbacks (the plant publishes
    reward and /clock, everyone but the plant reads /clock, the mixer reads state and reward and
    publishes its selection), to tell the protocol's cost from our nodes' Python.
    """
    from rclpy.node import Node
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState

    from sim_nodes.node_common import STREAM_QOS

    class BarePlant(Node):
        def __init__(self):
            super().__init__('plant', namespace=namespace)
            self.pub = self.create_publisher(JointState, '~/state', STREAM_QOS)
            self.create_subscription(JointState, '~/command', self.on_command, STREAM_QOS)
            if full:
                self.reward_pub = self.create_publisher(JointState, '~/reward', STREAM_QOS)
                self.clock_pub = self.create_publisher(Clock, '/clock', 1)
                self.reward = JointState(name=['reward', 'terminated'], position=[0.0, 0.0])
                self.clock = Clock()
            self.msg = JointState()
            self.msg.name = ['queue_1', 'queue_2']
            self.msg.position = [0.0, 0.0]
            self.tick = 0
            self.t_start = None
            self.result = None
            self.started = False
            self.timer = self.create_timer(0.2, self.maybe_start)

        def maybe_start(self):
            # every hop matched: 2 controllers (+ nothing else) read the state, the mixer writes commands
            if self.pub.get_subscription_count() >= len(BARE_CONTROLLERS) and \
                    self.count_publishers(self.resolve_topic_name('~/command')) >= 1:
                self.timer.cancel()
                time.sleep(0.5)  # let the reverse matches settle too
                self.started = True
                self.publish()

        def publish(self):
            self.msg.header.stamp.sec = 0
            self.msg.header.stamp.nanosec = self.tick
            self.pub.publish(self.msg)

        def on_command(self, msg):
            if msg.header.stamp.nanosec != self.tick:
                return
            if full:
                self.reward.header.stamp = msg.header.stamp
                self.reward_pub.publish(self.reward)
                self.clock.clock.nanosec = self.tick + 1
                self.clock_pub.publish(self.clock)
            self.tick += 1
            if self.tick == warmup:
                self.t_start = time.perf_counter()
            elif self.tick == warmup + ticks:
                self.result = ticks / (time.perf_counter() - self.t_start)
                return
            self.publish()

    class BareController(Node):
        def __init__(self, name):
            super().__init__(name, namespace=namespace)
            self.pub = self.create_publisher(JointState, '~/command', STREAM_QOS)
            self.create_subscription(JointState, 'plant/state', self.on_state, STREAM_QOS)
            if full:
                self.create_subscription(Clock, '/clock', lambda m: None, 1)
            self.out = JointState()
            self.out.name = ['queue_1', 'queue_2']
            self.out.position = [1.0, 0.0]

        def on_state(self, msg):
            self.out.header.stamp = msg.header.stamp
            self.pub.publish(self.out)

    class BareMixer(Node):
        def __init__(self):
            super().__init__('mixer', namespace=namespace)
            self.pub = self.create_publisher(JointState, 'plant/command', STREAM_QOS)
            if full:
                self.create_subscription(Clock, '/clock', lambda m: None, 1)
                self.create_subscription(JointState, 'plant/state', lambda m: None, STREAM_QOS)
                self.create_subscription(JointState, 'plant/reward', lambda m: None, STREAM_QOS)
                self.selected = self.create_publisher(JointState, '~/selected', STREAM_QOS)
                self.sel = JointState(name=['c'], position=[0.0])
            for i, c in enumerate(BARE_CONTROLLERS):
                self.create_subscription(JointState, f'{c}/command', lambda m, i=i: self.on_command(i, m),
                                         STREAM_QOS)

        def on_command(self, i, msg):
            # alternate the selected controller; forward its command for the tick
            if i == msg.header.stamp.nanosec % len(BARE_CONTROLLERS):
                if full:
                    self.sel.header.stamp = msg.header.stamp
                    self.selected.publish(self.sel)
                self.pub.publish(msg)

    out = []
    for r in roles:
        if r == 'plant':
            out.append(BarePlant())
        elif r == 'mixer':
            out.append(BareMixer())
        else:
            out.append(BareController(r))
    return out


def _bare_role_main(roles, ticks, warmup, namespace, executor, full=False):
    """Run some bare nodes in this process; the plant's process prints the rate."""
    import rclpy
    from rclpy.executors import ExternalShutdownException

    from sim_nodes.node_common import spin_nodes, make_executor
    rclpy.init()
    nodes = _bare_nodes(roles, ticks, warmup, namespace, full)
    plant = next((n for n in nodes if n.get_name() == 'plant'), None)
    try:
        spin_nodes(nodes, make_executor(executor), until=(lambda: plant.result is not None) if plant else None)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    if plant is not None:
        print(json.dumps({'ticks_per_s': plant.result}), flush=True)
    for n in nodes:
        n.destroy_node()
    rclpy.try_shutdown()


def _popen(cmd, env, log):
    return subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)


def _stop(procs, grace=5.0):
    for p in procs:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGINT)
    deadline = time.monotonic() + grace
    for p in procs:
        try:
            p.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()


def bare_loop(layout: str, ticks: int, executor: str, env, workdir: pathlib.Path, timeout: float,
              full: bool = False) -> float:
    warmup = max(100, ticks // 10)
    base = [sys.executable, str(pathlib.Path(__file__).resolve()), '--bare-role']
    common = ['--ticks', str(ticks), '--warmup', str(warmup), '--executor', executor] + (['--full'] if full else [])
    groups = [['plant', 'c1', 'c2', 'mixer']] if layout == 'single' else [['c1'], ['c2'], ['mixer'], ['plant']]
    procs, logs = [], []
    try:
        for g in groups:
            log = open(workdir / f'bare-{layout}-{"-".join(g)}.log', 'w+')
            logs.append(log)
            procs.append(_popen(base + [','.join(g)] + common, env, log))
        plant = procs[-1]
        try:
            plant.wait(timeout)
        except subprocess.TimeoutExpired:
            raise RuntimeError(f'bare loop ({layout}) did not finish within {timeout} s') from None
        logs[-1].seek(0)
        lines = [ln for ln in logs[-1].read().splitlines() if ln.startswith('{')]
        if not lines:
            logs[-1].seek(0)
            raise RuntimeError(f'bare loop ({layout}) failed:\n{logs[-1].read()[-2000:]}')
        return float(json.loads(lines[-1])['ticks_per_s'])
    finally:
        _stop(procs)
        for log in logs:
            log.close()


# -- the scenario graph ---------------------------------------------------------------------------
def scenario_graph(layout: str, scenario: str, ticks: int, executor: str, env, workdir: pathlib.Path,
                   timeout: float, extra=()) -> dict:
    """Run the real graph through improper-mixer-run; time it from the mixer's progress messages."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import JointState

    from improper_mixer import scenarios
    from sim_nodes.node_common import LATCHED_QOS
    sc = scenarios.load_scenario(scenario)
    T = int(sc.mixer['episode_length'])
    episodes = 10
    per_update = episodes * T
    iterations = max(3, -(-ticks // per_update) + 1)  # +1: the first update is the start mark
    out = workdir / f'run-{layout}'
    exe = ROOT / 'install' / 'improper_mixer' / 'lib' / 'improper_mixer' / 'improper-mixer-run'
    cmd = [str(exe), scenario, '--iterations', str(iterations), '--estimator', 'score', '--episodes',
           str(episodes), '--out', str(out), '--no-bag', '--layout', layout, '--timeout', str(timeout),
           '--set', f'mixer.executor={executor}', '--set', 'mixer.wait_for_observers=1', *extra]
    # the probe below listens in this domain: the run must use it (by default a run picks a free one)
    cmd += ['--domain-id', env.get('ROS_DOMAIN_ID', '0')]
    env = dict(env, IMPROPER_MIXER_EXECUTOR=executor)
    marks = []
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=int(env.get('ROS_DOMAIN_ID', 0)))
    node = rclpy.create_node('ros_loop_bench', namespace='/' + scenario.replace('-', '_'), context=ctx)
    # the mixer starts once this node hears mixer/selected (wait_for_observers), so no progress
    # message of a short run is published before this probe is matched; that subscription is
    # dropped at the first progress message, so the timed ticks carry no extra subscriber
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    selected = [node.create_subscription(JointState, 'mixer/selected', lambda m: None,
                                         QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT), raw=True)]

    def on_progress(m):
        marks.append((time.perf_counter(), float(m.position[3])))
        if selected:
            node.destroy_subscription(selected.pop())
    node.create_subscription(JointState, 'mixer/progress', on_progress, LATCHED_QOS)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    try:
        with open(workdir / f'run-{layout}.log', 'w+') as log:
            proc = _popen(cmd, env, log)
            deadline = time.monotonic() + timeout + 30
            while proc.poll() is None and time.monotonic() < deadline:
                ex.spin_once(timeout_sec=0.05)
            if proc.poll() is None:
                _stop([proc])
                raise RuntimeError(f'scenario graph ({layout}) did not finish')
            if proc.returncode != 0:
                log.seek(0)
                raise RuntimeError(f'scenario graph ({layout}) failed (exit {proc.returncode}):\n{log.read()[-3000:]}')
        for _ in range(10):
            ex.spin_once(timeout_sec=0.01)
    finally:
        ex.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=ctx)
    if len(marks) < 2:
        raise RuntimeError(f'scenario graph ({layout}): saw {len(marks)} progress messages, need 2')
    (t0, k0), (t1, k1) = marks[0], marks[-1]
    return {'ticks_per_s': (k1 - k0) / (t1 - t0), 'ticks': int(k1 - k0), 'seconds': t1 - t0}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--ticks', type=int, default=3000, help='ticks to time per measurement (default 3000)')
    ap.add_argument('--scenario', default='queues-equal', help='a scenario with two controllers')
    ap.add_argument('--executor', default=None, help='events | single (default: the nodes\' default)')
    ap.add_argument('--layouts', default='processes,single')
    ap.add_argument('--domain-id', type=int, default=None)
    ap.add_argument('--timeout', type=float, default=300.0)
    ap.add_argument('--json', action='store_true', help='print one JSON object as the last line')
    ap.add_argument('--bare-only', action='store_true', help='measure only the bare loop')
    ap.add_argument('--repeat', type=int, default=3, help='measurements per layout (medians are reported)')
    ap.add_argument('--bare-role', help=argparse.SUPPRESS)
    ap.add_argument('--full', action='store_true', help=argparse.SUPPRESS)
    ap.add_argument('--protocol', action='store_true',
                    help='also time a bare loop carrying the whole protocol (reward, /clock, selection)')
    ap.add_argument('--warmup', type=int, default=300, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    from sim_nodes.node_common import DEFAULT_EXECUTOR
    executor = args.executor or os.environ.get('IMPROPER_MIXER_EXECUTOR', DEFAULT_EXECUTOR)
    if args.bare_role:
        _bare_role_main(args.bare_role.split(','), args.ticks, args.warmup, '/bench', executor, args.full)
        return 0
    env = dict(os.environ)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    if args.domain_id is not None:
        env['ROS_DOMAIN_ID'] = str(args.domain_id)
    figures = {'executor': executor, 'ticks': args.ticks, 'scenario': args.scenario, 'repeat': args.repeat}
    with tempfile.TemporaryDirectory(prefix='ros-loop-') as tmp:
        work = pathlib.Path(tmp)
        for layout in args.layouts.split(','):
            bares, graphs, ratios, fulls = [], [], [], []
            for _ in range(args.repeat):
                # interleaved, so a change of the machine's load hits both sides of a ratio
                bares.append(bare_loop(layout, args.ticks, executor, env, work, args.timeout))
                if args.protocol:
                    fulls.append(bare_loop(layout, args.ticks, executor, env, work, args.timeout, full=True))
                if args.bare_only:
                    continue
                g = scenario_graph(layout, args.scenario, args.ticks, executor, env, work, args.timeout)
                graphs.append(g['ticks_per_s'])
                ratios.append(g['ticks_per_s'] / bares[-1])
            bare = statistics.median(bares)
            figures[f'bare_{layout}_ticks_per_s'] = round(bare, 1)
            if args.bare_only:
                print(f'{layout:>9}: bare loop {bare:8.1f} ticks/s (runs: {", ".join(f"{b:.0f}" for b in bares)})',
                      flush=True)
                continue
            graph, ratio = statistics.median(graphs), statistics.median(ratios)
            figures[f'graph_{layout}_ticks_per_s'] = round(graph, 1)
            figures[f'ratio_{layout}'] = round(ratio, 3)
            figures[f'runs_{layout}'] = [{'bare': round(b, 1), 'graph': round(g, 1)} for b, g in zip(bares, graphs)]
            print(f'{layout:>9}: scenario graph {graph:8.1f} ticks/s, bare loop {bare:8.1f} ticks/s, '
                  f'ratio {ratio:.2f} (target >= 0.5; medians of {args.repeat}: graph '
                  f'{", ".join(f"{g:.0f}" for g in graphs)}, bare {", ".join(f"{b:.0f}" for b in bares)})',
                  flush=True)
            if fulls:
                full = statistics.median(fulls)
                figures[f'bare_protocol_{layout}_ticks_per_s'] = round(full, 1)
                figures[f'ratio_protocol_{layout}'] = round(graph / full, 3)
                print(f'{layout:>9}: bare loop carrying the whole protocol {full:8.1f} ticks/s; graph / that = '
                      f'{graph / full:.2f}', flush=True)
    if args.json:
        print(json.dumps(figures))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
