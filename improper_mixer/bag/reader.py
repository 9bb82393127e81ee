"""Read bags written by :mod:`improper_mixer.bag.writer` (or by ``ros2 bag record -s mcap``).

A bag is either a rosbag2 directory (``metadata.yaml`` + ``*.mcap``) or a bare ``.mcap`` file.
Finished files are read through their MCAP summary; unfinished ones (the writer was killed) are
scanned record by record up to the last complete record, so replay, info and report also work
on a crashed bag before :func:`improper_mixer.bag.writer.reindex` repairs it.
"""
from __future__ import annotations

import dataclasses
import io
import os
import pathlib
import struct
from typing import Any, Dict, Iterator, List, NamedTuple, Optional, Sequence, Tuple

import yaml
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import breakup_chunk

__all__ = [
    'RecordScanner', 'RecordedMessage', 'TopicInfo', 'BagInfo', 'resolve_bag', 'bag_info',
    'read_messages', 'match_topics', 'lock_holder', 'METADATA_FILE', 'RUN_METADATA',
    'ROSBAG2_METADATA', 'LOCK_FILE',
]

METADATA_FILE = 'metadata.yaml'
RUN_METADATA = 'improper_mixer.run'
ROSBAG2_METADATA = 'rosbag2'
MAGIC = b'\x89MCAP0\r\n'
_FOOTER_LENGTH = 37  # opcode, length, summary_start, summary_offset_start, crc, closing magic


class RecordScanner:
    """Iterate the data-section records of one MCAP file, tolerating a truncated end.

    Yields :class:`mcap.records.Header`, ``Schema``, ``Channel``, ``Message`` (chunks are opened)
    and ``Metadata`` in file order. Iteration ends at the ``DataEnd``/``Footer`` record or,
    for a file whose writer died, at the first incomplete record; :attr:`truncated` tells which.

    Parameters
    ----------
    path : path
        An ``.mcap`` file.

    skip_corrupt : bool
        Instead of raising on a corrupt record or chunk (CRC mismatch, undecodable
        compression), note it in :attr:`corrupt` and go on with the next record.

    Raises
    ------
    ValueError
        The file is not MCAP, or a *complete* record cannot be decoded (corruption rather than
        truncation; the offset is in the message), unless ``skip_corrupt``.
    """

    _READERS = {Opcode.HEADER: Header.read, Opcode.SCHEMA: Schema.read,
                Opcode.CHANNEL: Channel.read, Opcode.METADATA: Metadata.read,
                Opcode.CHUNK: Chunk.read, Opcode.FOOTER: Footer.read}

    def __init__(self, path, *, skip_corrupt: bool = False):
        self.path = pathlib.Path(path)
        self.truncated = False
        self.end_offset = 0
        self.skip_corrupt = skip_corrupt
        self.corrupt: List[str] = []
        self.header_seen = False

    def __iter__(self) -> Iterator[Any]:
        with open(self.path, 'rb') as stream:
            magic = stream.read(8)
            if magic != MAGIC:
                if not magic:
                    raise ValueError(f'{self.path} is empty (0 bytes): not an MCAP file')
                if MAGIC.startswith(magic):
                    raise ValueError(f'{self.path} is cut at {len(magic)} bytes, inside the '
                                     f'MCAP magic: nothing to recover')
                raise ValueError(f'{self.path} is not an MCAP file (bad magic)')
            while True:
                offset = stream.tell()
                head = stream.read(9)
                if len(head) < 9:
                    break
                opcode, length = struct.unpack('<BQ', head)
                body = stream.read(length)
                if len(body) < length:
                    break
                self.end_offset = stream.tell()
                if opcode in (Opcode.DATA_END, Opcode.FOOTER):
                    return
                try:
                    if opcode == Opcode.MESSAGE:
                        yield self._decode(offset, Message.read, body, length)
                    elif opcode in self._READERS:
                        record = self._decode(offset, self._READERS[opcode], body)
                        if isinstance(record, Chunk):
                            try:
                                inner = breakup_chunk(record, validate_crc=True)
                            except Exception as exc:
                                raise ValueError(f'{self.path}: chunk at byte {offset} is '
                                                 f'corrupt ({exc})') from None
                            yield from inner
                        else:
                            if isinstance(record, Header):
                                self.header_seen = True
                            yield record
                except ValueError as exc:
                    if not self.skip_corrupt:
                        raise
                    self.corrupt.append(str(exc))
        self.truncated = True

    def _decode(self, offset, read, body, *extra):
        try:
            return read(ReadDataStream(io.BytesIO(body)), *extra)
        except Exception as exc:
            raise ValueError(f'{self.path}: record at byte {offset} is corrupt ({exc})') from None


