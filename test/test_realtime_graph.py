"""A whole scenario in real-time mode through ``improper-mixer-run``, read back from its bag.

The plant steps on its own timer (``plant.mode=realtime``) and the mixer forwards, at its own
rate, the latest fresh command of the controller it selected (``mixer.mode=realtime``), with no
stamp matching. queues-equal makes the forwarded command tell which controller it came from
(always_q1 serves [1, 0], always_q2 [0, 1]), so the bag shows whether forwarding followed the
selection, tick by tick and in the mixer's own counts.
"""
from __future__ import annotations

import json
import subprocess

import pytest
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore

ITERATIONS, EPISODES, T = 3, 4, 30
NS = '/queues_equal'
SERVES = {'always_q1': [1.0, 0.0], 'always_q2': [0.0, 1.0]}


def _read(bag):
    store = get_typestore(Stores.ROS2_JAZZY)
    out = {}
    with Reader(bag) as reader:
        for conn, t, raw in reader.messages():
            out.setdefault(conn.topic, []).append((t, store.deserialize_cdr(raw, conn.msgtype)))
    return out


@pytest.fixture(scope='module')
def realtime_run(tmp_path_factory):
    from conftest import fresh_domain, installed_executable  # module-scoped: not the fixtures
    domain = fresh_domain()
    exe = installed_executable('improper-mixer-run')
    out = tmp_path_factory.mktemp('realtime')
    cmd = [exe, 'queues-equal', '--iterations', str(ITERATIONS), '--estimator', 'score',
           '--episodes', str(EPISODES), '--episode-length', str(T),
           '--set', 'plant.mode=realtime', '--set', 'plant.rate=200',
           '--set', 'mixer.mode=realtime', '--set', 'mixer.rate=200',
           '--out', str(out), '--bag', str(out / 'bag'), '--domain-id', str(domain), '--timeout', '120']
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=180)
    result = json.loads((out / 'result.json').read_text()) if (out / 'result.json').exists() else None
    return {'proc': proc, 'result': result, 'bag': out / 'bag'}


def test_realtime_run_completes_and_exits_zero(realtime_run):
    proc, r = realtime_run['proc'], realtime_run['result']
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert r is not None and r['complete']
    assert r['iterations'] == ITERATIONS and r['episodes'] == ITERATIONS * EPISODES
    assert r['ticks'] == ITERATIONS * EPISODES * T                 # the mixer's ticks, at its rate
    assert sum(r['selection_counts']) == r['ticks']
    assert r['rejected_commands'] == [0, 0]
    # a mixer tick before any controller's first command sends the safe command, nothing stale
    assert r['safe_commands'] <= 5, r['safe_commands']
    assert all(c == 0 for c in r['settings']['exit_codes'].values()), r['settings']['exit_codes']


def test_realtime_forwarding_follows_the_selection(realtime_run):
    msgs = _read(realtime_run['bag'])
    names, r = list(SERVES), realtime_run['result']
    commands = [m for _, m in msgs[f'{NS}/plant/command']]
    # the safe command (a default JointState: no service) when no controller was fresh yet
    safe = [m for m in commands if len(m.position) == 0]
    commands = [m for m in commands if len(m.position)]
    assert len(safe) == r['safe_commands']
    forwarded = [list(m.position) for m in commands]
    selected = [m.name[0] for _, m in msgs[f'{NS}/mixer/selected']]
    assert len(forwarded) == len(selected) == r['ticks']
    # each forwarded command is one its controller sent (the very message, stamp included)
    sent = {name: {(m.header.stamp.sec, m.header.stamp.nanosec, tuple(m.position))
                   for _, m in msgs[f'{NS}/{name}/command']} for name in names}
    for m in commands:
        key = (m.header.stamp.sec, m.header.stamp.nanosec, tuple(m.position))
        assert any(key in sent[name] for name in names), key
    # the mixer publishes selected then the command in the same timer tick: in order, they pair up
    assert [SERVES[name] for name in selected] == forwarded
    counts = [forwarded.count(SERVES[name]) for name in names]
    assert counts == r['selection_counts']
    # the plant ran on its own timer: it published states while the mixer was between ticks too
    assert len(msgs[f'{NS}/plant/state']) > 0
