"""Bags that lose data, and the commands that must refuse or say so (issue 12, point 7).

(a) a bag being recorded is locked: reindex (or a second writer) refuses it; (c) reindex of a
file cut inside its header, or of a file that is not MCAP, fails with one line and writes
nothing; (d) ``info`` shows the files' true counts next to what ``metadata.yaml`` claims, and
``info``/``report``/``replay`` name corrupt chunks instead of dying in a decompressor.
"""
from __future__ import annotations

import os
import pathlib
import shutil
import signal
import struct
import subprocess

import pytest

from test_bag_common import (metadata_count, process_log, read_metadata,  # noqa: F401
                             start_process, stop_process, wait_for, write_sample_bag)

from improper_mixer.bag.reader import LOCK_FILE, MAGIC, lock_holder, read_messages

CHUNK = 0x06


def _bag_cli(install_exe, *args, timeout=60):
    return subprocess.run([install_exe('improper-mixer-bag'), *map(str, args)],
                          capture_output=True, text=True, timeout=timeout)


def _one_line_error(out, code=2):
    assert out.returncode == code, (out.returncode, out.stdout, out.stderr)
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and 'Traceback' not in out.stderr, out.stderr
    return lines[0]


def _files(directory):
    return sorted(p.name for p in pathlib.Path(directory).iterdir())


# ------------------------------------------------------------------- (a) live bags are locked
def test_reindex_refuses_a_bag_being_recorded(tmp_path, ros_domain, install_exe):
    bag = tmp_path / 'live'
    proc = start_process([install_exe('recorder'), '--ros-args', '-p', f'bag:={bag}',
                          '-p', 'topics:=[chatter]', '-p', 'types:=[std_msgs/msg/String]'],
                         tmp_path / 'recorder.log')
    try:
        wait_for(lambda: metadata_count(bag) == 0, 20, 'the recorder to open its bag')
        assert lock_holder(bag) == proc.pid
        mcap = next(bag.glob('*.mcap'))
        inode = mcap.stat().st_ino
        line = _one_line_error(_bag_cli(install_exe, 'reindex', bag))
        assert f'being written by process {proc.pid}' in line, line
        assert mcap.stat().st_ino == inode and not list(bag.glob('*.reindex'))
        info = _bag_cli(install_exe, 'info', bag)
        assert info.returncode == 0 and f'being recorded by process {proc.pid}' in info.stdout
        second = subprocess.run([install_exe('recorder'), '--ros-args', '-p', f'bag:={bag}',
                                 '-p', 'topics:=[chatter]'], capture_output=True, text=True,
                                timeout=30)
        assert second.returncode == 2 and 'being written by process' in second.stderr, second
        assert proc.poll() is None
    finally:
        code = stop_process(proc, signal.SIGINT)
    assert code == 0, process_log(proc)
    assert lock_holder(bag) is None and not (bag / LOCK_FILE).exists()
    out = _bag_cli(install_exe, 'reindex', bag)
    assert out.returncode == 0, out.stderr


