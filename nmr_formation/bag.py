"""rosbag2 (Jazzy) compatible MCAP bag files: writing, reading and summarising.

The files follow the conventions of ``rosbag2_storage_mcap``:

* header profile ``ros2``; one schema per message type, encoded ``ros2msg`` with the
  "full dependency text" (the type's ``.msg`` followed, for each nested type, recursively
  and once each, by a line of 80 ``=``, a line ``MSG: pkg/Type`` and that type's ``.msg``);
* one channel per topic, message encoding ``cdr``, with the channel metadata keys
  ``offered_qos_profiles`` (the publishers' QoS, YAML as rosbag2 Jazzy writes it) and
  ``topic_type_hash`` (``RIHS01_...``);
* a metadata record named ``rosbag2`` holding ``serialized_metadata`` (bag metadata
  version 9) and ``ROS_DISTRO``.

Writing needs no rclpy.  The writer closes a chunk at least every ``flush_interval``
seconds and hands it to the OS, so a writer killed with SIGKILL leaves a file whose
complete chunks can still be read: :func:`read_bag` and :func:`bag_info` scan the records
themselves and stop quietly where a truncated file ends.  Files that are missing, empty,
not MCAP, or MCAP without the ``ros2`` profile raise :class:`BagError`.
"""
from __future__ import annotations

import heapq
import importlib
import io
import json
import os
import re
import struct
import sys
import threading
import time
import zlib
from typing import Any, Dict, Iterable, Iterator, List, NamedTuple, Optional, Tuple

import yaml
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel, Header, Schema
from mcap.writer import CompressionType, Writer

PROFILE = 'ros2'
SCHEMA_ENCODING = 'ros2msg'
MESSAGE_ENCODING = 'cdr'
ROS_DISTRO = 'jazzy'
METADATA_NAME = 'rosbag2'
METADATA_VERSION = 9
LIBRARY = 'nmr_formation.bag'
SEPARATOR = '=' * 80 + '\n'
MCAP_MAGIC = b'\x89MCAP0\r\n'
INFINITE_NS = 2 ** 63 - 1
MAX_DEPENDENCY_DEPTH = 50

_RECORD_HEADER = struct.Struct('<BQ')
_MESSAGE_HEADER = struct.Struct('<HIQQ')
_CHUNK_HEADER = struct.Struct('<QQQI')


class BagError(Exception):
    """A bag cannot be written or read; the message is one human-readable line."""


# --------------------------------------------------------------------------- QoS YAML

_HISTORY = {0: 'system_default', 1: 'keep_last', 2: 'keep_all'}
_RELIABILITY = {0: 'system_default', 1: 'reliable', 2: 'best_effort', 4: 'best_available'}
_DURABILITY = {0: 'system_default', 1: 'transient_local', 2: 'volatile', 4: 'best_available'}
_LIVELINESS = {0: 'system_default', 1: 'automatic', 3: 'manual_by_topic', 5: 'best_available'}


def _policy_name(value: Any, names: Dict[int, str]) -> str:
    """Return rmw's string for a QoS policy given as a name, an int or an IntEnum."""
    if isinstance(value, str):
        return value.lower()
    return names.get(int(value), 'unknown')


def _duration_lines(key: str, value: Any) -> List[str]:
    """YAML lines for a duration given in ns (int) or as an object with ``nanoseconds``."""
    ns = getattr(value, 'nanoseconds', value)
    sec, nsec = divmod(int(ns), 1_000_000_000)
    return [f'  {key}:', f'    sec: {sec}', f'    nsec: {nsec}']


def _profile_field(profile: Any, name: str, default: Any) -> Any:
    if isinstance(profile, dict):
        return profile.get(name, default)
    return getattr(profile, name, default)


