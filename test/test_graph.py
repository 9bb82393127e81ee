"""A real scenario graph (separate processes, isolated domain) observed from outside.

One run of queues-lqf through ``improper-mixer-run`` while a probe node records every controller's
command, the mixer's selections and the forwarded commands: the topic names and types on the
graph, who publishes them, that every forwarded command is the selected controller's command for
that tick, that the selection frequencies follow softmax(theta), and that every process exits 0.
"""
from __future__ import annotations

import json
import os
import subprocess
import time

import numpy as np
import pytest

rclpy = pytest.importorskip('rclpy')

from rclpy.experimental import EventsExecutor  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402

from improper_mixer import scenarios  # noqa: E402
from improper_mixer.policy import softmax  # noqa: E402

# The probe keeps every sample of the run (a keep_last 100 reader that falls behind drops the oldest).
PROBE_QOS = QoSProfile(depth=20000, reliability=ReliabilityPolicy.RELIABLE)

SCENARIO = 'queues-lqf'
NS = '/queues_lqf'
ITERATIONS = 8
MIN_FULL = 3             # updates the probe must see completely (see _checked_updates)
DT_NS = 10_000_000       # the queues' tick
T = 30                   # episode length
EPISODES = 10


def _stamp(msg):
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


@pytest.fixture(scope='module')
def graph_run(tmp_path_factory):
    """Run the graph once for the module; the probe records what it sees."""
    from conftest import fresh_domain, installed_executable  # module-scoped: not the fixtures
    domain = fresh_domain()
    exe = installed_executable('improper-mixer-run')
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    out = tmp_path_factory.mktemp('graph')
    sc = scenarios.load_scenario(SCENARIO)
    names = sc.controller_names

    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain)
    node = rclpy.create_node('probe', namespace=NS, context=ctx)
    seen = {'commands': {n: {} for n in names}, 'selected': {}, 'forwarded': {}, 'states': []}
    for i, n in enumerate(names):
        node.create_subscription(JointState, f'{n}/command',
                                 lambda m, n=n: seen['commands'][n].__setitem__(_stamp(m), tuple(m.position)),
                                 PROBE_QOS)
    node.create_subscription(JointState, 'mixer/selected',
                             lambda m: seen['selected'].__setitem__(_stamp(m), (m.name[0], int(m.position[0]))),
                             PROBE_QOS)
    node.create_subscription(JointState, 'plant/command',
                             lambda m: seen['forwarded'].setdefault(_stamp(m), []).append(tuple(m.position)),
                             PROBE_QOS)
    node.create_subscription(JointState, 'plant/state', lambda m: seen['states'].append(_stamp(m)), PROBE_QOS)
    ex = EventsExecutor(context=ctx)
    ex.add_node(node)
    cmd = [str(exe), SCENARIO, '--iterations', str(ITERATIONS), '--estimator', 'score',
           '--episodes', str(EPISODES), '--learning-rate', '0.01', '--out', str(out), '--no-bag',
           '--domain-id', str(domain), '--timeout', '120',
           # the mixer starts once this probe subscribes mixer/selected: else, on a loaded machine,
           # most of the 8 s run can be over before the probe has matched the new nodes' writers
           '--set', 'mixer.wait_for_observers=1']
    log = open(out / 'run.log', 'w+')
    proc = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    graph = None
    try:
        deadline = time.monotonic() + 150
        while proc.poll() is None and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.02)
            if (graph is None or not _everyone_seen(graph, names)) and len(seen['selected']) > 50:
                # the graph as the rclpy graph API shows it while the run is going (retaken until
                # every node's endpoints were discovered: on a loaded machine that can lag)
                graph = {
                    'topics': dict((t, ty) for t, ty in node.get_topic_names_and_types()),
                    'publishers': {t: sorted((i.node_namespace, i.node_name, i.topic_type)
                                             for i in node.get_publishers_info_by_topic(t))
                                   for t in [f'{NS}/plant/state', f'{NS}/plant/reward', f'{NS}/plant/command',
                                             f'{NS}/mixer/selected', '/clock',
                                             *[f'{NS}/{n}/command' for n in names]]},
                    'subscribers': {t: sorted(i.node_name for i in node.get_subscriptions_info_by_topic(t))
                                    for t in [f'{NS}/plant/state', f'{NS}/plant/command']},
                    'services': dict(node.get_service_names_and_types()),
                }
        # what the middleware already holds for the probe: taken until nothing new came for 0.5 s
        # (the run's last messages, on a loaded machine a backlog of seconds)
        def received():
            return len(seen['states']) + len(seen['selected']) + len(seen['forwarded']) + \
                sum(len(c) for c in seen['commands'].values())
        quiet_from, count, drain_end = time.monotonic(), received(), time.monotonic() + 30
        while time.monotonic() - quiet_from < 0.5 and time.monotonic() < drain_end:
            ex.spin_once(timeout_sec=0.01)
            if received() != count:
                quiet_from, count = time.monotonic(), received()
        if proc.poll() is None:
            os.killpg(proc.pid, 2)
            proc.wait(30)
        log.seek(0)
        text = log.read()
        yield {'rc': proc.returncode, 'log': text, 'seen': seen, 'graph': graph, 'out': out, 'names': names,
               'result': json.loads((out / 'result.json').read_text()) if (out / 'result.json').exists() else None}
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, 9)
        log.close()
        ex.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=ctx)


