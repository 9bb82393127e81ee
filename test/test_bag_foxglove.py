"""Foxglove's own reader decodes our bags: a fresh recording, an upgraded old bag, the example.

The reader is ``../shared/tools/foxglove-read`` (Foxglove's TypeScript MCAP and ROS 2 stack,
CRCs validated), installed by ``scripts/setup.sh`` into ``build/foxglove-read``. It prints
``{"profile", "footer", "complete", "errors", "counts"}``; a bag Foxglove can open has
``errors: 0`` and the counts of ``metadata.yaml``. Without the tool in ``../shared`` the tests
are skipped; with it, a missing ``node`` or an uninstalled reader fails them.
"""
from __future__ import annotations

import json
import os
import pathlib
import shutil
import signal
import subprocess

import pytest

from test_bag_common import (graph, metadata_count, process_log, read_metadata,  # noqa: F401
                             sample_messages, start_process, stop_process, wait_for,
                             write_sample_bag)

ROOT = pathlib.Path(__file__).resolve().parents[1]
SOURCE = pathlib.Path(os.environ.get('FOXGLOVE_READ_SRC')
                      or ROOT.parent / 'shared' / 'tools' / 'foxglove-read')
READER = ROOT / 'build' / 'foxglove-read'
EXAMPLE = ROOT / 'bags' / 'example-queues-lqf'


@pytest.fixture(scope='module')
def foxglove():
    """A function running Foxglove's reader on an .mcap file; returns (exit code, JSON, stderr)."""
    if not SOURCE.is_dir():
        pytest.skip(f"Foxglove's reader is not available: {SOURCE} does not exist")
    node = shutil.which('node')
    if node is None:
        pytest.fail("node is not on PATH: Foxglove's reader needs Node.js (20)")
    if not (READER / 'node_modules').is_dir():
        npm = 'npm found' if shutil.which('npm') else 'npm is not on PATH'
        pytest.fail(f"{READER}/node_modules is missing ({npm}): run scripts/setup.sh, which "
                    f"copies {SOURCE} there and runs npm install")

    def run(mcap):
        out = subprocess.run([node, str(READER / 'read_bag.mjs'), str(mcap)],
                             capture_output=True, text=True, timeout=120)
        lines = out.stdout.strip().splitlines()
        return out.returncode, (json.loads(lines[-1]) if lines else None), out.stderr
    return run


def _counts(bag):
    meta = read_metadata(bag)
    return {t['topic_metadata']['name']: t['message_count']
            for t in meta['topics_with_message_count'] if t['message_count']}


def _assert_decodes(foxglove, bag):
    code, result, err = foxglove(next(pathlib.Path(bag).glob('*.mcap')))
    assert code == 0 and result is not None, err
    assert result['errors'] == 0 and result['footer'] and result['complete'], result
    assert result['profile'] == 'ros2'
    assert result['counts'] == _counts(bag), result
    return result


def test_foxglove_decodes_a_fresh_recording(tmp_path, graph, foxglove, install_exe):
    """The installed recorder records seven types (headers, nested arrays, diagnostics)."""
    from rclpy.qos import DurabilityPolicy, QoSProfile
    from rclpy.serialization import deserialize_message  # noqa: F401 - rclpy is importable

    messages = sample_messages()
    topics = sorted({(t, ty) for t, ty, _, _ in messages})
    node = graph.node('sample')
    qos = QoSProfile(depth=len(messages), durability=DurabilityPolicy.TRANSIENT_LOCAL)
    pubs = {t: node.create_publisher(type(m), t, qos) for t, _, m, _ in messages}
    bag = tmp_path / 'fresh'
    argv = [install_exe('recorder'), '--ros-args', '-p', f'bag:={bag}',
            '-p', f"topics:=[{','.join(t for t, _ in topics)}]",
            '-p', f"types:=[{','.join(ty for _, ty in topics)}]", '-p', 'sync_interval:=0.2']
    proc = start_process(argv, tmp_path / 'recorder.log')
    try:
        wait_for(lambda: all(p.get_subscription_count() for p in pubs.values()), 15,
                 'the recorder to subscribe')
        for topic, _, msg, _ in messages:
            pubs[topic].publish(msg)
        wait_for(lambda: metadata_count(bag) == len(messages), 15, 'every message recorded')
    finally:
        code = stop_process(proc, signal.SIGINT)
    assert code == 0, process_log(proc)
    result = _assert_decodes(foxglove, bag)
    assert sum(result['counts'].values()) == len(messages)
    assert len(result['counts']) == len(topics)


def test_foxglove_decodes_an_old_bag_after_reindex(tmp_path, foxglove, install_exe):
    """A bag whose schemas name dependencies ``MSG: pkg/msg/Type`` (the old writer) fails in
    Foxglove; ``improper-mixer-bag reindex`` upgrades it, keeping every message."""
    from improper_mixer.bag.reader import read_messages
    from improper_mixer.bag.writer import message_definition

    def old_definition(type_name):
        text = message_definition(type_name)
        lines = []
        for line in text.split('\n'):
            if line.startswith('MSG: '):
                pkg, typ = line[5:].split('/')
                line = f'MSG: {pkg}/msg/{typ}'
            lines.append(line)
        return '\n'.join(lines)

    from improper_mixer.bag.writer import BagWriter
    bag = tmp_path / 'old'
    messages = sample_messages()
    with BagWriter(bag, metadata={'seed': 5}) as writer:
        for topic, type_name, _, _ in messages:
            if topic not in writer.topics:
                writer.add_topic(topic, type_name, None, definition=old_definition(type_name))
        from improper_mixer.bag.writer import serialize
        for topic, _, msg, t in messages:
            writer.write(topic, serialize(msg), t, t - 7)
    mcap = next(bag.glob('*.mcap'))
    code, result, err = foxglove(mcap)
    assert code != 0 and "Expected 1 top level type definition for 'std_msgs/Header'" in err
    before = list(read_messages(bag))
    meta_before = read_metadata(bag)
    out = subprocess.run([install_exe('improper-mixer-bag'), 'reindex', str(bag)],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    _assert_decodes(foxglove, bag)
    assert list(read_messages(bag)) == before  # times, bytes, sequence: all kept
    from rosbags.highlevel import AnyReader
    with AnyReader([bag]) as reader:  # and the other independent reader still decodes it
        decoded = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages()]
    assert len(decoded) == len(messages)
    meta = read_metadata(bag)
    assert meta == meta_before
    assert not list(bag.glob('*.reindex'))


def test_foxglove_decodes_the_example_bag(foxglove):
    result = _assert_decodes(foxglove, EXAMPLE)
    assert sum(result['counts'].values()) == read_metadata(EXAMPLE)['message_count']


def test_foxglove_decodes_every_writer_compression(tmp_path, foxglove):
    for compression in ('zstd', 'lz4', 'none'):
        bag = tmp_path / compression
        write_sample_bag(bag, compression=compression)
        _assert_decodes(foxglove, bag)