def qos_profiles_yaml(profiles: Iterable[Any]) -> str:
    """Serialise QoS profiles the way rosbag2 Jazzy stores ``offered_qos_profiles``.

    Each profile is an ``rclpy.qos.QoSProfile`` or a dict with the same field names
    (policies as rmw names, ints or enums; durations as ns or ``Duration``).  The text
    matches yaml-cpp's output for rosbag2's vector of QoS (metadata version 9).
    """
    blocks = []
    for p in profiles:
        field = lambda name, default: _profile_field(p, name, default)  # noqa: E731
        lines = [
            f'- history: {_policy_name(field("history", 1), _HISTORY)}',
            f'  depth: {int(field("depth", 10))}',
            f'  reliability: {_policy_name(field("reliability", 1), _RELIABILITY)}',
            f'  durability: {_policy_name(field("durability", 2), _DURABILITY)}',
            *_duration_lines('deadline', field('deadline', INFINITE_NS)),
            *_duration_lines('lifespan', field('lifespan', INFINITE_NS)),
            f'  liveliness: {_policy_name(field("liveliness", 1), _LIVELINESS)}',
            *_duration_lines('liveliness_lease_duration',
                             field('liveliness_lease_duration', INFINITE_NS)),
            '  avoid_ros_namespace_conventions: '
            + ('true' if field('avoid_ros_namespace_conventions', False) else 'false'),
        ]
        blocks.append('\n'.join(lines))
    return '\n'.join(blocks) if blocks else '[]'


DEFAULT_QOS_PROFILES = qos_profiles_yaml([{
    'history': 'keep_last', 'depth': 10, 'reliability': 'reliable', 'durability': 'volatile'}])


# ------------------------------------------------------------------- message definitions

_TYPE_NAME_RE = re.compile(r'^([A-Za-z][A-Za-z0-9_]*)/(?:(msg|srv)/)?([A-Za-z][A-Za-z0-9_]*)$')
_MSG_FIELD_TYPE_RE = re.compile(r'(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+')
_PRIMITIVE_TYPES = frozenset({
    'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16', 'uint16',
    'int32', 'uint32', 'int64', 'uint64', 'string', 'wstring'})