def _everyone_seen(graph, names):
    """Every publisher and subscriber the checks below expect is in the snapshot."""
    pubs, subs = graph['publishers'], graph['subscribers']
    # an endpoint is discovered before its node's name (which comes over ros_discovery_info)
    return (all(pubs[t] and all(i[1] != '_NODE_NAME_UNKNOWN_' for i in pubs[t]) for t in pubs)
            and set(names) | {'mixer'} <= set(subs[f'{NS}/plant/state'])
            and 'plant' in subs[f'{NS}/plant/command'] and f'{NS}/plant/reset' in graph['services'])


def test_run_succeeds_and_every_process_exits_zero(graph_run):
    assert graph_run['rc'] == 0, graph_run['log']
    r = graph_run['result']
    assert r is not None and r['complete']
    codes = r['settings']['exit_codes']
    assert set(codes) == {'plant', 'mixer', *graph_run['names']}
    assert all(c == 0 for c in codes.values()), codes  # the mixer by itself, the rest after SIGINT
    assert r['iterations'] == ITERATIONS and r['ticks'] == ITERATIONS * EPISODES * T
    for key in ('controllers', 'final_probabilities', 'final_probabilities_std', 'c_bar', 'env_steps', 'seed',
                'theta_history', 'probability_history', 'mean_returns', 'episodes'):
        assert key in r


def test_topic_names_types_and_publishers(graph_run):
    g = graph_run['graph']
    assert g is not None, 'the probe never saw the graph running'
    cmd = 'sensor_msgs/msg/JointState'
    expect = {f'{NS}/plant/state': 'sensor_msgs/msg/JointState', f'{NS}/plant/reward': 'sensor_msgs/msg/JointState',
              f'{NS}/plant/command': cmd, f'{NS}/mixer/selected': 'sensor_msgs/msg/JointState',
              f'{NS}/mixer/probabilities': 'std_msgs/msg/Float64MultiArray',
              f'{NS}/mixer/progress': 'sensor_msgs/msg/JointState',
              '/clock': 'rosgraph_msgs/msg/Clock', '/diagnostics': 'diagnostic_msgs/msg/DiagnosticArray',
              **{f'{NS}/{n}/command': cmd for n in graph_run['names']}}
    for topic, ty in expect.items():
        assert g['topics'].get(topic) == [ty], (topic, g['topics'].get(topic))
    pubs = g['publishers']
    assert pubs[f'{NS}/plant/state'] == [(NS, 'plant', 'sensor_msgs/msg/JointState')]
    assert pubs[f'{NS}/plant/reward'] == [(NS, 'plant', 'sensor_msgs/msg/JointState')]
    assert pubs['/clock'] == [(NS, 'plant', 'rosgraph_msgs/msg/Clock')]
    assert pubs[f'{NS}/plant/command'] == [(NS, 'mixer', cmd)]
    assert pubs[f'{NS}/mixer/selected'] == [(NS, 'mixer', 'sensor_msgs/msg/JointState')]
    for n in graph_run['names']:
        assert pubs[f'{NS}/{n}/command'] == [(NS, n, cmd)]
    assert set(graph_run['names']) | {'mixer'} <= set(g['subscribers'][f'{NS}/plant/state'])
    assert 'plant' in g['subscribers'][f'{NS}/plant/command']
    assert g['services'].get(f'{NS}/plant/reset') == ['std_srvs/srv/Trigger']


