"""A fleet on several machines, for real: the learner on one host, two plant groups on two others.

The hosts are network namespaces this test makes on a private bridge (test/netns_hosts.py): no link
to the machine's interfaces, discovery range SUBNET inside them, Fast DDS on UDP only, so every byte
between learner and groups crosses the veths. The nodes are the installed executables started with
the fleet's graph plan (:func:`improper_mixer.graph_plan.plan_fleet`), exactly the command lines
``improper-mixer-run --plants 2`` uses. The learner's theta sequence must be the offline run's (and
so the one-host fleet's), bit for bit.
"""
from __future__ import annotations

import json
import time

from improper_mixer import scenarios
from improper_mixer.graph_plan import plan_fleet
from netns_hosts import netns_hosts  # noqa: F401 - the fixture
from test_run import FAITHFUL_DEADLINE_S, offline_thetas

from conftest import fresh_domain, installed_executable


def test_learner_and_two_groups_on_three_hosts_learn_exactly_as_on_one(netns_hosts, tmp_path):  # noqa: F811
    hosts = netns_hosts(3, fresh_domain())
    mixer = {'estimator': 'score', 'episodes': 4, 'learning_rate': 0.001}
    iterations = 2
    sc = scenarios.load_scenario('queues-equal')
    result_path = tmp_path / 'learner.json'
    patient = {f'inputs.{n}.timeout': FAITHFUL_DEADLINE_S for n in sc.controller_names}  # see test_run
    plan = plan_fleet(sc, 2, node_params={'mixer': {**mixer, **patient, 'iterations': iterations,
                                                    'result_path': str(result_path)}},
                      group_results=str(tmp_path / '{group}.json'))
    overrides = tmp_path / 'overrides.yaml'
    overrides.write_text(plan.overrides_yaml())
    env = {'ROS_LOG_DIR': str(tmp_path / 'ros_log')}
    procs, logs = {}, {}
    before = [hosts.counters(i) for i in range(3)]
    for node in plan:
        host = 0 if node.role == 'learner' else 1 + int(node.group.split('_')[1])
        logs[node.key] = open(tmp_path / f'{node.key.replace("/", ".")}.log', 'w')
        procs[node.key] = hosts.popen(host, [installed_executable(node.executable), *plan.ros_args(node, overrides)],
                                      env_extra=env, stdout=logs[node.key], stderr=logs[node.key].fileno())
    try:
        deadline = time.monotonic() + 120
        while procs['learner'].poll() is None and time.monotonic() < deadline:
            assert all(procs[k].poll() in (None, 0) for k in procs), {k: p.poll() for k, p in procs.items()}
            time.sleep(0.2)
        assert procs['learner'].poll() == 0, (tmp_path / 'learner.log').read_text()
        for g in ('group_0', 'group_1'):   # the groups stop when the learner says it has finished
            assert procs[f'{g}/mixer'].wait(30) == 0
        problems = hosts.leakage_problems()
        after = [hosts.counters(i) for i in range(3)]
    finally:
        for key in reversed(list(procs)):
            hosts.stop(procs[key])
        for f in logs.values():
            f.close()
    assert problems == []
    result = json.loads(result_path.read_text())
    want, steps = offline_thetas('queues-equal', iterations, mixer)
    assert result['theta_history'] == want      # bit for bit
    assert result['ticks'] == steps
    groups = {g: json.loads((tmp_path / f'{g}.json').read_text()) for g in ('group_0', 'group_1')}
    assert all(g['episodes'] > 0 for g in groups.values())   # both hosts' groups played
    # the plans and results crossed the wire between the learner's host and each group's
    for i in range(3):
        assert after[i]['tx_bytes'] - before[i]['tx_bytes'] > 20_000, (i, before[i], after[i])
        assert after[i]['rx_bytes'] - before[i]['rx_bytes'] > 20_000, (i, before[i], after[i])
