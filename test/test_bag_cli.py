"""improper-mixer-bag info / report / reindex."""
from __future__ import annotations

import shutil
import subprocess

import numpy as np
import pytest

from test_bag_common import BASE_NS, read_metadata, write_sample_bag

from improper_mixer.bag import cli
from improper_mixer.bag.writer import BagWriter, serialize

PNG = b'\x89PNG\r\n\x1a\n'


def _mixer_bag(directory, probabilities, names=('lqr', 'pid', 'bang'), ns='/queues_equal',
               ticks_per_update=10, seed=4, scenario='queues_equal'):
    """A run as the mixer publishes it: probabilities, selected, progress (namespaced)."""
    from rclpy.qos import DurabilityPolicy, QoSProfile
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension

    rng = np.random.default_rng(seed)
    t = BASE_NS
    with BagWriter(directory, metadata={'scenario': scenario, 'seed': seed}) as bag:
        bag.add_topic(f'{ns}/mixer/probabilities', 'std_msgs/msg/Float64MultiArray',
                      QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL))
        bag.add_topic(f'{ns}/mixer/selected', 'sensor_msgs/msg/JointState', QoSProfile(depth=100))
        bag.add_topic(f'{ns}/mixer/progress', 'sensor_msgs/msg/JointState', QoSProfile(depth=100))
        for u, p in enumerate(probabilities):
            msg = Float64MultiArray(data=[float(x) for x in p])
            msg.layout.dim = [MultiArrayDimension(label=','.join(names), size=len(p),
                                                  stride=len(p))]
            bag.write_message(f'{ns}/mixer/probabilities', msg, t)
            for _ in range(ticks_per_update):
                t += 1_000_000
                k = int(rng.choice(len(p), p=np.asarray(p) / np.sum(p)))
                bag.write_message(f'{ns}/mixer/selected',
                                  JointState(name=[names[k]], position=[float(k)]), t)
            t += 1_000_000
            bag.write_message(f'{ns}/mixer/progress', JointState(
                name=['iteration', 'episode', 'mean_return', 'last_return'],
                position=[float(u), float(u), -10.0 + u, -9.0 + u]), t)


PROBS = np.array([[1 / 3, 1 / 3, 1 / 3], [0.30, 0.40, 0.30], [0.35, 0.45, 0.20],
                  [0.25, 0.60, 0.15], [0.20, 0.70, 0.10], [0.22, 0.70, 0.08]])


def test_info_prints_what_ros2_bag_info_prints(tmp_path, capsys, install_exe):
    sent = write_sample_bag(tmp_path / 'bag', metadata={'seed': 2})
    assert cli.main(['info', str(tmp_path / 'bag')]) == 0
    text = capsys.readouterr().out
    lines = text.splitlines()
    assert lines[1] == 'Files:             bag_0.mcap'
    assert 'Storage id:        mcap' in lines and 'ROS Distro:        jazzy' in lines
    span = max(m[3] for m in sent) - min(m[3] for m in sent)
    assert f'Duration:          {span // 10**9}.{span % 10**9:09d}s' in lines
    assert f'Messages:          {len(sent)}' in lines
    assert any(line.startswith('Start:             Nov 14 2023') for line in lines)
    assert lines[lines.index(next(x for x in lines if x.startswith('Topic information:')))] \
        .startswith('Topic information: Topic: /queues_equal/mixer/probabilities | Type: '
                    'std_msgs/msg/Float64MultiArray | Count: 30 | Serialization Format: cdr')
    assert sum('| Count: 30 |' in line for line in lines) == 7
    assert 'Run parameters:    seed=2' in lines
    # the installed command (what the venv wrapper runs) on the bare .mcap
    out = subprocess.run([install_exe('improper-mixer-bag'), 'info',
                          str(tmp_path / 'bag' / 'bag_0.mcap')],
                         capture_output=True, text=True, timeout=30)
    assert out.returncode == 0 and f'Messages:          {len(sent)}' in out.stdout, out.stderr
    assert cli.main(['info', str(tmp_path / 'none')]) == 2
    assert 'does not exist' in capsys.readouterr().err


def test_report_writes_plots_and_summary(tmp_path):
    bag = tmp_path / 'run'
    _mixer_bag(bag, PROBS)
    out = tmp_path / 'report'
    assert cli.main(['report', str(bag), '--out', str(out)]) == 0
    for name in ('probabilities.png', 'selected.png', 'returns.png', 'c_bar.png'):
        assert (out / name).read_bytes()[:8] == PNG, name
    summary = (out / 'summary.txt').read_text()
    assert 'updates: 6' in summary and 'ticks: 60' in summary and 'progress_messages: 6' in summary
    assert 'last_episode: 5' in summary
    assert 'final_probabilities: lqr=0.220000, pid=0.700000, bang=0.080000' in summary
    assert 'run.scenario: queues_equal' in summary and 'final_mean_return: -5' in summary
    c_t = np.minimum.accumulate(PROBS.min(axis=1))
    assert f'c_bar_final: {c_t[-1]:.6g}' in summary
    rows = (out / 'c_bar.csv').read_text().splitlines()
    assert rows[0] == 'update,c_bar,c_run' and len(rows) == 1 + len(PROBS)
    assert np.allclose([float(r.split(',')[1]) for r in rows[1:]], c_t)
    # support: min over lqr and pid only
    out2 = tmp_path / 'report2'
    assert cli.main(['report', str(bag), '--out', str(out2), '--support', 'lqr,pid']) == 0
    c_lp = np.minimum.accumulate(PROBS[:, :2].min(axis=1))
    assert f'c_bar_final: {c_lp[-1]:.6g}' in (out2 / 'summary.txt').read_text()
    assert cli.main(['report', str(bag), '--out', str(out2), '--support', 'nope']) == 2
    # default output directory next to the bag
    assert cli.main(['report', str(bag)]) == 0
    assert (tmp_path / 'run_report' / 'summary.txt').is_file()


