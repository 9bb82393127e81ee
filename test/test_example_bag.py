"""The example bag kept in bags/ (a short queues-lqf demo run) reads back with the independent
reader rosbags, and it shows the mixer doing its job: every forwarded command is the selected
controller's command for that tick."""
from __future__ import annotations

import pathlib

from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore

BAG = pathlib.Path(__file__).resolve().parents[1] / 'bags' / 'example-queues-lqf'


def _messages():
    store = get_typestore(Stores.ROS2_JAZZY)
    out = {}
    with Reader(BAG) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
        for conn, t, raw in reader.messages():
            out.setdefault(conn.topic, []).append(store.deserialize_cdr(raw, conn.msgtype))
    return counts, out


def test_example_bag_reads_back_completely():
    counts, msgs = _messages()
    assert counts and all(counts[t] == len(msgs.get(t, [])) for t in counts)
    ns = '/queues_lqf'
    assert len(msgs[f'{ns}/mixer/selected']) == len(msgs[f'{ns}/plant/command']) == len(msgs[f'{ns}/plant/reward'])
    assert len(msgs[f'{ns}/mixer/probabilities']) >= 2


def test_example_bag_forwarded_commands_are_the_selected_ones():
    _, msgs = _messages()
    ns = '/queues_lqf'

    def key(m):
        return m.header.stamp.sec * 10 ** 9 + m.header.stamp.nanosec

    by_controller = {name: {key(m): list(m.position) for m in msgs[f'{ns}/{name}/command']}
                     for name in ('always_q1', 'always_q2', 'lqf')}
    forwarded = {key(m): list(m.position) for m in msgs[f'{ns}/plant/command']}
    for sel in msgs[f'{ns}/mixer/selected']:
        stamp = key(sel)
        assert forwarded[stamp] == by_controller[sel.name[0]][stamp]


def test_example_bag_schemas_name_dependencies_as_rosbag2_does():
    """``MSG: std_msgs/Header``, not ``MSG: std_msgs/msg/Header`` (Foxglove matches exactly)."""
    from mcap.reader import make_reader

    from improper_mixer.bag.writer import message_definition, upgrade_definition

    (mcap,) = BAG.glob('*.mcap')
    with open(mcap, 'rb') as stream:
        schemas = make_reader(stream).get_summary().schemas.values()
    heads = []
    for schema in schemas:
        text = schema.data.decode()
        assert upgrade_definition(text, schema.name) == text
        assert text == message_definition(schema.name)  # what the writer writes today
        heads += [line for line in text.splitlines() if line.startswith('MSG: ')]
    assert 'MSG: std_msgs/Header' in heads and 'MSG: builtin_interfaces/Time' in heads
    assert not [h for h in heads if '/msg/' in h]