LOCK_FILE = '.recording.lock'


def lock_holder(directory) -> Optional[int]:
    """The pid of the process writing a bag directory (holding its lock), else None.

    A :class:`~improper_mixer.bag.writer.BagWriter` holds ``fcntl.flock`` on
    ``<directory>/.recording.lock`` (which holds its pid) while it is open; the kernel releases
    it when the process exits, also on SIGKILL, so a stale file of a killed writer is not held.
    """
    import fcntl
    path = pathlib.Path(directory) / LOCK_FILE
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            try:
                return int(os.read(fd, 32).decode().strip() or 0) or -1
            except ValueError:
                return -1
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)


def is_finished(path) -> bool:
    """Whether an MCAP file ends with a footer and the closing magic."""
    path = pathlib.Path(path)
    if path.stat().st_size < 8 + _FOOTER_LENGTH:
        return False
    with open(path, 'rb') as stream:
        stream.seek(-_FOOTER_LENGTH, io.SEEK_END)
        tail = stream.read(_FOOTER_LENGTH)
    return tail[-8:] == MAGIC and tail[0] == Opcode.FOOTER


def resolve_bag(path) -> Tuple[Optional[pathlib.Path], List[pathlib.Path]]:
    """The directory (``None`` for a bare file) and the ``.mcap`` files of a bag.

    Raises
    ------
    FileNotFoundError
        Missing path, or a directory without ``.mcap`` files.
    ValueError
        A file that is not ``.mcap``.
    """
    path = pathlib.Path(path)
    if not path.exists():
        raise FileNotFoundError(f'bag {path} does not exist')
    if path.is_file():
        if path.suffix != '.mcap':
            raise ValueError(f'{path} is not a bag directory or an .mcap file')
        return None, [path]
    files = []
    meta = path / METADATA_FILE
    if meta.is_file():
        try:
            info = yaml.safe_load(meta.read_text())['rosbag2_bagfile_information']
            files = [path / pathlib.PurePath(p).name for p in info['relative_file_paths']]
        except Exception:  # noqa: BLE001 - damaged metadata: fall back to the files present
            files = []
        if not files or not all(f.is_file() for f in files):
            files = []
    if not files:
        files = sorted(path.glob('*.mcap'))
    if not files:
        raise FileNotFoundError(f'no .mcap file in bag directory {path}')
    return path, files


class RecordedMessage(NamedTuple):
    """One message of a bag: CDR ``data`` as recorded."""

    topic: str
    type: str
    data: bytes
    log_time: int
    publish_time: int
    sequence: int


def _iter_file(path: pathlib.Path, topics: Optional[Sequence[str]]) -> Iterator[RecordedMessage]:
    wanted = None if topics is None else set(topics)
    if is_finished(path):
        with open(path, 'rb') as stream:
            reader = SeekingReader(stream, validate_crcs=True)
            messages = reader.iter_messages(
                topics=None if wanted is None else sorted(wanted), log_time_order=True)
            while True:
                try:
                    schema, channel, msg = next(messages)
                except StopIteration:
                    return
                except Exception as exc:  # noqa: BLE001 - zstd/lz4/CRC/record errors alike
                    raise ValueError(f'{path} is corrupt ({type(exc).__name__}: {exc}); '
                                     f'`improper-mixer-bag info` lists the damage') from None
                yield RecordedMessage(channel.topic, schema.name if schema else '',
                                      bytes(msg.data), msg.log_time, msg.publish_time,
                                      msg.sequence)
    schemas: Dict[int, Schema] = {}
    channels: Dict[int, Channel] = {}
    found = []
    for record in RecordScanner(path):
        if isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            channels[record.id] = record
        elif isinstance(record, Message):
            channel = channels.get(record.channel_id)
            if channel is None or (wanted is not None and channel.topic not in wanted):
                continue
            schema = schemas.get(channel.schema_id)
            found.append(RecordedMessage(channel.topic, schema.name if schema else '',
                                         bytes(record.data), record.log_time,
                                         record.publish_time, record.sequence))
    found.sort(key=lambda m: m.log_time)  # stable: file order among equal times
    yield from found