def test_report_averages_c_t_over_runs(tmp_path):
    other = PROBS[:4] * np.array([1.0, 1.0, 0.5]) + np.array([0.0, 0.04, 0.0])
    _mixer_bag(tmp_path / 'a', PROBS)
    _mixer_bag(tmp_path / 'b', other, seed=5)
    out = tmp_path / 'both'
    assert cli.main(['report', str(tmp_path / 'a'), str(tmp_path / 'b'), '--out', str(out)]) == 0
    assert (out / 'a_probabilities.png').is_file() and (out / 'b_selected.png').is_file()
    c_a = cli.running_min_support(PROBS)
    c_b = cli.running_min_support(other)
    expected = np.concatenate([(c_a[:4] + c_b) / 2, c_a[4:]])
    rows = (out / 'c_bar.csv').read_text().splitlines()
    assert rows[0] == 'update,c_bar,c_a,c_b'
    assert np.allclose([float(r.split(',')[1]) for r in rows[1:]], expected)
    assert np.allclose(cli.c_bar([c_a, c_b]), expected)


def test_report_support_defaults_to_the_scenario_support(tmp_path):
    probs = np.array([[0.4, 0.4, 0.2], [0.3, 0.5, 0.2], [0.45, 0.5, 0.05], [0.5, 0.48, 0.02]])
    _mixer_bag(tmp_path / 'eq', probs, names=('always_q1', 'always_q2', 'lqf'),
               scenario='queues-equal')
    assert cli.main(['report', str(tmp_path / 'eq'), '--out', str(tmp_path / 'r')]) == 0
    summary = (tmp_path / 'r' / 'summary.txt').read_text()
    assert 'support: always_q1, always_q2 (scenario queues-equal)' in summary
    assert f'c_bar_final: {0.3:.6g}' in summary  # min over q1, q2 only, not lqf's 0.02
    _mixer_bag(tmp_path / 'x', probs, names=('always_q1', 'always_q2', 'lqf'), scenario='?')
    assert cli.main(['report', str(tmp_path / 'x'), '--out', str(tmp_path / 'r2')]) == 0
    summary = (tmp_path / 'r2' / 'summary.txt').read_text()
    assert 'support: always_q1, always_q2 (final probability > 0.05)' in summary


def test_report_on_a_bag_without_mixer_topics(tmp_path):
    write_sample_bag(tmp_path / 'plain')  # has mixer/probabilities but no selected/progress
    assert cli.main(['report', str(tmp_path / 'plain'), '--out', str(tmp_path / 'r')]) == 0
    summary = (tmp_path / 'r' / 'summary.txt').read_text()
    assert 'note: no mixer/selected topic recorded' in summary
    assert 'final_probabilities: lqr=' in summary


def test_reindex_command_and_info_of_an_unfinished_bag(tmp_path, capsys):
    from std_msgs.msg import String
    live = tmp_path / 'live'
    writer = BagWriter(live, sync_interval=float('inf'))
    writer.add_topic('/s', 'std_msgs/msg/String')
    for i in range(7):
        writer.write('/s', serialize(String(data=str(i))), BASE_NS + i)
    writer.sync()
    crashed = tmp_path / 'crashed'
    shutil.copytree(live, crashed)  # the state a SIGKILL leaves behind
    writer.close()
    (crashed / 'metadata.yaml').unlink()
    assert cli.main(['info', str(crashed)]) == 0
    assert 'unfinished MCAP' in capsys.readouterr().out
    assert cli.main(['reindex', str(crashed)]) == 0
    assert 'reindexed' in capsys.readouterr().out
    assert read_metadata(crashed)['message_count'] == 7
    from rosbags.highlevel import AnyReader
    with AnyReader([crashed]) as reader:
        assert [reader.deserialize(r, c.msgtype).data for c, _, r in reader.messages()] == \
            [str(i) for i in range(7)]
    assert cli.main(['reindex', str(tmp_path / 'missing')]) == 2


def test_running_min_support_and_c_bar():
    p = np.array([[0.5, 0.5], [0.2, 0.8], [0.4, 0.6], [0.1, 0.9]])
    assert cli.running_min_support(p).tolist() == [0.5, 0.2, 0.2, 0.1]
    assert cli.running_min_support(p, [1]).tolist() == [0.5, 0.5, 0.5, 0.5]
    assert cli.c_bar([np.array([0.4, 0.2]), np.array([0.2])]).tolist() == \
        pytest.approx([0.3, 0.2])
    assert len(cli.c_bar([])) == 0
