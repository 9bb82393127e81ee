"""BagWriter, reader and reindex: rosbag2 layout checked with rosbags 0.11.9 and mcap."""
from __future__ import annotations

import hashlib
import pathlib
import shutil
import subprocess
import sys
import textwrap

import pytest
import yaml

from test_bag_common import (BASE_NS, graph, plain, read_metadata, sample_messages,  # noqa: F401
                             wait_for, write_sample_bag)

from improper_mixer.bag.reader import RecordScanner, bag_info, is_finished, read_messages
from improper_mixer.bag.writer import BagWriter, message_definition, qos_to_dicts, reindex


def _type_hashes(graph, types):
    """RIHS01 hashes of message types, as the middleware reports them for publishers."""
    from improper_mixer.ros_types import message_class
    node = graph.node('hash_probe')
    for i, name in enumerate(types):
        node.create_publisher(message_class(name), f'/hash_probe_{i}', 1)
    hashes = {}
    for i, name in enumerate(types):
        info = node.get_publishers_info_by_topic(f'/hash_probe_{i}')
        hashes[name] = str(info[0].topic_type_hash)
    return hashes


def test_roundtrip_rosbags_directory_and_bare_mcap(tmp_path, graph):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rclpy.serialization import deserialize_message
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    from improper_mixer.ros_types import message_class

    types = sorted({m[1] for m in sample_messages()})
    hashes = _type_hashes(graph, types)
    assert all(h.startswith('RIHS01_') for h in hashes.values())
    bag = tmp_path / 'run1'
    sent = write_sample_bag(bag, metadata={'seed': 7, 'scenario': 'queues_equal',
                                           'learner': {'estimator': 'paper'}},
                            type_hashes=hashes, chunk_size=4096)
    mcap_path = bag / 'run1_0.mcap'
    assert mcap_path.is_file() and is_finished(mcap_path)

    # metadata.yaml: counts, duration, start, topics, QoS, custom data
    meta = read_metadata(bag)
    assert meta['version'] == 9 and meta['storage_identifier'] == 'mcap'
    assert meta['message_count'] == len(sent)
    times = [m[3] for m in sent]
    assert meta['starting_time']['nanoseconds_since_epoch'] == min(times)
    assert meta['duration']['nanoseconds'] == max(times) - min(times)
    assert meta['relative_file_paths'] == ['run1_0.mcap']
    assert meta['files'][0]['message_count'] == len(sent)
    assert meta['custom_data'] == {'seed': '7', 'scenario': 'queues_equal',
                                   'learner': '{"estimator": "paper"}'}
    counts = {t['topic_metadata']['name']: t['message_count']
              for t in meta['topics_with_message_count']}
    assert counts == {topic: sum(1 for m in sent if m[0] == topic) for topic in counts}
    assert set(counts) == {m[0] for m in sent}
    latched = next(t for t in meta['topics_with_message_count']
                   if t['topic_metadata']['name'].endswith('mixer/probabilities'))
    assert latched['topic_metadata']['offered_qos_profiles'][0]['durability'] == 'transient_local'
    assert latched['topic_metadata']['offered_qos_profiles'][0]['depth'] == 1

    # MCAP side: profile, schemas, channel QoS identical to metadata.yaml, metadata records
    with open(mcap_path, 'rb') as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == 'ros2'
        summary = reader.get_summary()
        assert summary.statistics.message_count == len(sent)
        yaml_qos = {t['topic_metadata']['name']: t['topic_metadata']['offered_qos_profiles']
                    for t in meta['topics_with_message_count']}
        for channel in summary.channels.values():
            schema = summary.schemas[channel.schema_id]
            assert channel.message_encoding == 'cdr' and schema.encoding == 'ros2msg'
            assert schema.data.decode() == message_definition(schema.name)
            assert yaml.safe_load(channel.metadata['offered_qos_profiles']) == \
                yaml_qos[channel.topic]
            assert channel.metadata['topic_type_hash'] == hashes[schema.name]
        records = {m.name: m.metadata for m in reader.iter_metadata()}
        assert records['improper_mixer.run'] == meta['custom_data']
        assert yaml.safe_load(records['rosbag2']['serialized_metadata'])['message_count'] == \
            len(sent)
        # schema-driven decoding (mcap_ros2 builds decoders from our definition text)
        decoded = [(c.topic, plain(d, m[2]))
                   for (_, c, _, d), m in zip(reader.iter_decoded_messages(), sent)]
    assert decoded == [(m[0], plain(m[2])) for m in sent]

    # rosbags: directory reader, AnyReader on the directory and on the bare .mcap
    typestore = get_typestore(Stores.ROS2_JAZZY)
    with Reader(bag) as reader:
        assert reader.message_count == len(sent)
        assert {c.topic: c.msgcount for c in reader.connections} == counts
        qos = {c.topic: c.ext.offered_qos_profiles for c in reader.connections}
        assert qos['/queues_equal/mixer/probabilities'][0].depth == 1
        rows = [(c.topic, t, raw) for c, t, raw in reader.messages()]
    assert len(rows) == len(sent)
    assert [(r[0], r[1]) for r in rows] == [(m[0], m[3]) for m in sent]
    for (topic, _, raw), (_, type_name, msg, _) in zip(rows, sent):
        assert plain(typestore.deserialize_cdr(raw, type_name), msg) == plain(msg)
        assert plain(deserialize_message(raw, message_class(type_name))) == plain(msg)
    for target in (bag, mcap_path):
        with AnyReader([target]) as reader:  # also checks each RIHS01 hash against the schema
            got = [(c.topic, plain(reader.deserialize(raw, c.msgtype), m[2]))
                   for (c, _, raw), m in zip(reader.messages(), sent)]
            assert reader.message_count == len(sent)
        assert got == [(m[0], plain(m[2])) for m in sent]


