"""Write MCAP bags in the rosbag2 (version 9) directory layout.

A bag is a directory ``<dir>/`` holding ``metadata.yaml`` and ``<name>_0.mcap`` where ``name`` is
the directory's basename, as ``ros2 bag record -s mcap`` writes it:

* MCAP profile ``ros2``; one schema per type with encoding ``ros2msg`` whose text is the type's
  ``.msg`` file followed by every nested dependency, each after a line of 80 ``=`` and
  ``MSG: pkg/Type``, the type as the field writes it (what rosbag2's writer emits and
  Foxglove's parser requires, :func:`dependency_name`); message encoding ``cdr``: the
  payload of a raw subscription, or :func:`serialize` of a message (not the bare
  ``serialize_message`` buffer, see there).
* each channel carries the metadata ``offered_qos_profiles`` (a YAML list) and
  ``topic_type_hash``; ``metadata.yaml`` holds the *same* QoS list, because rosbags matches the
  two and silently yields no message when they differ.
* the run's parameters go into an MCAP metadata record named ``improper_mixer.run`` and into
  ``custom_data`` of ``metadata.yaml``; on close a ``rosbag2`` metadata record carries the final
  ``serialized_metadata`` as rosbag2 writes it.

Crash safety: ``metadata.yaml`` is written when the bag is opened (zero counts), rewritten
atomically (temporary file, fsync, rename) at every :meth:`BagWriter.sync` (at most every
``sync_interval`` seconds while writing) and on :meth:`BagWriter.close`. A sync finishes the
chunk in progress, so what ``metadata.yaml`` counts is always on disk. A killed writer leaves an
MCAP file without summary and footer, which rosbags refuses to open; :func:`reindex` reads
every complete chunk of it, rewrites a finished file and rebuilds ``metadata.yaml``.

While a :class:`BagWriter` is open it holds an ``flock`` on ``<dir>/.recording.lock``: a second
writer or :func:`reindex` on that directory refuses (:class:`BagBusyError`) instead of swapping
the file under it. The kernel drops the lock with its process, so a killed recorder's bag can be
reindexed at once.
"""
from __future__ import annotations

import json
import os
import pathlib
import struct
import sys
import threading
import time
from typing import Any, Dict, List, Mapping, Optional, Tuple

import yaml
from mcap.opcode import Opcode
from mcap.records import Channel, Header, Message, MessageIndex, Metadata, Schema
from mcap.writer import CompressionType, Writer

from .reader import (LOCK_FILE, METADATA_FILE, ROSBAG2_METADATA, RUN_METADATA, RecordScanner,
                     is_finished, lock_holder, resolve_bag)

__all__ = [
    'BagWriter', 'BagBusyError', 'reindex', 'serialize', 'message_definition', 'dependency_name',
    'upgrade_definition', 'qos_to_dicts',
    'metadata_document', 'DEFAULT_CHUNK_SIZE', 'RUN_METADATA', 'COMPRESSIONS',
]

DEFAULT_CHUNK_SIZE = 1024 * 1024
ROS_DISTRO = 'jazzy'
COMPRESSIONS = {'zstd': CompressionType.ZSTD, 'lz4': CompressionType.LZ4,
                'none': CompressionType.NONE}
_PRIMITIVES = frozenset({
    'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16', 'uint16', 'int32',
    'uint32', 'int64', 'uint64', 'string', 'wstring'})
_SEPARATOR = '=' * 80


# --------------------------------------------------------------------------- message definitions
def _normalize_type(name: str) -> Tuple[str, str]:
    parts = str(name).strip().split('/')
    if len(parts) == 2:
        parts = [parts[0], 'msg', parts[1]]
    if len(parts) != 3 or parts[1] != 'msg' or not all(parts):
        raise ValueError(f"message type must look like 'pkg/msg/Type', got {name!r}")
    return parts[0], parts[2]