def _tick_of(stamp):
    """(update, episode, tick) of a state stamp: an episode is one reset plus T steps of dt each."""
    k = stamp // DT_NS - 1
    episode, tick = divmod(k, T + 1)
    return episode // EPISODES, episode, tick


def _checked_updates(stamps, per_episode: int = T):
    """The updates the probe saw completely: a contiguous run of at least MIN_FULL.

    The run waits for this probe to subscribe (wait_for_observers), but an outside observer can
    still miss a few first messages (its reader's side of a match comes late) and, on a loaded
    machine, the last ones (a process's writers wait at most 1 s at exit for the probe's
    acknowledgements: ros_util.flush_publishers). Everything in between must be complete.
    """
    counts = np.bincount([_tick_of(s)[0] for s in stamps], minlength=ITERATIONS)
    full = [k for k in range(ITERATIONS) if counts[k] == EPISODES * per_episode]
    assert full and full == list(range(full[0], full[-1] + 1)) and len(full) >= MIN_FULL, counts
    return full


def test_every_forwarded_command_is_the_selected_controllers(graph_run):
    seen, names = graph_run['seen'], graph_run['names']
    forwarded, selected = seen['forwarded'], seen['selected']
    # the updates the probe saw completely on every topic it checks
    full = set(_checked_updates(forwarded)) & set(_checked_updates(selected))
    full &= set(_checked_updates(seen['states'], per_episode=T + 1))  # a reset state, then T steps
    for commands in seen['commands'].values():  # controllers answer every state, the final one too
        full &= set(_checked_updates(commands, per_episode=T + 1))
    assert len(full) >= MIN_FULL, sorted(full)
    checked = 0
    for stamp, cmds in forwarded.items():
        assert _tick_of(stamp)[2] < T, f'a command for the final state of an episode ({stamp})'
        assert len(cmds) == 1, f'tick {stamp} was forwarded {len(cmds)} times'
        if _tick_of(stamp)[0] not in full:
            continue
        name, index = selected[stamp]
        assert names[index] == name
        assert cmds[0] == seen['commands'][name][stamp], f'tick {stamp}: not {name}\'s command'
        checked += 1
    assert checked == len(full) * EPISODES * T
    # the plant stepped exactly once per tick: one state per reset and one per step (every one
    # of the fully seen updates; the mixer's count covers the whole run)
    assert len(set(seen['states'])) == len(seen['states'])
    assert sum(_tick_of(s)[0] in full for s in seen['states']) == len(full) * EPISODES * (T + 1)
    assert graph_run['result']['ticks'] == ITERATIONS * EPISODES * T


def test_selection_frequencies_follow_softmax_theta(graph_run):
    scipy_stats = pytest.importorskip('scipy.stats')
    r, names = graph_run['result'], graph_run['names']
    selected = graph_run['seen']['selected']
    full = _checked_updates(selected)
    stat, df = 0.0, 0
    for k in full:
        p = softmax(np.array(r['theta_history'][k]))
        assert np.allclose(p, r['probability_history'][k])
        sel = [selected[s][1] for s in selected if _tick_of(s)[0] == k]
        observed = np.bincount(sel, minlength=len(names))
        expected = p * EPISODES * T
        assert expected.min() > 5, 'the test needs probabilities away from 0'
        stat += float(((observed - expected) ** 2 / expected).sum())
        df += len(names) - 1
    p_value = scipy_stats.chi2.sf(stat, df)
    assert p_value > 1e-3, (stat, df, p_value)
    # and the mixer's own counts agree with what went over the wire
    assert sum(r['selection_counts']) == ITERATIONS * EPISODES * T
    # the learning moved theta, so this was not only a uniform-selection check
    assert max(np.ptp(p) for p in r['probability_history']) > 0.04, r['probability_history']