def test_serialize_gives_the_wire_bytes(graph):
    """serialize() == what a raw subscription receives (in-process delivery leaves out the
    final padding to a multiple of 4, which another process receives: see test_bag_replay);
    serialize_message adds garbage that rosbags rejects."""
    from rclpy.qos import QoSProfile
    from rclpy.serialization import deserialize_message, serialize_message
    from rosbags.serde import SerdeError
    from rosbags.typesys import Stores, get_typestore

    from improper_mixer.ros_types import message_class
    from improper_mixer.bag.writer import serialize

    sent = sample_messages()[:7] + [m for m in sample_messages() if m[1].endswith('JointState')]
    node = graph.node('wire_probe')
    received = {}
    pubs = {}
    for i, (topic, type_name, _, _) in enumerate(sent):
        if type_name not in pubs:
            name = f'/wire_{len(pubs)}'
            received[type_name] = []
            node.create_subscription(message_class(type_name), name,
                                     received[type_name].append, QoSProfile(depth=100), raw=True)
            pubs[type_name] = node.create_publisher(message_class(type_name), name, 100)
    wait_for(lambda: all(p.get_subscription_count() for p in pubs.values()), 10, 'matching')
    for _, type_name, msg, _ in sent:
        pubs[type_name].publish(msg)
    wait_for(lambda: sum(map(len, received.values())) == len(sent), 10, 'all messages')
    order = {k: iter(v) for k, v in received.items()}
    typestore = get_typestore(Stores.ROS2_JAZZY)
    padded = 0
    for _, type_name, msg, _ in sent:
        wire = next(order[type_name])
        assert serialize(msg) == wire + bytes(-len(wire) % 4), type_name
        assert deserialize_message(serialize_message(msg), type(msg)) == msg
        if len(serialize_message(msg)) > len(wire):
            padded += 1
            with pytest.raises(SerdeError, match='size mismatch'):
                typestore.deserialize_cdr(serialize_message(msg), type_name)
    assert padded > 0  # JointState with empty velocity/effort: the rosbags trap exists


def test_message_definition_has_all_dependencies():
    text = message_definition('diagnostic_msgs/msg/DiagnosticArray')
    sections = text.split('\n' + '=' * 80 + '\n')
    heads = [s.split('\n', 1)[0] for s in sections[1:]]
    assert heads == ['MSG: diagnostic_msgs/DiagnosticStatus',
                     'MSG: diagnostic_msgs/KeyValue', 'MSG: std_msgs/Header',
                     'MSG: builtin_interfaces/Time']
    share = pathlib.Path(sys.prefix) / 'share'
    assert sections[0] == (share / 'diagnostic_msgs/msg/DiagnosticArray.msg').read_text()
    assert sections[4].split('\n', 1)[1] == (share / 'builtin_interfaces/msg/Time.msg').read_text()
    assert message_definition('sensor_msgs/JointState').count('MSG: ') == 2
    assert 'MSG:' not in message_definition('std_msgs/msg/String')
    with pytest.raises(ValueError, match='pkg/msg/Type'):
        message_definition('String')
    with pytest.raises(ValueError, match='no definition'):
        message_definition('nonexistent_msgs/msg/Thing')