def _msg_file(pkg: str, typ: str) -> pathlib.Path:
    candidates = []
    try:
        from ament_index_python.packages import get_package_share_directory
        candidates.append(pathlib.Path(get_package_share_directory(pkg)))
    except Exception:  # noqa: BLE001 - package not in the ament index: try the prefixes below
        pass
    prefixes = [p for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    prefixes += [os.environ.get('VIRTUAL_ENV', ''), sys.prefix]
    candidates += [pathlib.Path(p) / 'share' / pkg for p in prefixes if p]
    for share in candidates:
        path = share / 'msg' / f'{typ}.msg'
        if path.is_file():
            return path
    raise ValueError(f'no definition for message type {pkg}/msg/{typ}: {typ}.msg not found under '
                     f'share/{pkg}/msg of the ament prefixes (is the package installed?)')


def dependency_name(field_type: str, parent_package: str) -> str:
    """The name a schema gives a field's nested type, as rosbag2's writer does.

    rosbag2_cpp (``LocalMessageDefinitionSource``) heads each dependency with ``MSG: <name>``
    where ``<name>`` is the type exactly as the field writes it (``std_msgs/Header``), a type
    without a package taking the parent's (``Header`` inside ``std_msgs`` is
    ``std_msgs/Header``). Foxglove's parser (``@foxglove/rosmsg``) looks the fields' types up
    by these names exactly, so ``MSG: std_msgs/msg/Header`` leaves ``std_msgs/Header``
    undefined there.

    Parameters
    ----------
    field_type : str
        The field's type without array or bound suffix (``std_msgs/Header``, ``Header``).
    parent_package : str
        Package of the message that has the field.

    Returns
    -------
    str
        ``pkg/Type`` (or the field's own ``pkg/msg/Type`` when it writes one).
    """
    return field_type if '/' in field_type else f'{parent_package}/{field_type}'


def _type_key(name: str) -> Tuple[str, str]:
    """(package, type) of ``pkg/Type`` or ``pkg/msg/Type``: the identity of a message type."""
    parts = name.split('/')
    return parts[0], parts[-1]


def _field_types(text: str) -> List[str]:
    """Non-primitive field types of a ``.msg`` text, as the fields write them, in order."""
    out = []
    for line in text.splitlines():
        line = line.split('#', 1)[0].strip()
        if not line:
            continue
        field_type = line.split()[0]
        field_type = field_type.split('[', 1)[0].split('<=', 1)[0]
        if field_type in _PRIMITIVES:  # also every constant: constants are primitive
            continue
        if field_type not in out:
            out.append(field_type)
    return out


def _dependencies(text: str, pkg: str) -> List[str]:
    """Nested types of a ``.msg`` text, named by :func:`dependency_name`, sorted."""
    return sorted({dependency_name(t, pkg) for t in _field_types(text)})


def upgrade_definition(text: str, type_name: str) -> str:
    """A schema text with its ``MSG:`` lines named as rosbag2 names them.

    Bags written before :func:`dependency_name` named dependencies ``MSG: pkg/msg/Type``. Each
    ``MSG:`` line is renamed to the name the fields of the text use for that type (see
    :func:`dependency_name`), else to ``pkg/Type``; everything else is kept byte for byte.

    Parameters
    ----------
    text : str
        ``ros2msg`` schema text.
    type_name : str
        The schema's top-level type (``pkg/msg/Type``): the package of the first section.
    """
    marker = _SEPARATOR + '\nMSG: '
    sections = text.split('\n' + marker)
    packages = [_type_key(type_name)[0]]
    for section in sections[1:]:
        packages.append(_type_key(section.split('\n', 1)[0].strip())[0])
    written: Dict[Tuple[str, str], str] = {}
    for section, pkg in zip(sections, packages):
        body = section if section is sections[0] else section.partition('\n')[2]
        for field_type in _field_types(body):
            name = dependency_name(field_type, pkg)
            written.setdefault(_type_key(name), name)
    out = [sections[0]]
    for section in sections[1:]:
        head, newline, body = section.partition('\n')
        key = _type_key(head.strip())
        out.append(written.get(key, f'{key[0]}/{key[1]}') + newline + body)
    return ('\n' + marker).join(out)


def message_definition(type_name: str) -> str:
    """Full ``ros2msg`` schema text of a message type, with all nested dependencies.

    Parameters
    ----------
    type_name : str
        ``pkg/msg/Type`` (or ``pkg/Type``).

    Returns
    -------
    str
        The type's ``.msg`` text, then for each dependency (depth first, each once) a line of 80
        ``=``, a line ``MSG: pkg/Dep`` (named by :func:`dependency_name`) and the dependency's
        ``.msg`` text.

    Raises
    ------
    ValueError
        If the name is malformed or a ``.msg`` file cannot be found.
    """
    pkg, typ = _normalize_type(type_name)
    seen = {(pkg, typ)}

    def expand(dep_pkg: str, dep_type: str, depth: int) -> str:
        if depth > 50:
            raise ValueError(f'message definition of {type_name} nests too deeply')
        text = _msg_file(dep_pkg, dep_type).read_text()
        out = text
        for dep in _dependencies(text, dep_pkg):
            key = _type_key(dep)
            if key not in seen:
                seen.add(key)
                out += f'\n{_SEPARATOR}\nMSG: {dep}\n' + expand(key[0], key[1], depth + 1)
        return out

    return expand(pkg, typ, 0)


# ---------------------------------------------------------------------------- serialization
_CDR_SIZES = {'boolean': 1, 'octet': 1, 'char': 1, 'int8': 1, 'uint8': 1, 'int16': 2,
              'uint16': 2, 'int32': 4, 'uint32': 4, 'float': 4, 'int64': 8, 'uint64': 8,
              'double': 8}


def _align(pos: int, size: int, pads: list) -> int:
    aligned = -(-pos // size) * size
    if aligned > pos:
        pads.append((pos, aligned))
    return aligned


def _cdr_end(value, slot, pos: int, pads: list) -> int:
    """Offset after ``value`` (rosidl type ``slot``) serialized at ``pos`` in XCDR1."""
    from rosidl_parser import definition as d
    if isinstance(slot, d.BasicType):
        size = _CDR_SIZES[slot.typename]  # KeyError (long double) -> the caller falls back
        return _align(pos, size, pads) + size
    if isinstance(slot, d.AbstractString) and not isinstance(slot, d.AbstractWString):
        return _align(pos, 4, pads) + 4 + len(value.encode()) + 1
    if isinstance(slot, d.NamespacedType):
        return _cdr_struct_end(value, pos, pads)
    if isinstance(slot, d.Array):
        for item in value:
            pos = _cdr_end(item, slot.value_type, pos, pads)
        return pos
    if isinstance(slot, d.AbstractSequence):
        pos = _align(pos, 4, pads) + 4
        if isinstance(slot.value_type, d.BasicType) and len(value):
            size = _CDR_SIZES[slot.value_type.typename]
            return _align(pos, size, pads) + size * len(value)
        for item in value:
            pos = _cdr_end(item, slot.value_type, pos, pads)
        return pos
    raise KeyError(type(slot).__name__)


def _cdr_struct_end(msg, pos: int, pads: list) -> int:
    fields = list(msg.get_fields_and_field_types())
    if not fields:  # an empty message carries one placeholder byte
        return pos + 1
    for name, slot in zip(fields, type(msg).SLOT_TYPES):
        pos = _cdr_end(getattr(msg, name), slot, pos, pads)
    return pos


def serialize(msg) -> bytes:
    """CDR bytes of a message as a subscriber in another process receives them.

    ``rclpy.serialization.serialize_message`` returns a buffer of the middleware's *estimated*
    size whose alignment padding is uninitialised memory: for a JointState whose last
    sequences are empty it ends with a few bytes of garbage. rclpy and mcap_ros2 ignore them,
    rosbags rejects the message (``CDR message size mismatch``), and equal messages give
    different bytes. This computes the exact XCDR1 layout, zeroes the padding and ends the
    buffer at the next multiple of 4, exactly the payload a raw subscription in another process
    gets (and the recorder stores; in-process delivery omits the final padding). The result is
    kept only if it deserializes to an equal message, else (wstring, long double, NaN fields)
    the middleware's buffer is returned as is.
    """
    from rclpy.serialization import deserialize_message, serialize_message
    data = serialize_message(msg)
    pads: list = []
    try:
        exact = 4 + _cdr_struct_end(msg, 0, pads)
    except (KeyError, AttributeError, TypeError):
        return data
    if exact > len(data):
        return data
    out = bytearray(data[:exact]) + bytes(-exact % 4)
    out[2:4] = b'\x00\x00'  # encapsulation options
    for begin, end in pads:
        out[4 + begin:4 + end] = bytes(end - begin)
    out = bytes(out)
    try:
        if deserialize_message(out, type(msg)) == msg:
            return out
    except Exception:  # noqa: BLE001 - wrong layout: keep the middleware's buffer
        pass
    return data


# --------------------------------------------------------------------------------------- QoS
def _duration_dict(duration) -> Dict[str, int]:
    ns = int(getattr(duration, 'nanoseconds', duration))
    return {'sec': ns // 1_000_000_000, 'nsec': ns % 1_000_000_000}


def _policy(value) -> str:
    return value.name.lower() if hasattr(value, 'name') else str(value).lower()


def qos_to_dicts(qos) -> List[Dict[str, Any]]:
    """rosbag2 (version 9) ``offered_qos_profiles`` entries for one or several QoS profiles.

    Parameters
    ----------
    qos : rclpy.qos.QoSProfile, dict, list of those, or None
        Dicts are taken as already in the rosbag2 form; ``None`` gives ``[]``.

    Returns
    -------
    list of dict
        ``history, depth, reliability, durability, deadline, lifespan, liveliness,
        liveliness_lease_duration, avoid_ros_namespace_conventions`` with policy names in lower
        case (``keep_last``, ``reliable``, ``transient_local``, ...) and durations as
        ``{sec, nsec}``.
    """
    if qos is None:
        return []
    if isinstance(qos, (list, tuple)):
        return [d for q in qos for d in qos_to_dicts(q)]
    if isinstance(qos, Mapping):
        return [dict(qos)]
    return [{
        'history': _policy(qos.history),
        'depth': int(qos.depth),
        'reliability': _policy(qos.reliability),
        'durability': _policy(qos.durability),
        'deadline': _duration_dict(qos.deadline),
        'lifespan': _duration_dict(qos.lifespan),
        'liveliness': _policy(qos.liveliness),
        'liveliness_lease_duration': _duration_dict(qos.liveliness_lease_duration),
        'avoid_ros_namespace_conventions': bool(qos.avoid_ros_namespace_conventions),
    }]


def _dump_qos(dicts: List[Dict[str, Any]]) -> str:
    return yaml.safe_dump(dicts, sort_keys=False, default_flow_style=False) if dicts else '[]'


def _string_map(data: Optional[Mapping[str, Any]]) -> Dict[str, str]:
    out = {}
    for key, value in (data or {}).items():
        out[str(key)] = value if isinstance(value, str) else json.dumps(value, sort_keys=True)
    return out


# ------------------------------------------------------------------------------ metadata.yaml
def metadata_document(files: List[Tuple[str, int, int, int]], topics: List[Dict[str, Any]],
                      custom_data: Optional[Dict[str, str]] = None,
                      ros_distro: str = ROS_DISTRO) -> Dict[str, Any]:
    """The ``rosbag2_bagfile_information`` mapping (metadata version 9).

    Parameters
    ----------
    files : list of (relative_path, start_ns, end_ns, message_count)
    topics : list of dict
        ``name, type, offered_qos_profiles (list of dict), type_description_hash, message_count``.
    custom_data : dict of str, optional
    ros_distro : str

    Returns
    -------
    dict
        Ready for ``yaml.safe_dump({'rosbag2_bagfile_information': ...})``.
    """
    counted = [f for f in files if f[3]]
    start = min((f[1] for f in counted), default=0)
    end = max((f[2] for f in counted), default=0)
    return {
        'version': 9,
        'storage_identifier': 'mcap',
        'duration': {'nanoseconds': end - start},
        'starting_time': {'nanoseconds_since_epoch': start},
        'message_count': sum(f[3] for f in files),
        'topics_with_message_count': [{
            'topic_metadata': {
                'name': t['name'],
                'type': t['type'],
                'serialization_format': 'cdr',
                'offered_qos_profiles': list(t['offered_qos_profiles']),
                'type_description_hash': t.get('type_description_hash', ''),
            },
            'message_count': int(t['message_count']),
        } for t in topics],
        'compression_format': '',
        'compression_mode': '',
        'relative_file_paths': [f[0] for f in files],
        'files': [{
            'path': f[0],
            'starting_time': {'nanoseconds_since_epoch': f[1] if f[3] else 0},
            'duration': {'nanoseconds': (f[2] - f[1]) if f[3] else 0},
            'message_count': f[3],
        } for f in files],
        'custom_data': dict(custom_data or {}),
        'ros_distro': ros_distro,
    }


def _atomic_write(path: pathlib.Path, text: str) -> None:
    tmp = path.with_name(path.name + '.tmp')
    with open(tmp, 'w') as stream:
        stream.write(text)
        stream.flush()
        os.fsync(stream.fileno())
    os.replace(tmp, path)
    try:
        fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError:  # directories cannot be fsynced everywhere
        pass


def _write_metadata_yaml(directory: pathlib.Path, document: Dict[str, Any]) -> None:
    text = yaml.safe_dump({'rosbag2_bagfile_information': document}, sort_keys=False,
                          default_flow_style=False)
    _atomic_write(directory / METADATA_FILE, text)


# ----------------------------------------------------------------------------------- writer
class _Sink:
    """Unbuffered file the MCAP writer writes to; remembers that bytes reached the OS."""

    def __init__(self, path: pathlib.Path):
        self._file = open(path, 'xb', buffering=0)
        self._position = 0
        self.wrote = False

    def write(self, data) -> int:
        view = memoryview(data)
        while view:
            written = self._file.write(view)
            view = view[written:]
        self._position += len(data)
        self.wrote = True
        return len(data)

    def tell(self) -> int:
        return self._position

    def flush(self) -> None:
        pass

    def fileno(self) -> int:
        return self._file.fileno()

    def close(self) -> None:
        self._file.close()


_MESSAGE_HEAD = struct.Struct('<BQHIQQ')  # opcode, record length, channel, sequence, times


def _fast_path(writer: Writer):
    """(statistics, chunk builder, finalize-chunk, chunk size) of an mcap 1.6 writer with
    chunking, for :meth:`BagWriter._add_message`; None when its internals differ."""
    try:
        stats = writer._Writer__statistics
        chunk = writer._Writer__chunk_builder
        finalize = writer._Writer__finalize_chunk
        chunk_size = int(writer._Writer__chunk_size)
        buffer = chunk.record_writer._buffer
        fields = (stats.message_count, stats.message_start_time, stats.message_end_time,
                  stats.channel_message_counts, chunk.num_messages, chunk.message_start_time,
                  chunk.message_end_time, chunk.message_indices)
    except AttributeError:
        return None
    if chunk is None or not hasattr(buffer, 'tell') or len(fields) != 8:
        return None
    return stats, chunk, finalize, chunk_size


class BagBusyError(ValueError):
    """The bag directory is being written by another process (its lock is held)."""


class _BagLock:
    """Exclusive ``fcntl.flock`` on ``<bag>/.recording.lock`` for as long as a bag is written.

    A second writer (another recorder, :func:`reindex`) on the same directory would swap or
    corrupt the file under the first; the lock makes it refuse instead. The kernel drops the
    lock when the holder exits, so after a SIGKILL the bag can be reindexed. The file holds the
    holder's pid (for the error message) and is removed when the lock is released normally.
    """

    def __init__(self, directory: pathlib.Path, purpose: str):
        import fcntl
        self.path = pathlib.Path(directory) / LOCK_FILE
        self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(self._fd)
            self._fd = None
            holder = lock_holder(directory)
            who = f'process {holder}' if holder and holder > 0 else 'another process'
            raise BagBusyError(f'bag {directory} is being written by {who} (lock {self.path}); '
                               f'stop it before {purpose}') from None
        os.ftruncate(self._fd, 0)
        os.write(self._fd, f'{os.getpid()}\n'.encode())

    def release(self) -> None:
        if self._fd is None:
            return
        try:
            self.path.unlink()
        except OSError:
            pass
        os.close(self._fd)  # closing the descriptor releases the flock
        self._fd = None


def _compression(name: str) -> CompressionType:
    key = str(name).lower()
    if key not in COMPRESSIONS:
        raise ValueError(f'compression must be one of {sorted(COMPRESSIONS)}, got {name!r}')
    return COMPRESSIONS[key]


class BagWriter:
    """Write one bag directory (rosbag2 layout, MCAP storage).

    Parameters
    ----------
    directory : str or path
        Bag directory; created if missing, must not already hold a bag.
    chunk_size : int
        Uncompressed bytes per MCAP chunk (a chunk is the unit that survives a crash).
    compression : {'zstd', 'lz4', 'none'}
        Chunk compression (both codecs are installed with mcap; rosbags reads all three).
    metadata : dict, optional
        Run parameters: stored as the MCAP metadata record ``improper_mixer.run`` and as
        ``custom_data`` in ``metadata.yaml``. Non-string values are JSON-encoded.
    sync_interval : float
        While writing, at most this many seconds pass between two :meth:`sync` calls
        (``inf`` disables the automatic sync).

    Examples
    --------
    >>> with BagWriter('bags/run1', metadata={'seed': 3}) as bag:          # doctest: +SKIP
    ...     bag.add_topic('/x', 'std_msgs/msg/String', QoSProfile(depth=10))
    ...     bag.write('/x', raw_bytes, time.time_ns())       # e.g. from a raw subscription
    ...     bag.write_message('/x', String(data='hi'), time.time_ns())
    """

    def __init__(self, directory, *, chunk_size: int = DEFAULT_CHUNK_SIZE,
                 compression: str = 'zstd', metadata: Optional[Mapping[str, Any]] = None,
                 sync_interval: float = 1.0):
        self.directory = pathlib.Path(directory)
        if int(chunk_size) <= 0:
            raise ValueError(f'chunk_size must be positive, got {chunk_size!r}')
        compression_type = _compression(compression)
        if self.directory.exists() and not self.directory.is_dir():
            raise NotADirectoryError(f'bag path {self.directory} exists and is not a directory')
        self.directory.mkdir(parents=True, exist_ok=True)
        self._bag_lock = _BagLock(self.directory, 'writing another bag into it')
        try:
            self._open(chunk_size, compression_type, metadata, sync_interval)
        except BaseException:
            self._bag_lock.release()
            raise

    def _open(self, chunk_size, compression_type, metadata, sync_interval) -> None:
        self.relative_path = f'{self.directory.resolve().name}_0.mcap'
        self.mcap_path = self.directory / self.relative_path
        for existing in (self.mcap_path, self.directory / METADATA_FILE):
            if existing.exists():
                raise FileExistsError(f'{existing} already exists: choose a new bag directory')
        self.custom_data = _string_map(metadata)
        self.sync_interval = float(sync_interval)
        self._lock = threading.RLock()
        self._sink = _Sink(self.mcap_path)
        self._writer = Writer(self._sink, chunk_size=int(chunk_size),
                              compression=compression_type)
        self._writer.start(profile='ros2', library='improper_mixer; mcap-python')
        self._fast = _fast_path(self._writer)
        if self.custom_data:
            self._writer.add_metadata(RUN_METADATA, self.custom_data)
        self._schemas: Dict[str, int] = {}
        self._topics: Dict[str, Dict[str, Any]] = {}
        self._channels: Dict[str, int] = {}
        self.message_count = 0
        self.durable_message_count = 0
        self._start = None
        self._end = None
        self._closed = False
        self._last_sync = time.monotonic()
        self._sink.wrote = False  # header and run metadata only, no message yet
        self._write_metadata()

    # ---------------------------------------------------------------- topics and messages
    def add_topic(self, name: str, type_name: str, qos_profile=None, *,
                  type_hash: str = '', definition: Optional[str] = None) -> None:
        """Declare a topic (an MCAP channel) before writing to it.

        Parameters
        ----------
        name : str
            Absolute topic name (``/ns/mixer/probabilities``).
        type_name : str
            ``pkg/msg/Type``; its ``.msg`` files must be installed unless ``definition`` is given.
        qos_profile : rclpy.qos.QoSProfile or list of them (or rosbag2 dicts), optional
            The offered QoS, stored identically in the channel and in ``metadata.yaml``.
        type_hash : str
            ``RIHS01_...`` type hash, when known (readers verify it against the definition).
        definition : str, optional
            Schema text to use instead of reading the ``.msg`` files.

        Raises
        ------
        ValueError
            Relative name, malformed/unknown type, or the topic exists with another type.
        """
        if not isinstance(name, str) or not name.startswith('/'):
            raise ValueError(f'topic names in a bag are absolute, got {name!r}')
        pkg, typ = _normalize_type(type_name)
        type_name = f'{pkg}/msg/{typ}'
        with self._lock:
            self._check_open()
            if name in self._topics:
                if self._topics[name]['type'] != type_name:
                    raise ValueError(f"topic {name} already recorded with type "
                                     f"{self._topics[name]['type']}, not {type_name}")
                return
            if type_name not in self._schemas:
                text = definition if definition is not None else message_definition(type_name)
                self._schemas[type_name] = self._writer.register_schema(
                    type_name, 'ros2msg', text.encode())
            qos = qos_to_dicts(qos_profile)
            self._channels[name] = self._writer.register_channel(
                name, 'cdr', self._schemas[type_name],
                {'offered_qos_profiles': _dump_qos(qos), 'topic_type_hash': str(type_hash or '')})
            self._topics[name] = {'name': name, 'type': type_name, 'offered_qos_profiles': qos,
                                  'type_description_hash': str(type_hash or ''),
                                  'message_count': 0}

    def write(self, topic: str, data, log_time_ns: int, publish_time_ns: Optional[int] = None,
              sequence: int = 0) -> None:
        """Append one serialized message.

        Parameters
        ----------
        topic : str
            A topic declared with :meth:`add_topic`.
        data : bytes
            CDR bytes: a raw subscription's payload or :func:`serialize` of a message.
        log_time_ns : int
            Receive time in nanoseconds (the bag's time axis).
        publish_time_ns : int, optional
            Send time; defaults to ``log_time_ns``.
        sequence : int
            Publisher sequence number (stored modulo 2**32).
        """
        with self._lock:
            self._check_open()
            channel = self._channels.get(topic)
            if channel is None:
                raise ValueError(f'unknown topic {topic!r}: call add_topic first '
                                 f'(known: {sorted(self._channels)})')
            log_time = int(log_time_ns)
            if log_time < 0:
                raise ValueError(f'log_time_ns must be >= 0, got {log_time_ns!r}')
            publish = log_time if publish_time_ns is None else int(publish_time_ns)
            self._add_message(channel, log_time, bytes(data), publish,
                              int(sequence) & 0xFFFFFFFF)
            self._topics[topic]['message_count'] += 1
            self.message_count += 1
            self._start = log_time if self._start is None else min(self._start, log_time)
            self._end = log_time if self._end is None else max(self._end, log_time)
            if self._sink.wrote:  # a chunk was finished: everything so far is in the file
                self._sink.wrote = False
                self.durable_message_count = self.message_count
            if time.monotonic() - self._last_sync >= self.sync_interval:
                self.sync()

    def _add_message(self, channel: int, log_time: int, data: bytes, publish: int,
                     sequence: int) -> None:
        """``mcap.writer.Writer.add_message``, the same bytes at a third of the cost.

        The recorder's throughput under a flood is bounded by this call: mcap's writer builds a
        ``Message`` object and writes its fields one ``struct.pack`` and seek at a time. This
        packs the record in one call into the chunk in progress and keeps the writer's
        statistics and message index exactly as mcap does (mcap 1.6.0's private fields; when
        they are not there, mcap's own method is used). ``test_bag_writer`` checks that both
        give the same file.
        """
        fast = self._fast
        if fast is None:
            self._writer.add_message(channel, log_time, data, publish, sequence)
            return
        stats, chunk, finalize, chunk_size = fast
        if stats.message_count == 0:
            stats.message_start_time = log_time
        elif log_time < stats.message_start_time:
            stats.message_start_time = log_time
        if log_time > stats.message_end_time:
            stats.message_end_time = log_time
        stats.channel_message_counts[channel] += 1
        stats.message_count += 1
        if chunk.num_messages == 0:
            chunk.message_start_time = log_time
        elif log_time < chunk.message_start_time:
            chunk.message_start_time = log_time
        if log_time > chunk.message_end_time:
            chunk.message_end_time = log_time
        index = chunk.message_indices.get(channel)
        if not index:
            index = chunk.message_indices[channel] = MessageIndex(channel_id=channel,
                                                                   records=[])
        buffer = chunk.record_writer._buffer
        index.records.append((log_time, buffer.tell()))
        chunk.num_messages += 1
        buffer.write(_MESSAGE_HEAD.pack(Opcode.MESSAGE, 22 + len(data), channel, sequence,
                                        log_time, publish))
        buffer.write(data)
        if buffer.tell() > chunk_size:
            finalize()

    def write_message(self, topic: str, msg, log_time_ns: int,
                      publish_time_ns: Optional[int] = None) -> None:
        """Serialize an rclpy message with :func:`serialize` and :meth:`write` it."""
        self.write(topic, serialize(msg), log_time_ns, publish_time_ns)

    # ------------------------------------------------------------------------- durability
    def sync(self) -> None:
        """Finish the chunk in progress, fsync the MCAP file and rewrite ``metadata.yaml``."""
        with self._lock:
            self._check_open()
            self._writer.flush()
            os.fsync(self._sink.fileno())
            self._sink.wrote = False
            self.durable_message_count = self.message_count
            self._write_metadata()
            self._last_sync = time.monotonic()

    def maybe_sync(self) -> None:
        """:meth:`sync` when ``sync_interval`` has passed and there is unsynced data."""
        with self._lock:
            if (not self._closed and self.durable_message_count != self.message_count
                    and time.monotonic() - self._last_sync >= self.sync_interval):
                self.sync()

    def _document(self) -> Dict[str, Any]:
        files = [(self.relative_path, self._start or 0, self._end or 0, self.message_count)]
        return metadata_document(files, list(self._topics.values()), self.custom_data)

    def _write_metadata(self) -> None:
        _write_metadata_yaml(self.directory, self._document())

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f'bag {self.directory} is closed')

    @property
    def topics(self) -> Dict[str, Dict[str, Any]]:
        """Declared topics: name -> ``{name, type, offered_qos_profiles, message_count, ...}``."""
        return {k: dict(v) for k, v in self._topics.items()}

    def close(self) -> None:
        """Finish the MCAP file (``rosbag2`` record, summary, indexes) and write metadata.yaml."""
        with self._lock:
            if self._closed:
                return
            document = self._document()
            self._writer.add_metadata(ROSBAG2_METADATA, {
                'serialized_metadata': yaml.safe_dump(document, sort_keys=False)})
            self._writer.finish()
            os.fsync(self._sink.fileno())
            self._sink.close()
            self._closed = True
            self.durable_message_count = self.message_count
            _write_metadata_yaml(self.directory, document)
            self._bag_lock.release()

    def __enter__(self) -> 'BagWriter':
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ----------------------------------------------------------------------------- recovery
def _needs_upgrade(path: pathlib.Path) -> bool:
    """Whether a finished file has a schema named the old way (see :func:`upgrade_definition`);
    an unreadable summary also counts (the rewrite from its records repairs it)."""
    from mcap.reader import SeekingReader
    try:
        with open(path, 'rb') as stream:
            summary = SeekingReader(stream).get_summary()
    except Exception:  # noqa: BLE001 - damaged summary: rebuild from the records
        return True
    if summary is None:
        return True
    for schema in summary.schemas.values():
        if schema.encoding == 'ros2msg':
            text = schema.data.decode(errors='replace')
            if upgrade_definition(text, schema.name) != text:
                return True
    return False


def _schema_data(record: Schema) -> bytes:
    if record.encoding != 'ros2msg':
        return record.data
    try:
        text = record.data.decode()
    except UnicodeDecodeError:
        return record.data
    return upgrade_definition(text, record.name).encode()


def _rewrite_file(path: pathlib.Path, out_path: pathlib.Path, compression_type,
                  chunk_size: int, topics: Dict[str, Dict[str, Any]], custom: Dict[str, str],
                  distro: str, rewrite: bool,
                  salvage: bool = False) -> Tuple[Tuple[str, int, int, int], str]:
    """Read one file's records (counting them into ``topics``); with ``rewrite`` copy them to a
    finished ``out_path`` with upgraded schema texts. Returns (files entry, ros distro)."""
    out = sink = None
    if rewrite:
        if out_path.exists():
            out_path.unlink()
        sink = _Sink(out_path)
        out = Writer(sink, chunk_size=int(chunk_size), compression=compression_type)
    try:
        schemas: Dict[int, Schema] = {}
        channels: Dict[int, Channel] = {}
        new_ids: Dict[Tuple[str, int], int] = {}
        count, start, end = 0, None, None
        # A corrupt chunk may hold the schema and channel records of later messages: salvage
        # takes them from a finished file's summary when the data section lost them.
        spare = _summary_records(path) if salvage else ({}, {})

        def take_schema(record: Schema) -> None:
            schemas[record.id] = record
            if out is not None and ('s', record.id) not in new_ids:
                new_ids['s', record.id] = out.register_schema(
                    record.name, record.encoding, _schema_data(record))

        def take_channel(record: Channel) -> None:
            channels[record.id] = record
            if record.schema_id not in schemas and record.schema_id in spare[0]:
                take_schema(spare[0][record.schema_id])
            schema = schemas.get(record.schema_id)
            qos = yaml.safe_load(record.metadata.get('offered_qos_profiles', '') or '[]')
            topics.setdefault(record.topic, {
                'name': record.topic, 'type': schema.name if schema else '',
                'offered_qos_profiles': qos or [],
                'type_description_hash': record.metadata.get('topic_type_hash', ''),
                'message_count': 0})
            if out is not None and ('c', record.id) not in new_ids:
                new_ids['c', record.id] = out.register_channel(
                    record.topic, record.message_encoding,
                    new_ids.get(('s', record.schema_id), 0), dict(record.metadata))

        scanner = RecordScanner(path, skip_corrupt=salvage)
        for record in scanner:
            if isinstance(record, Header):
                if out is not None:
                    out.start(profile=record.profile or 'ros2', library=record.library)
            elif isinstance(record, Schema):
                take_schema(record)
            elif isinstance(record, Channel):
                take_channel(record)
            elif isinstance(record, Message):
                channel = channels.get(record.channel_id)
                if channel is None and record.channel_id in spare[1]:
                    take_channel(spare[1][record.channel_id])
                    channel = channels[record.channel_id]
                if channel is None:
                    continue
                topics[channel.topic]['message_count'] += 1
                count += 1
                start = record.log_time if start is None else min(start, record.log_time)
                end = record.log_time if end is None else max(end, record.log_time)
                if out is not None:
                    out.add_message(new_ids['c', record.channel_id], record.log_time,
                                    record.data, record.publish_time, record.sequence)
            elif isinstance(record, Metadata):
                if record.name == ROSBAG2_METADATA:
                    try:
                        distro = yaml.safe_load(
                            record.metadata['serialized_metadata'])['ros_distro'] or distro
                    except Exception:  # noqa: BLE001 - optional information
                        pass
                    continue  # rewritten below with the recovered counts
                if record.name == RUN_METADATA:
                    custom.update(record.metadata)
                if out is not None:
                    out.add_metadata(record.name, dict(record.metadata))
        if not scanner.header_seen:
            size = path.stat().st_size
            raise ValueError(f'{path} is cut at {size} bytes, before the end of its MCAP header '
                             f'record: nothing to recover')
        entry = (path.name, start or 0, end or 0, count)
        if out is not None:
            document = metadata_document([entry], [t for t in topics.values()], custom, distro)
            out.add_metadata(ROSBAG2_METADATA, {
                'serialized_metadata': yaml.safe_dump(document, sort_keys=False)})
            out.finish()
            os.fsync(sink.fileno())
            sink.close()
            _check_rewrite(out_path, count)
        return entry, distro
    except BaseException:
        if sink is not None:
            sink.close()
        if out_path.exists():
            out_path.unlink()
        raise


def _summary_records(path: pathlib.Path) -> Tuple[Dict[int, Schema], Dict[int, Channel]]:
    """Schemas and channels of a finished file's summary section (empty if unreadable)."""
    from mcap.reader import SeekingReader
    if not is_finished(path):
        return {}, {}
    try:
        with open(path, 'rb') as stream:
            summary = SeekingReader(stream).get_summary()
        return dict(summary.schemas), dict(summary.channels)
    except Exception:  # noqa: BLE001 - damaged summary: only the data section is left
        return {}, {}


def _check_rewrite(path: pathlib.Path, count: int) -> None:
    """The rewritten file must be a finished MCAP holding every message that was read."""
    from mcap.reader import SeekingReader
    with open(path, 'rb') as stream:
        stats = SeekingReader(stream).get_summary().statistics
    if not is_finished(path) or stats.message_count != count:
        raise ValueError(f'rewrite of {path.name} holds {stats.message_count} messages, '
                         f'not {count}: original kept')


def reindex(directory, *, compression: str = 'zstd', chunk_size: int = DEFAULT_CHUNK_SIZE,
            keep_original: bool = False, salvage: bool = False) -> Dict[str, Any]:
    """Rebuild ``metadata.yaml`` of a bag from its MCAP file(s) alone, and repair the files.

    A finished file whose schemas are current is only read. An unfinished one (writer killed:
    no summary, no footer, so rosbags refuses it) is read up to its last complete record, and a
    file of the old writer (schema dependencies named ``MSG: pkg/msg/Type``, which Foxglove
    cannot decode) is read whole; both are rewritten as finished files with the same channels
    (with their QoS metadata), metadata records and messages (log and publish times, sequence
    numbers, bytes) and the schema texts named as rosbag2 names them
    (:func:`upgrade_definition`). A rewrite must hold every message read, then it replaces its
    file atomically; on any error no file of the bag is changed and no temporary file is left.
    A bag being written (its lock held, see :class:`BagWriter`) is refused.

    Parameters
    ----------
    directory : str or path
        Bag directory (or one of its ``.mcap`` files).
    compression, chunk_size
        Used for a rewritten file.
    keep_original : bool
        Keep a rewritten file as ``<file>.unfinished`` (or ``<file>.orig`` for a finished
        file whose schemas were upgraded) next to its rewrite.
    salvage : bool
        For a file with corrupt chunks (CRC mismatch, undecodable compression): rewrite it
        with every intact record and drop the corrupt ones (their messages are lost), instead
        of refusing. ``keep_original`` keeps the damaged file as ``<file>.orig``.

    Returns
    -------
    dict
        The new ``rosbag2_bagfile_information``.

    Raises
    ------
    FileNotFoundError
        No such directory, or no ``.mcap`` in it.
    BagBusyError
        The bag is being recorded.
    ValueError
        A file that is not MCAP (or cut inside its header), or (without ``salvage``) a corrupt
        (not merely truncated) record or chunk.
    """
    directory = pathlib.Path(directory)
    if directory.is_file() and directory.suffix == '.mcap':
        directory = directory.parent
    if not directory.exists():
        raise FileNotFoundError(f'bag directory {directory} does not exist')
    if not directory.is_dir():
        raise ValueError(f'{directory} is not a bag directory or an .mcap file')
    compression_type = _compression(compression)
    _, paths = resolve_bag(directory)
    lock = _BagLock(directory, 'reindexing it')
    try:
        topics: Dict[str, Dict[str, Any]] = {}
        files = []
        custom: Dict[str, str] = {}
        distro = ROS_DISTRO
        rewritten: List[Tuple[pathlib.Path, pathlib.Path, bool]] = []
        try:
            for path in paths:
                finished = is_finished(path)
                rewrite = not finished or salvage or _needs_upgrade(path)
                out_path = path.with_name(path.name + '.reindex')
                entry, distro = _rewrite_file(path, out_path, compression_type, chunk_size,
                                              topics, custom, distro, rewrite, salvage)
                files.append(entry)
                if rewrite:
                    rewritten.append((path, out_path, finished))
        except BaseException:
            for _, out_path, _ in rewritten:
                if out_path.exists():
                    out_path.unlink()
            raise
        for path, out_path, finished in rewritten:
            if keep_original:
                os.replace(path, path.with_name(path.name + ('.orig' if finished
                                                             else '.unfinished')))
            os.replace(out_path, path)
        document = metadata_document(files, list(topics.values()), custom, distro)
        stale = directory / (METADATA_FILE + '.tmp')
        if stale.exists():
            stale.unlink()
        _write_metadata_yaml(directory, document)
        return document
    finally:
        lock.release()