def _share_dirs() -> List[str]:
    """Share directories of the ament prefixes, AMENT_PREFIX_PATH first, then sys.prefix."""
    prefixes = [p for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    prefixes.append(sys.prefix)
    dirs = []
    for prefix in prefixes:
        share = os.path.join(prefix, 'share')
        if share not in dirs:
            dirs.append(share)
    return dirs


def _split_type_name(type_name: str) -> Tuple[str, str, str]:
    """``pkg/Type`` or ``pkg/msg/Type`` -> (pkg, 'msg', Type)."""
    match = _TYPE_NAME_RE.match(type_name)
    if not match:
        raise BagError(f'message type name {type_name!r} is not of the form pkg/msg/Type')
    return match.group(1), match.group(2) or 'msg', match.group(3)


def _interface_file(type_name: str, extension: str) -> Optional[str]:
    package, namespace, name = _split_type_name(type_name)
    for share in _share_dirs():
        path = os.path.join(share, package, namespace, name + extension)
        if os.path.isfile(path):
            return path
    return None


def _msg_dependencies(text: str, package: str) -> List[str]:
    """Nested type names used by the fields of a .msg text, sorted like rosbag2 does."""
    deps = set()
    for match in _MSG_FIELD_TYPE_RE.finditer(text):
        field_type = match.group(1)
        if field_type in _PRIMITIVE_TYPES:
            continue
        deps.add(field_type if '/' in field_type else f'{package}/{field_type}')
    return sorted(deps)


def _read_msg_file(type_name: str) -> str:
    path = _interface_file(type_name, '.msg')
    if path is None:
        raise BagError(f'no .msg definition found for {type_name} under {", ".join(_share_dirs())}')
    with open(path, encoding='utf-8') as f:
        return f.read()


def message_definition(type_name: str) -> str:
    """Full ros2msg dependency text of a message type, as rosbag2_storage_mcap builds it."""
    seen = set()

    def expand(name: str, depth: int) -> str:
        if depth <= 0:
            raise BagError(f'nested type depth exceeds {MAX_DEPENDENCY_DEPTH} in {type_name}')
        text = _read_msg_file(name)
        result = text
        for dep in _msg_dependencies(text, _split_type_name(name)[0]):
            if dep not in seen:
                seen.add(dep)
                result += '\n' + SEPARATOR + 'MSG: ' + dep + '\n' + expand(dep, depth - 1)
        return result

    return expand(type_name, MAX_DEPENDENCY_DEPTH)


def type_description_hash(type_name: str) -> str:
    """``RIHS01_...`` hash of a type from its generated type description (.json), or ''."""
    try:
        path = _interface_file(type_name, '.json')
        package, namespace, name = _split_type_name(type_name)
    except BagError:
        return ''
    if path is None:
        return ''
    try:
        with open(path, encoding='utf-8') as f:
            hashes = json.load(f).get('type_hashes', [])
    except (OSError, ValueError, AttributeError):
        return ''
    full_name = f'{package}/{namespace}/{name}'
    for entry in hashes:
        if isinstance(entry, dict) and entry.get('type_name') == full_name:
            return str(entry.get('hash_string', ''))
    return ''


def _full_type_name(type_name: str) -> str:
    package, namespace, name = _split_type_name(type_name)
    return f'{package}/{namespace}/{name}'


# -------------------------------------------------------------------------------- writer

class _TopicStats:
    """What the writer knows about one topic, for the rosbag2 metadata record."""

    def __init__(self, channel_id: int, type_name: str, qos: str, type_hash_: str):
        self.channel_id = channel_id
        self.type_name = type_name
        self.qos = qos
        self.type_hash = type_hash_
        self.count = 0


class BagWriter:
    """Write a rosbag2-compatible MCAP file.

    Chunks close when they exceed ``chunk_size`` bytes or when ``flush_interval`` seconds
    have passed since the last flush (checked on each :meth:`write`; callers that may go
    quiet should also call :meth:`flush` periodically).  Each flush hands the data to the
    OS, so a killed writer loses at most the data of the last interval.
    """

    def __init__(self, path: str, chunk_size: int = 1024 * 1024, compression: str = 'zstd',
                 flush_interval: float = 0.5):
        compressions = {'zstd': CompressionType.ZSTD, 'lz4': CompressionType.LZ4,
                        'none': CompressionType.NONE, '': CompressionType.NONE}
        if compression not in compressions:
            raise BagError(f'unknown compression {compression!r} (use zstd, lz4 or none)')
        self.path = os.fspath(path)
        try:
            self._file = open(self.path, 'wb')
        except OSError as err:
            raise BagError(f'cannot create {self.path}: {err.strerror}') from None
        self._writer = Writer(self._file, chunk_size=chunk_size,
                              compression=compressions[compression])
        self._flush_interval = flush_interval
        self._lock = threading.RLock()
        self._topics: Dict[str, _TopicStats] = {}
        self._schemas: Dict[str, int] = {}
        self._first_ns: Optional[int] = None
        self._last_ns: Optional[int] = None
        self._closed = False
        self._last_flush = time.monotonic()
        self._writer.start(profile=PROFILE, library=LIBRARY)
        self._write_metadata_record()
        self.flush()

    # -- public API

    def add_topic(self, topic: str, type_name: str,
                  offered_qos_profiles: str = DEFAULT_QOS_PROFILES, type_hash: str = '') -> None:
        """Register a topic (idempotent); raises BagError for a conflicting type."""
        with self._lock:
            self._check_open()
            full_type = _full_type_name(type_name)
            known = self._topics.get(topic)
            if known is not None:
                if known.type_name != full_type:
                    raise BagError(f'topic {topic} already recorded as {known.type_name}, '
                                   f'not {full_type}')
                return
            schema_id = self._schema_id(full_type)
            hash_ = type_hash or type_description_hash(full_type)
            channel_id = self._writer.register_channel(
                topic=topic, message_encoding=MESSAGE_ENCODING, schema_id=schema_id,
                metadata={'offered_qos_profiles': offered_qos_profiles,
                          'topic_type_hash': hash_})
            self._topics[topic] = _TopicStats(channel_id, full_type, offered_qos_profiles, hash_)

    def write(self, topic: str, data: bytes, log_time_ns: int, publish_time_ns: int) -> None:
        """Append one serialized (CDR) message to a registered topic."""
        with self._lock:
            self._check_open()
            stats = self._topics.get(topic)
            if stats is None:
                raise BagError(f'topic {topic} is not registered; call add_topic() first')
            stats.count += 1
            self._writer.add_message(channel_id=stats.channel_id, log_time=int(log_time_ns),
                                     data=bytes(data), publish_time=int(publish_time_ns),
                                     sequence=stats.count & 0xFFFFFFFF)
            if self._first_ns is None:
                self._first_ns = self._last_ns = log_time_ns
            self._first_ns = min(self._first_ns, log_time_ns)
            self._last_ns = max(self._last_ns, log_time_ns)
            if time.monotonic() - self._last_flush >= self._flush_interval:
                self.flush()

    def flush(self) -> None:
        """Close the current chunk, if any, and hand everything written so far to the OS."""
        with self._lock:
            if self._closed:
                return
            self._writer.flush()
            self._last_flush = time.monotonic()

    def close(self) -> None:
        """Write the final rosbag2 metadata record and the MCAP summary; idempotent."""
        with self._lock:
            if self._closed:
                return
            try:
                self._write_metadata_record()
                self._writer.finish()
            finally:
                self._closed = True
                self._file.close()

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def message_count(self) -> int:
        return sum(t.count for t in self._topics.values())

    def __enter__(self) -> 'BagWriter':
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # -- helpers

    def _check_open(self) -> None:
        if self._closed:
            raise BagError(f'bag {self.path} is already closed')

    def _schema_id(self, full_type: str) -> int:
        schema_id = self._schemas.get(full_type)
        if schema_id is None:
            text = message_definition(full_type)
            schema_id = self._writer.register_schema(
                name=full_type, encoding=SCHEMA_ENCODING, data=text.encode('utf-8'))
            self._schemas[full_type] = schema_id
        return schema_id

    def _write_metadata_record(self) -> None:
        self._writer.add_metadata(METADATA_NAME, {
            'serialized_metadata': self._serialized_metadata(),
            'ROS_DISTRO': ROS_DISTRO,
        })

    def _serialized_metadata(self) -> str:
        """Bag metadata (version 9) as rosbag2 stores it in the ``rosbag2`` record."""
        start = self._first_ns if self._first_ns is not None else INFINITE_NS
        duration = (self._last_ns - self._first_ns) if self._first_ns is not None else 0
        count = self.message_count
        name = os.path.basename(self.path)
        topics = [{
            'topic_metadata': {
                'name': topic,
                'type': stats.type_name,
                'serialization_format': MESSAGE_ENCODING,
                'offered_qos_profiles': _load_yaml_list(stats.qos),
                'type_description_hash': stats.type_hash,
            },
            'message_count': stats.count,
        } for topic, stats in self._topics.items()]
        metadata = {
            'version': METADATA_VERSION,
            'storage_identifier': 'mcap',
            'duration': {'nanoseconds': duration},
            'starting_time': {'nanoseconds_since_epoch': start},
            'message_count': count,
            'topics_with_message_count': topics,
            'compression_format': '',
            'compression_mode': '',
            'relative_file_paths': [name],
            'files': [{'path': name, 'starting_time': {'nanoseconds_since_epoch': start},
                       'duration': {'nanoseconds': duration}, 'message_count': count}],
            'custom_data': None,
            'ros_distro': ROS_DISTRO,
        }
        return yaml.safe_dump(metadata, sort_keys=False, default_flow_style=False).rstrip('\n')


def _load_yaml_list(text: str) -> List[Any]:
    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError:
        return []
    return value if isinstance(value, list) else []


# -------------------------------------------------------------------------------- reader

class BagMessage(NamedTuple):
    """One message read from a bag; ``msg`` is deserialized unless read raw."""

    topic: str
    type_name: str
    log_time_ns: int
    publish_time_ns: int
    msg: Any


class _ChunkRef(NamedTuple):
    start_ns: int
    offset: int


class _Index:
    """What one scan of a bag found: schemas, channels, chunk positions, stats."""

    def __init__(self) -> None:
        self.schemas: Dict[int, Schema] = {}
        self.channels: Dict[int, Channel] = {}
        self.chunks: List[_ChunkRef] = []
        self.loose: List[Tuple[int, Tuple[int, int], int, int, bytes]] = []  # outside chunks
        self.counts: Dict[int, int] = {}
        self.first_ns: Dict[int, int] = {}
        self.last_ns: Dict[int, int] = {}

    def count(self, channel_id: int, log_time: int) -> None:
        self.counts[channel_id] = self.counts.get(channel_id, 0) + 1
        self.first_ns[channel_id] = min(self.first_ns.get(channel_id, log_time), log_time)
        self.last_ns[channel_id] = max(self.last_ns.get(channel_id, log_time), log_time)


def _iter_records(f: Any, end: int) -> Iterator[Tuple[int, int, bytes]]:
    """Yield (opcode, offset, body) of complete records from ``f``'s position to ``end``.

    Stops quietly at the first record that does not fit before ``end`` (a truncated file).
    """
    pos = f.tell()
    while pos + _RECORD_HEADER.size <= end:
        opcode, length = _RECORD_HEADER.unpack(f.read(_RECORD_HEADER.size))
        if length > end - pos - _RECORD_HEADER.size:
            return
        body = f.read(length)
        if len(body) < length:
            return
        yield opcode, pos, body
        pos += _RECORD_HEADER.size + length


def _open_bag(path: Any) -> Tuple[Any, int]:
    """Open a bag, check magic and ros2 profile; returns (file at first record, size)."""
    path = os.fspath(path)
    try:
        f = open(path, 'rb')
    except FileNotFoundError:
        raise BagError(f'{path}: no such file') from None
    except IsADirectoryError:
        raise BagError(f'{path}: is a directory, not an MCAP file') from None
    except OSError as err:
        raise BagError(f'{path}: cannot open: {err.strerror}') from None
    try:
        size = os.fstat(f.fileno()).st_size
        _check_header(path, f, size)
    except BaseException:
        f.close()
        raise
    return f, size


def _check_header(path: str, f: Any, size: int) -> None:
    if size == 0:
        raise BagError(f'{path}: empty file')
    magic = f.read(len(MCAP_MAGIC))
    if magic != MCAP_MAGIC:
        if MCAP_MAGIC.startswith(magic):
            raise BagError(f'{path}: truncated MCAP file (no header)')
        raise BagError(f'{path}: not an MCAP file')
    for opcode, _, body in _iter_records(f, size):
        if opcode != Opcode.HEADER:
            break
        header = _parse(path, 'header', 0, lambda: Header.read(_stream(body)))
        if header.profile != PROFILE:
            raise BagError(f'{path}: MCAP profile is {header.profile!r}, not a ROS 2 bag')
        return
    raise BagError(f'{path}: truncated or invalid MCAP file (no header record)')


def _stream(body: bytes) -> ReadDataStream:
    return ReadDataStream(io.BytesIO(body))


def _parse(path: str, what: str, offset: int, parse: Any) -> Any:
    """Run a record parser; a malformed complete record becomes a BagError."""
    try:
        return parse()
    except BagError:
        raise
    except Exception as err:  # noqa: BLE001 - any parse failure means corruption
        raise BagError(f'{path}: corrupt {what} record at offset {offset} '
                       f'({type(err).__name__})') from None


def _parse_message(body: bytes) -> Tuple[int, int, int, bytes]:
    """Message record body -> (channel_id, log_time, publish_time, data)."""
    channel_id, _, log_time, publish_time = _MESSAGE_HEADER.unpack_from(body)
    return channel_id, log_time, publish_time, body[_MESSAGE_HEADER.size:]


def _chunk_records(path: str, offset: int, body: bytes) -> List[Tuple[int, int, bytes]]:
    """Decompress a chunk record body and return its inner (opcode, offset, body) records."""
    def parse() -> List[Tuple[int, int, bytes]]:
        start, end, size, crc = _CHUNK_HEADER.unpack_from(body)
        pos = _CHUNK_HEADER.size
        (name_len,) = struct.unpack_from('<I', body, pos)
        compression = body[pos + 4:pos + 4 + name_len].decode('utf-8')
        pos += 4 + name_len
        (data_len,) = struct.unpack_from('<Q', body, pos)
        pos += 8
        if pos + data_len > len(body):
            raise ValueError('chunk data exceeds its record')
        data = _decompress(body[pos:pos + data_len], compression, size)
        if len(data) != size or (crc and zlib.crc32(data) != crc):
            raise ValueError('chunk size or CRC mismatch')
        inner = io.BytesIO(data)
        records = list(_iter_records(inner, len(data)))
        if inner.tell() != len(data):
            raise ValueError('chunk ends inside a record')
        return records
    return _parse(path, 'chunk', offset, parse)


def _decompress(data: bytes, compression: str, size: int) -> bytes:
    if compression == '':
        return data
    if compression == 'zstd':
        import zstandard
        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if compression == 'lz4':
        import lz4.frame
        return lz4.frame.decompress(data)
    raise ValueError(f'unsupported chunk compression {compression!r}')


def _index_record(path: str, index: _Index, opcode: int, offset: int, body: bytes,
                  in_chunk: bool) -> None:
    """Add one record found by the scan to the index."""
    if opcode == Opcode.SCHEMA:
        schema = _parse(path, 'schema', offset, lambda: Schema.read(_stream(body)))
        index.schemas[schema.id] = schema
    elif opcode == Opcode.CHANNEL:
        channel = _parse(path, 'channel', offset, lambda: Channel.read(_stream(body)))
        index.channels[channel.id] = channel
    elif opcode == Opcode.MESSAGE:
        channel_id, log_time, publish_time, data = _parse(
            path, 'message', offset, lambda: _parse_message(body))
        index.count(channel_id, log_time)
        if not in_chunk:
            index.loose.append((log_time, (offset, 0), channel_id, publish_time, data))


def _scan(path: Any, f: Any, size: int) -> _Index:
    """Read every complete record of an opened bag into an index (messages only counted)."""
    path = os.fspath(path)
    index = _Index()
    in_data = True
    for opcode, offset, body in _iter_records(f, size):
        if opcode == Opcode.FOOTER:
            break
        if opcode == Opcode.DATA_END:
            in_data = False  # the summary only repeats schemas and channels
        elif opcode == Opcode.CHUNK and in_data:
            start_ns = _parse(path, 'chunk', offset, lambda: _CHUNK_HEADER.unpack_from(body)[0])
            index.chunks.append(_ChunkRef(start_ns, offset))
            for inner in _chunk_records(path, offset, body):
                _index_record(path, index, *inner, in_chunk=True)
        elif opcode != Opcode.MESSAGE or in_data:
            _index_record(path, index, opcode, offset, body, in_chunk=False)
    return index


def _chunk_messages(path: str, f: Any, offset: int) -> List[Tuple[Any, ...]]:
    """Messages of the chunk record at ``offset`` as (log, (offset, i), channel, publish, data)."""
    f.seek(offset)
    _, length = _RECORD_HEADER.unpack(f.read(_RECORD_HEADER.size))
    body = f.read(length)
    messages = []
    for i, (opcode, _, inner) in enumerate(_chunk_records(path, offset, body)):
        if opcode == Opcode.MESSAGE:
            channel_id, log_time, publish_time, data = _parse_message(inner)
            messages.append((log_time, (offset, i), channel_id, publish_time, data))
    return messages


def _messages_in_log_order(path: str, f: Any, index: _Index,
                           channel_ids: set) -> Iterator[Tuple[Any, ...]]:
    """Merge chunk and loose messages into log-time order (file order breaks ties)."""
    sources = sorted([(c.start_ns, (c.offset, 0), None) for c in index.chunks]
                     + [(m[0], m[1], m) for m in index.loose], key=lambda s: (s[0], s[1]))
    pending: List[Tuple[Any, ...]] = []
    for start_ns, offset, loose in sources:
        while pending and pending[0][0] < start_ns:
            yield heapq.heappop(pending)
        batch = [loose] if loose is not None else _chunk_messages(path, f, offset[0])
        for message in batch:
            if message[2] in channel_ids:
                heapq.heappush(pending, message)
    while pending:
        yield heapq.heappop(pending)


def _selected_channels(index: _Index, topics: Optional[Iterable[str]]) -> Dict[int, Channel]:
    if topics is None:
        return dict(index.channels)
    wanted = {topics} if isinstance(topics, str) else set(topics)
    return {cid: ch for cid, ch in index.channels.items() if ch.topic in wanted}


def _channel_type(index: _Index, channel: Channel) -> str:
    schema = index.schemas.get(channel.schema_id)
    return schema.name if schema is not None else ''


class _Deserializer:
    """Turn CDR bytes into rclpy message objects, loading classes by type name."""

    def __init__(self) -> None:
        from rclpy.serialization import deserialize_message
        self._deserialize = deserialize_message
        self._classes: Dict[str, Any] = {}

    def __call__(self, type_name: str, data: bytes) -> Any:
        cls = self._classes.get(type_name)
        if cls is None:
            cls = self._classes[type_name] = load_message_class(type_name)
        try:
            return self._deserialize(data, cls)
        except Exception as err:  # noqa: BLE001 - rclpy raises several types
            raise BagError(f'cannot deserialize a {type_name} message: {err}') from None


def load_message_class(type_name: str) -> Any:
    """``geometry_msgs/msg/Pose2D`` -> the generated Python class (BagError if missing)."""
    package, namespace, name = _split_type_name(type_name)
    try:
        return getattr(importlib.import_module(f'{package}.{namespace}'), name)
    except (ImportError, AttributeError) as err:
        raise BagError(f'cannot load message type {type_name}: {err}') from None


def _index_bag(path: Any) -> _Index:
    f, size = _open_bag(path)
    try:
        return _scan(path, f, size)
    finally:
        f.close()


def read_bag(path: Any, topics: Optional[Iterable[str]] = None,
             raw: bool = False) -> Iterator[BagMessage]:
    """Iterate a bag's messages in log-time order (file order breaks ties).

    Works on closed bags and on bags whose writer was killed (complete chunks are read,
    the truncated tail is ignored).  ``topics`` limits the topics; ``raw`` yields the CDR
    bytes instead of deserialized messages (no rclpy needed then).  The file is checked
    and indexed by this call, so a missing or foreign file raises BagError right away.
    """
    path = os.fspath(path)
    index = _index_bag(path)
    channels = _selected_channels(index, topics)
    deserialize = None if raw else _Deserializer()
    return _iter_bag_messages(path, index, channels, deserialize)


def _iter_bag_messages(path: str, index: _Index, channels: Dict[int, Channel],
                       deserialize: Optional[_Deserializer]) -> Iterator[BagMessage]:
    try:
        f = open(path, 'rb')
    except OSError as err:
        raise BagError(f'{path}: cannot open: {err.strerror}') from None
    with f:
        for log_ns, _, cid, publish_ns, data in _messages_in_log_order(
                path, f, index, set(channels)):
            channel = channels[cid]
            type_name = _channel_type(index, channel)
            msg = data if deserialize is None else deserialize(type_name, data)
            yield BagMessage(channel.topic, type_name, log_ns, publish_ns, msg)


def bag_info(path: Any) -> Dict[str, Dict[str, Any]]:
    """Per-topic summary: {topic: {type, count, qos, type_hash, first_ns, last_ns}}.

    ``qos`` is the stored ``offered_qos_profiles`` YAML text; ``first_ns``/``last_ns``
    are log times (None for a topic without messages).
    """
    index = _index_bag(path)
    info = {}
    for cid, channel in sorted(index.channels.items()):
        info[channel.topic] = {
            'type': _channel_type(index, channel),
            'count': index.counts.get(cid, 0),
            'qos': channel.metadata.get('offered_qos_profiles', ''),
            'type_hash': channel.metadata.get('topic_type_hash', ''),
            'first_ns': index.first_ns.get(cid),
            'last_ns': index.last_ns.get(cid),
        }
    return info


__all__ = [
    'BagError', 'BagMessage', 'BagWriter', 'DEFAULT_QOS_PROFILES', 'bag_info',
    'load_message_class', 'message_definition', 'qos_profiles_yaml', 'read_bag',
    'type_description_hash',
]