def test_the_lock_refuses_a_second_writer_and_dies_with_its_holder(tmp_path):
    from improper_mixer.bag.writer import BagBusyError, BagWriter, reindex
    bag = tmp_path / 'b'
    writer = BagWriter(bag)
    try:
        with pytest.raises(BagBusyError, match=f'being written by process {os.getpid()}'):
            reindex(bag)
        with pytest.raises(BagBusyError, match='stop it before writing another bag'):
            BagWriter(bag)
    finally:
        writer.close()
    assert reindex(bag)['message_count'] == 0
    # a killed holder: the kernel releases its flock, the stale file does not block
    child = subprocess.Popen(['python', '-c', (
        'import sys, time; from improper_mixer.bag.writer import BagWriter; '
        'w = BagWriter(sys.argv[1]); print("open", flush=True); time.sleep(60)'),
        str(tmp_path / 'k')], stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == 'open'
        assert lock_holder(tmp_path / 'k') == child.pid
    finally:
        os.kill(child.pid, signal.SIGKILL)
        child.wait(10)
    assert (tmp_path / 'k' / LOCK_FILE).exists() and lock_holder(tmp_path / 'k') is None
    reindex(tmp_path / 'k')
    assert not (tmp_path / 'k' / LOCK_FILE).exists()


# ------------------------------------------------------------ (c) reindex of cut/foreign files
@pytest.mark.parametrize('cut', [0, 4, 8, 9, 20, 40])
def test_reindex_of_a_file_cut_inside_its_header_fails_and_writes_nothing(
        tmp_path, install_exe, cut):
    whole = tmp_path / 'whole'
    write_sample_bag(whole)
    bag = tmp_path / 'cut'
    bag.mkdir()
    data = (whole / 'whole_0.mcap').read_bytes()[:cut]
    (bag / 'cut_0.mcap').write_bytes(data)
    before = _files(bag)
    line = _one_line_error(_bag_cli(install_exe, 'reindex', bag))
    assert 'cut_0.mcap' in line and ('nothing to recover' in line or 'empty' in line), line
    assert _files(bag) == before  # no .reindex, no metadata.yaml, no lock file
    assert (bag / 'cut_0.mcap').read_bytes() == data


def test_reindex_of_a_foreign_file_fails_and_writes_nothing(tmp_path, install_exe):
    bag = tmp_path / 'text'
    bag.mkdir()
    (bag / 'text_0.mcap').write_text('rosbag2_bagfile_information: {}\n' * 10)
    line = _one_line_error(_bag_cli(install_exe, 'reindex', bag))
    assert 'not an MCAP file' in line, line
    assert _files(bag) == ['text_0.mcap']
    (tmp_path / 'notes.txt').write_text('hello')
    line = _one_line_error(_bag_cli(install_exe, 'reindex', tmp_path / 'notes.txt'))
    assert 'is not a bag directory' in line, line


def test_reindex_of_a_file_cut_after_its_header_gives_a_valid_empty_bag(tmp_path, install_exe):
    whole = tmp_path / 'whole'
    write_sample_bag(whole)
    data = (whole / 'whole_0.mcap').read_bytes()
    header_end = 8 + 9 + struct.unpack('<Q', data[9:17])[0]
    bag = tmp_path / 'short'
    bag.mkdir()
    (bag / 'short_0.mcap').write_bytes(data[:header_end + 3])
    out = _bag_cli(install_exe, 'reindex', bag)
    assert out.returncode == 0 and '0 messages' in out.stdout, out.stderr
    fixed = (bag / 'short_0.mcap').read_bytes()
    assert fixed.startswith(MAGIC) and fixed.endswith(MAGIC)
    assert _files(bag) == ['metadata.yaml', 'short_0.mcap']


# ------------------------------------------------------------- (d) true counts, corrupt chunks
def test_info_shows_the_true_counts_of_an_empty_file(tmp_path, install_exe):
    bag = tmp_path / 'bag'
    sent = write_sample_bag(bag)
    (bag / 'bag_0.mcap').write_bytes(b'')  # metadata.yaml still claims every message
    out = _bag_cli(install_exe, 'info', bag)
    assert out.returncode == 1, out
    assert f'Messages:          0 (metadata.yaml says {len(sent)})' in out.stdout, out.stdout
    assert '| Count: 0 (metadata.yaml says 30) |' in out.stdout
    assert 'DAMAGED' in out.stdout and 'empty (0 bytes)' in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1


def test_info_shows_the_true_counts_of_a_lying_metadata(tmp_path, install_exe):
    import yaml
    bag = tmp_path / 'bag'
    sent = write_sample_bag(bag)
    path = bag / 'metadata.yaml'
    doc = yaml.safe_load(path.read_text())
    doc['rosbag2_bagfile_information']['message_count'] = 105837
    doc['rosbag2_bagfile_information']['topics_with_message_count'][0]['message_count'] = 999
    path.write_text(yaml.safe_dump(doc))
    out = _bag_cli(install_exe, 'info', bag)
    assert out.returncode == 0, out.stderr
    assert f'Messages:          {len(sent)} (metadata.yaml says 105837)' in out.stdout
    assert '| Count: 30 (metadata.yaml says 999) |' in out.stdout
    assert sum('| Count: 30 |' in line for line in out.stdout.splitlines()) == 6
    assert 'metadata.yaml differs' in out.stdout


def _corrupt_first_chunk(mcap):
    data = bytearray(pathlib.Path(mcap).read_bytes())
    pos = 8
    while pos < len(data):
        opcode, length = struct.unpack_from('<BQ', data, pos)
        if opcode == CHUNK:
            middle = pos + 9 + length // 2
            data[middle:middle + 8] = bytes(b ^ 0x5A for b in data[middle:middle + 8])
            pathlib.Path(mcap).write_bytes(bytes(data))
            return pos
        pos += 9 + length
    raise AssertionError('no chunk')


@pytest.mark.parametrize('compression', ['zstd', 'none'])
def test_corrupt_chunks_are_named_by_info_report_and_replay(
        tmp_path, ros_domain, install_exe, compression):
    bag = tmp_path / 'bag'
    write_sample_bag(bag, compression=compression)
    offset = _corrupt_first_chunk(bag / 'bag_0.mcap')
    out = _bag_cli(install_exe, 'info', bag)
    assert out.returncode == 1 and f'chunk at byte {offset} is corrupt' in out.stdout, out
    line = _one_line_error(out, 1)
    assert 'damaged' in line and f'chunk at byte {offset}' in line
    line = _one_line_error(_bag_cli(install_exe, 'report', bag, '--out', tmp_path / 'r'))
    assert 'damaged' in line and f'chunk at byte {offset}' in line, line
    line = _one_line_error(subprocess.run(
        [install_exe('replay'), str(bag), '--rate', '0'], capture_output=True, text=True,
        timeout=60))
    assert 'damaged' in line and f'chunk at byte {offset}' in line, line
    line = _one_line_error(_bag_cli(install_exe, 'reindex', bag))
    assert f'chunk at byte {offset} is corrupt' in line
    assert _files(bag) == ['bag_0.mcap', 'metadata.yaml']


def test_reading_a_corrupt_finished_file_raises_a_clear_value_error(tmp_path):
    bag = tmp_path / 'bag'
    write_sample_bag(bag)
    _corrupt_first_chunk(bag / 'bag_0.mcap')
    with pytest.raises(ValueError, match='is corrupt'):
        list(read_messages(bag))


def test_copy_of_a_bag_does_not_copy_its_lock(tmp_path):
    """A bag copied while recorded (shutil.copytree of a live directory) is not locked."""
    from improper_mixer.bag.writer import BagWriter
    live = tmp_path / 'live'
    writer = BagWriter(live)
    try:
        shutil.copytree(live, tmp_path / 'copy')
        assert lock_holder(live) == os.getpid() and lock_holder(tmp_path / 'copy') is None
    finally:
        writer.close()


@pytest.mark.parametrize('which', [0, 2])
def test_reindex_salvage_keeps_every_intact_chunk(tmp_path, install_exe, which):
    """``reindex --salvage``: the corrupt chunk's messages are dropped, every other one kept
    (channels of the dropped first chunk come from the summary); the result reads cleanly."""
    from rosbags.highlevel import AnyReader

    from improper_mixer.bag.reader import RecordScanner
    from improper_mixer.bag.writer import BagWriter, serialize
    from std_msgs.msg import String

    bag = tmp_path / 'bag'
    with BagWriter(bag, chunk_size=2048) as writer:
        writer.add_topic('/a', 'std_msgs/msg/String')
        for i in range(600):
            writer.write('/a', serialize(String(data=f'{i:05d}')), 10**9 + i)
    mcap = bag / 'bag_0.mcap'
    data = bytearray(mcap.read_bytes())
    chunks, pos = [], 8
    while pos + 9 <= len(data) - 8:  # records up to the closing magic
        opcode, length = struct.unpack_from('<BQ', data, pos)
        if opcode == CHUNK:
            chunks.append((pos, length))
        pos += 9 + length
    assert len(chunks) > 4
    start, length = chunks[which]
    scan = RecordScanner(mcap)
    before = [r.data for r in scan if hasattr(r, 'channel_id') and hasattr(r, 'sequence')]
    middle = start + 9 + length // 2
    data[middle:middle + 4] = bytes(b ^ 0xFF for b in data[middle:middle + 4])
    mcap.write_bytes(bytes(data))
    assert _bag_cli(install_exe, 'reindex', bag).returncode == 2  # refused without --salvage
    out = _bag_cli(install_exe, 'reindex', '--salvage', '--keep-original', bag)
    assert out.returncode == 0, out.stderr
    assert _bag_cli(install_exe, 'info', bag).returncode == 0
    with AnyReader([bag]) as reader:
        got = [raw for _, _, raw in reader.messages()]
    kept = set(got)
    assert 0 < len(before) - len(got) < len(before) // 4  # one chunk's worth lost
    assert kept <= set(before) and len(kept) == len(got)
    assert read_metadata(bag)['message_count'] == len(got)
    assert (bag / 'bag_0.mcap.orig').exists()