def read_messages(path, topics: Optional[Sequence[str]] = None) -> Iterator[RecordedMessage]:
    """Messages of a bag in log-time order (file order among equal times).

    Parameters
    ----------
    path : path
        Bag directory or ``.mcap`` file.
    topics : list of str, optional
        Exact topic names to keep (see :func:`match_topics` for suffixes).
    """
    _, files = resolve_bag(path)
    for file in files:
        yield from _iter_file(file, topics)


def match_topics(available: Sequence[str], wanted: Sequence[str]) -> List[str]:
    """Resolve names or suffixes (``mixer/probabilities``) against the recorded topic names.

    A name matches exactly (``/a/b``) or as a path suffix (``b``, ``a/b``); the result keeps the
    order of ``available``.

    Raises
    ------
    ValueError
        A wanted name matches no recorded topic (the message lists them).
    """
    chosen = []
    for name in wanted:
        name = name.strip()
        hits = [t for t in available if t == name or t.endswith('/' + name.lstrip('/'))]
        if not hits:
            raise ValueError(f'topic {name!r} is not in the bag; recorded topics: '
                             f'{", ".join(sorted(available)) or "(none)"}')
        chosen.extend(h for h in hits if h not in chosen)
    return [t for t in available if t in chosen]


@dataclasses.dataclass
class TopicInfo:
    """A recorded topic."""

    name: str
    type: str
    message_count: int
    serialization_format: str = 'cdr'
    offered_qos_profiles: List[Dict[str, Any]] = dataclasses.field(default_factory=list)
    type_description_hash: str = ''


@dataclasses.dataclass
class BagInfo:
    """What ``ros2 bag info`` shows, plus the run's custom data."""

    path: pathlib.Path
    files: List[pathlib.Path]
    size: int
    storage_id: str
    ros_distro: str
    start_ns: int
    end_ns: int
    message_count: int
    topics: List[TopicInfo]
    custom_data: Dict[str, str]
    finished: bool
    problems: List[str] = dataclasses.field(default_factory=list)

    @property
    def duration_ns(self) -> int:
        return self.end_ns - self.start_ns if self.message_count else 0


def _info_from_metadata(directory: pathlib.Path, files: List[pathlib.Path]) -> Optional[BagInfo]:
    try:
        meta = yaml.safe_load((directory / METADATA_FILE).read_text())
        meta = meta['rosbag2_bagfile_information']
        topics = [TopicInfo(t['topic_metadata']['name'], t['topic_metadata']['type'],
                            int(t['message_count']),
                            t['topic_metadata'].get('serialization_format', 'cdr'),
                            _qos_list(t['topic_metadata'].get('offered_qos_profiles', [])),
                            t['topic_metadata'].get('type_description_hash', ''))
                  for t in meta['topics_with_message_count']]
        start = int(meta['starting_time']['nanoseconds_since_epoch'])
        count = int(meta['message_count'])
        return BagInfo(directory, files, sum(f.stat().st_size for f in files),
                       meta['storage_identifier'], meta.get('ros_distro', '') or '',
                       start, start + int(meta['duration']['nanoseconds']), count, topics,
                       dict(meta.get('custom_data') or {}), all(is_finished(f) for f in files))
    except (OSError, KeyError, TypeError, ValueError, yaml.YAMLError):
        return None


def _qos_list(value) -> List[Dict[str, Any]]:
    if isinstance(value, str):
        value = yaml.safe_load(value) if value.strip() else []
    return list(value or [])