def test_dependency_names_follow_the_rosbag2_writer():
    """``MSG:`` names are the types as the fields write them; no package means the parent's."""
    from improper_mixer.bag.writer import dependency_name, upgrade_definition
    assert dependency_name('std_msgs/Header', 'sensor_msgs') == 'std_msgs/Header'
    assert dependency_name('Header', 'std_msgs') == 'std_msgs/Header'
    assert dependency_name('MultiArrayLayout', 'std_msgs') == 'std_msgs/MultiArrayLayout'
    assert dependency_name('builtin_interfaces/Time', 'std_msgs') == 'builtin_interfaces/Time'
    heads = [line for line in message_definition('std_msgs/msg/Float64MultiArray').splitlines()
             if line.startswith('MSG: ')]
    assert heads == ['MSG: std_msgs/MultiArrayLayout', 'MSG: std_msgs/MultiArrayDimension']
    for type_name in ('sensor_msgs/msg/JointState', 'diagnostic_msgs/msg/DiagnosticArray',
                      'geometry_msgs/msg/WrenchStamped', 'rosgraph_msgs/msg/Clock'):
        text = message_definition(type_name)
        heads = [line[5:] for line in text.splitlines() if line.startswith('MSG: ')]
        assert heads and not any('/msg/' in h for h in heads), heads
        # a bag of the old writer (MSG: pkg/msg/Type) is upgraded to exactly the new text
        old = text
        for head in heads:
            pkg, typ = head.split('/')
            old = old.replace(f'MSG: {head}\n', f'MSG: {pkg}/msg/{typ}\n')
        assert old != text and upgrade_definition(old, type_name) == text
        assert upgrade_definition(text, type_name) == text
    assert upgrade_definition('string data\n', 'std_msgs/msg/String') == 'string data\n'


@pytest.mark.parametrize('compression', ['zstd', 'lz4', 'none'])
def test_compressions_read_by_rosbags(tmp_path, compression):
    from rosbags.highlevel import AnyReader
    sent = write_sample_bag(tmp_path / 'b', compression=compression, chunk_size=2048)
    with AnyReader([tmp_path / 'b']) as reader:
        got = [plain(reader.deserialize(raw, c.msgtype), m[2])
               for (c, _, raw), m in zip(reader.messages(), sent)]
    assert got == [plain(m[2]) for m in sent]


def test_metadata_yaml_written_at_open_sync_and_close(tmp_path):
    from rclpy.serialization import serialize_message
    from std_msgs.msg import String
    bag = tmp_path / 'life'
    writer = BagWriter(bag, metadata={'seed': 1}, sync_interval=float('inf'))
    meta = read_metadata(bag)
    assert meta['message_count'] == 0 and meta['custom_data'] == {'seed': '1'}
    writer.add_topic('/a', 'std_msgs/msg/String')
    for i in range(10):
        writer.write('/a', serialize_message(String(data=str(i))), BASE_NS + i)
    assert read_metadata(bag)['message_count'] == 0  # not synced yet
    assert writer.durable_message_count == 0
    writer.sync()
    meta = read_metadata(bag)
    assert meta['message_count'] == 10 and writer.durable_message_count == 10
    assert meta['duration']['nanoseconds'] == 9
    assert meta['topics_with_message_count'][0]['topic_metadata']['offered_qos_profiles'] == []
    assert not (bag / 'metadata.yaml.tmp').exists()
    writer.write('/a', serialize_message(String(data='last')), BASE_NS + 100)
    writer.close()
    writer.close()  # idempotent
    meta = read_metadata(bag)
    assert meta['message_count'] == 11 and meta['duration']['nanoseconds'] == 100
    info = bag_info(bag, from_files=True)
    assert info.finished and info.message_count == 11 and info.custom_data == {'seed': '1'}