def _file_summary(file: pathlib.Path, verify: bool = False):
    """(schemas, channels, counts by channel id, start, end, metadata records, total,
    problems) of one file.

    Uses the MCAP summary of a finished file, else (or with ``verify``) scans every record,
    checking the chunks' CRCs; ``problems`` lists what is damaged (with ``verify``: a file that
    is not MCAP or corrupt records, counted as holding no message).
    """
    if is_finished(file) and not verify:
        try:
            with open(file, 'rb') as stream:
                reader = SeekingReader(stream)
                summary = reader.get_summary()
                if summary is not None and summary.statistics is not None:
                    stats = summary.statistics
                    return (summary.schemas, summary.channels,
                            dict(stats.channel_message_counts), stats.message_start_time,
                            stats.message_end_time, list(reader.iter_metadata()),
                            stats.message_count, [])
        except Exception:  # noqa: BLE001 - fall back to scanning
            pass
    schemas: Dict[int, Schema] = {}
    channels: Dict[int, Channel] = {}
    counts: Dict[int, int] = {}
    metadata = []
    start, end, total = None, None, 0
    scanner = RecordScanner(file, skip_corrupt=verify)
    try:
        for record in scanner:
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message) and record.channel_id in channels:
                counts[record.channel_id] = counts.get(record.channel_id, 0) + 1
                total += 1
                start = record.log_time if start is None else min(start, record.log_time)
                end = record.log_time if end is None else max(end, record.log_time)
            elif isinstance(record, Metadata):
                metadata.append(record)
    except ValueError as exc:  # not MCAP at all (bad magic): raised even with skip_corrupt
        if not verify:
            raise
        return {}, {}, {}, 0, 0, [], 0, [str(exc)]
    return schemas, channels, counts, start or 0, end or 0, metadata, total, scanner.corrupt


def _info_from_files(path: pathlib.Path, files: List[pathlib.Path],
                     verify: bool = False) -> BagInfo:
    topics: Dict[str, TopicInfo] = {}
    problems: List[str] = []
    custom: Dict[str, str] = {}
    distro = ''
    start, end, count = None, None, 0
    for file in files:
        schemas, channels, counts, f_start, f_end, metadata, total, bad = _file_summary(
            file, verify)
        problems += bad
        for cid, channel in sorted(channels.items()):
            schema = schemas.get(channel.schema_id)
            info = topics.setdefault(channel.topic, TopicInfo(
                channel.topic, schema.name if schema else '', 0, channel.message_encoding,
                _qos_list(channel.metadata.get('offered_qos_profiles', '')),
                channel.metadata.get('topic_type_hash', '')))
            info.message_count += counts.get(cid, 0)
        if total:
            count += total
            start = f_start if start is None else min(start, f_start)
            end = f_end if end is None else max(end, f_end)
        for record in metadata:
            if record.name == RUN_METADATA:
                custom.update(record.metadata)
            elif record.name == ROSBAG2_METADATA:
                try:
                    distro = yaml.safe_load(record.metadata['serialized_metadata'])['ros_distro']
                except Exception:  # noqa: BLE001 - optional
                    pass
    return BagInfo(path, files, sum(f.stat().st_size for f in files), 'mcap', distro or '',
                   start or 0, end or 0, count, list(topics.values()), custom,
                   all(is_finished(f) for f in files), problems)


def bag_info(path, *, from_files: bool = False, verify: bool = False) -> BagInfo:
    """Summary of a bag: from ``metadata.yaml`` for a directory, else by reading the MCAP.

    Parameters
    ----------
    path : path
        Bag directory or ``.mcap`` file.
    from_files : bool
        Ignore ``metadata.yaml`` and count what the MCAP files really hold.
    verify : bool
        With ``from_files``: read every record and chunk (CRCs checked) instead of trusting a
        finished file's summary; damage goes into :attr:`BagInfo.problems` instead of raising.
    """
    directory, files = resolve_bag(path)
    if directory is not None and not from_files:
        info = _info_from_metadata(directory, files)
        if info is not None:
            return info
    return _info_from_files(directory or pathlib.Path(path), files, verify)