def test_qos_dicts_match_rosbag2_v9():
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    (d,) = qos_to_dicts(QoSProfile(depth=7, reliability=ReliabilityPolicy.BEST_EFFORT,
                                   durability=DurabilityPolicy.TRANSIENT_LOCAL))
    assert d == {'history': 'keep_last', 'depth': 7, 'reliability': 'best_effort',
                 'durability': 'transient_local', 'deadline': {'sec': 0, 'nsec': 0},
                 'lifespan': {'sec': 0, 'nsec': 0}, 'liveliness': 'system_default',
                 'liveliness_lease_duration': {'sec': 0, 'nsec': 0},
                 'avoid_ros_namespace_conventions': False}
    assert qos_to_dicts(None) == [] and len(qos_to_dicts([d, d])) == 2


def test_bad_input_gives_clear_errors(tmp_path):
    from rclpy.serialization import serialize_message
    from std_msgs.msg import String
    with pytest.raises(ValueError, match='compression'):
        BagWriter(tmp_path / 'c', compression='bz2')
    writer = BagWriter(tmp_path / 'x')
    with pytest.raises(ValueError, match='absolute'):
        writer.add_topic('relative', 'std_msgs/msg/String')
    with pytest.raises(ValueError, match='not found|no definition'):
        writer.add_topic('/t', 'nope_msgs/msg/Nothing')
    writer.add_topic('/t', 'std_msgs/msg/String')
    writer.add_topic('/t', 'std_msgs/String')  # same type again: fine
    with pytest.raises(ValueError, match='already recorded'):
        writer.add_topic('/t', 'std_msgs/msg/Float64')
    with pytest.raises(ValueError, match="unknown topic '/u'"):
        writer.write('/u', b'', 1)
    writer.write('/t', serialize_message(String(data='x')), 1)
    writer.close()
    with pytest.raises(ValueError, match='closed'):
        writer.write('/t', b'', 2)
    with pytest.raises(FileExistsError):
        BagWriter(tmp_path / 'x')
    (tmp_path / 'file').write_text('')
    with pytest.raises(NotADirectoryError):
        BagWriter(tmp_path / 'file')
    with pytest.raises(FileNotFoundError):
        reindex(tmp_path / 'missing')
    (tmp_path / 'empty').mkdir()
    with pytest.raises(FileNotFoundError, match='no .mcap'):
        reindex(tmp_path / 'empty')
    (tmp_path / 'bogus').mkdir()
    (tmp_path / 'bogus' / 'bogus_0.mcap').write_bytes(b'not an mcap file at all' * 4)
    with pytest.raises(ValueError, match='not an MCAP'):
        reindex(tmp_path / 'bogus')
    with pytest.raises(FileNotFoundError):
        list(read_messages(tmp_path / 'missing'))


_CRASHING_WRITER = textwrap.dedent('''
    import sys, time
    from rclpy.serialization import serialize_message
    from std_msgs.msg import String
    from improper_mixer.bag.writer import BagWriter
    bag, synced, extra, chunk = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
    w = BagWriter(bag, chunk_size=chunk, sync_interval=float('inf'), metadata={'seed': 5})
    w.add_topic('/x', 'std_msgs/msg/String')
    for i in range(synced + extra):
        if i == synced and synced:
            w.sync()
        w.write('/x', serialize_message(String(data=f'msg {i}')), 1000 + i)
    print(w.durable_message_count, w.message_count, flush=True)
    time.sleep(60)
''')


def _crash_writer(bag, synced, extra, chunk):
    proc = subprocess.Popen([sys.executable, '-c', _CRASHING_WRITER, str(bag), str(synced),
                             str(extra), str(chunk)], stdout=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        durable, total = map(int, proc.stdout.readline().split())
    finally:
        proc.kill()  # SIGKILL: no summary, no footer, chunk in progress lost
        proc.wait(10)
        proc.stdout.close()
    return durable, total


@pytest.mark.parametrize('synced,extra,chunk', [(1000, 37, 1 << 20), (0, 700, 2000)])
def test_sigkill_then_reindex_recovers_complete_chunks(tmp_path, synced, extra, chunk):
    from mcap.reader import make_reader
    from rosbags.highlevel import AnyReader, AnyReaderError
    bag = tmp_path / 'crash'
    durable, total = _crash_writer(bag, synced, extra, chunk)
    assert total == synced + extra and 0 < durable < total
    mcap_path = bag / 'crash_0.mcap'
    assert not is_finished(mcap_path)
    # what the tools do with an unsummarised, unfinished file
    for target in (bag, mcap_path):
        with pytest.raises(AnyReaderError, match='magic'):
            with AnyReader([target]):
                pass
    with open(mcap_path, 'rb') as stream, pytest.raises(Exception):
        list(make_reader(stream).iter_messages())
    assert read_metadata(bag)['message_count'] == synced  # the last sync (0 = only at open)
    scanner = RecordScanner(mcap_path)
    assert sum(1 for r in scanner if type(r).__name__ == 'Message') == durable
    assert scanner.truncated
    assert [m.data for m in read_messages(bag)] == [m.data for m in read_messages(mcap_path)]
    assert bag_info(bag, from_files=True).message_count == durable

    doc = reindex(bag)
    assert doc['message_count'] == durable and is_finished(mcap_path)
    meta = read_metadata(bag)
    assert meta['message_count'] == durable and meta['custom_data'] == {'seed': '5'}
    assert meta['starting_time']['nanoseconds_since_epoch'] == 1000
    assert meta['duration']['nanoseconds'] == durable - 1
    assert meta['topics_with_message_count'][0]['topic_metadata']['type'] == \
        'std_msgs/msg/String'
    for target in (bag, mcap_path):
        with AnyReader([target]) as reader:
            got = [reader.deserialize(raw, c.msgtype).data for c, _, raw in reader.messages()]
        assert got == [f'msg {i}' for i in range(durable)]
    digest = hashlib.sha256(mcap_path.read_bytes()).hexdigest()
    assert reindex(bag)['message_count'] == durable  # finished now: only metadata rebuilt
    assert hashlib.sha256(mcap_path.read_bytes()).hexdigest() == digest


def test_reindex_keeps_original_on_request(tmp_path):
    bag = tmp_path / 'k'
    durable, _ = _crash_writer(bag, 10, 5, 1 << 20)
    original = (bag / 'k_0.mcap').read_bytes()
    reindex(bag, keep_original=True)
    assert (bag / 'k_0.mcap.unfinished').read_bytes() == original
    assert bag_info(bag).message_count == durable == 10


def test_unfinished_copy_is_readable_by_our_reader(tmp_path):
    """An open writer's files, copied, are what a crash leaves: replay/report can read them."""
    from rclpy.serialization import serialize_message
    from std_msgs.msg import String
    writer = BagWriter(tmp_path / 'live', sync_interval=float('inf'))
    writer.add_topic('/s', 'std_msgs/msg/String')
    for i in range(5):
        writer.write('/s', serialize_message(String(data=str(i))), 10 + i)
    writer.sync()
    copy = tmp_path / 'copy'
    shutil.copytree(tmp_path / 'live', copy)
    writer.close()
    assert [m.log_time for m in read_messages(copy / 'live_0.mcap')] == [10, 11, 12, 13, 14]
    assert not bag_info(copy).finished and bag_info(copy).message_count == 5


@pytest.mark.parametrize('compression', ['zstd', 'none'])
def test_fast_message_path_writes_what_mcap_writes(tmp_path, compression):
    """BagWriter's packed message records give the file mcap's own add_message gives, byte for
    byte: several channels, log times out of order, many chunks, and a sync mid-way."""
    from improper_mixer.bag.writer import BagWriter

    def write(directory, fast):
        bag = BagWriter(directory, chunk_size=4096, compression=compression,
                        metadata={'seed': 1}, sync_interval=float('inf'))
        assert bag._fast is not None  # mcap's internals are those the fast path knows
        if not fast:
            bag._fast = None
        bag.add_topic('/a', 'std_msgs/msg/String')
        bag.add_topic('/b', 'sensor_msgs/msg/JointState')
        for i in range(3000):
            topic = '/a' if i % 3 else '/b'
            t = BASE_NS + (i * 7919) % 5000 * 1000  # not monotonic
            bag.write(topic, bytes([i % 251]) * (i % 97), t, t - 5, sequence=i)
            if i == 1500:
                bag.sync()
        bag.close()
        return next(pathlib.Path(directory).glob('*.mcap')).read_bytes()

    fast, slow = write(tmp_path / 'f' / 'bag', True), write(tmp_path / 's' / 'bag', False)
    assert fast == slow and len(fast) > 10 * 4096
