"""rosbag2 (Jazzy) compatible MCAP bags: writing, reading and summarising.

A bag is a rosbag2 bag directory, as ``ros2 bag record -s mcap -o BAG`` writes it::

    BAG/metadata.yaml     rosbag2_bagfile_information (version 9), written when the bag is closed
    BAG/BAG_0.mcap        the messages (one storage file: this writer never splits)

:func:`storage_path` and :func:`metadata_path` name the two files; :func:`locate_bag` finds the MCAP file
of a bag given as its directory or as the file itself.  ``metadata.yaml`` holds the same metadata as the
file's final ``rosbag2`` metadata record.  A bag whose writer was killed has no ``metadata.yaml`` (and an
MCAP file without summary and footer): it is still read here, and ``ros2 bag reindex BAG`` rebuilds the
file for rosbag2.

The MCAP files follow the conventions of ``rosbag2_storage_mcap``:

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
not MCAP, or MCAP without the ``ros2`` profile, and directories that hold no such bag raise
:class:`BagError`.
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

# Topics a recording leaves out unless told otherwise (a regex searched in the name): rosout, the log, as
# `ros2 bag record` users usually do; /parameter_events is recorded, so that live parameter sets are in the bag.
DEFAULT_EXCLUDE = r'^/rosout$'

PROFILE = 'ros2'
SCHEMA_ENCODING = 'ros2msg'
MESSAGE_ENCODING = 'cdr'
ROS_DISTRO = 'jazzy'
METADATA_NAME = 'rosbag2'
METADATA_VERSION = 9
METADATA_FILE = 'metadata.yaml'                  # in the bag directory, as rosbag2 names it
METADATA_KEY = 'rosbag2_bagfile_information'     # metadata.yaml's top-level key
STORAGE_ID = 'mcap'
STORAGE_SUFFIX = '.mcap'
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


# -------------------------------------------------------------------------------- layout

def storage_path(bag_dir: Any) -> str:
    """The MCAP file of the bag directory ``bag_dir``: ``<bag_dir>/<name>_0.mcap`` (rosbag2's naming)."""
    bag_dir = os.path.normpath(os.fspath(bag_dir))
    return os.path.join(bag_dir, f'{os.path.basename(bag_dir)}_0{STORAGE_SUFFIX}')


def metadata_path(bag_dir: Any) -> str:
    """``<bag_dir>/metadata.yaml``."""
    return os.path.join(os.path.normpath(os.fspath(bag_dir)), METADATA_FILE)


class BagLocation(NamedTuple):
    """Where a bag's data is: see :func:`locate_bag`."""

    file: str                          # the MCAP file to read
    directory: Optional[str]           # the rosbag2 bag directory holding it; None for a bare file
    metadata: Optional[Dict[str, Any]]  # metadata.yaml's rosbag2_bagfile_information; None if absent


class _MetadataDumper(yaml.SafeDumper):
    """PyYAML's safe dumper laid out as yaml-cpp writes rosbag2's files: null as ``~``, sequences
    indented under their key."""

    def increase_indent(self, flow: bool = False, indentless: bool = False) -> None:
        return super().increase_indent(flow, False)


_MetadataDumper.add_representer(
    type(None), lambda dumper, _: dumper.represent_scalar('tag:yaml.org,2002:null', '~'))


def dump_metadata(metadata: Dict[str, Any]) -> str:
    """YAML text of bag metadata (block style, rosbag2's key order)."""
    return yaml.dump(metadata, Dumper=_MetadataDumper, sort_keys=False, default_flow_style=False)


def read_metadata(bag_dir: Any) -> Optional[Dict[str, Any]]:
    """``rosbag2_bagfile_information`` of a bag directory's metadata.yaml; None when there is none."""
    path = metadata_path(bag_dir)
    try:
        with open(path, encoding='utf-8') as f:
            data = yaml.safe_load(f)
    except FileNotFoundError:
        return None
    except OSError as err:
        raise BagError(f'{path}: cannot read: {err.strerror}') from None
    except yaml.YAMLError as err:
        raise BagError(f'{path}: not YAML ({str(err).splitlines()[0]})') from None
    info = data.get(METADATA_KEY) if isinstance(data, dict) else None
    if not isinstance(info, dict):
        raise BagError(f'{path}: no {METADATA_KEY} mapping: not rosbag2 metadata')
    return info


def _metadata_files(bag_dir: str, info: Dict[str, Any]) -> List[str]:
    meta = metadata_path(bag_dir)
    storage = info.get('storage_identifier')
    if storage != STORAGE_ID:
        raise BagError(f'{meta}: storage {storage!r}, not an MCAP bag')
    names = info.get('relative_file_paths')
    if not isinstance(names, list) or not names:
        raise BagError(f'{meta}: no relative_file_paths')
    return [os.path.join(bag_dir, os.path.basename(str(n))) for n in names]


def locate_bag(path: Any) -> BagLocation:
    """The MCAP file of a bag given as its directory or as the MCAP file itself (BagError otherwise).

    A directory: the file its metadata.yaml lists (a bag split into several files is refused), or without
    metadata.yaml (the writer was killed) ``<name>_0.mcap``, else its only ``.mcap`` file.  A file: read as
    it is; it belongs to a bag directory when that directory's metadata.yaml lists it or its name is the
    directory's storage file name.
    """
    path = os.path.normpath(os.fspath(path))
    if os.path.isdir(path):
        info = read_metadata(path)
        if info is not None:
            files = _metadata_files(path, info)
            if len(files) > 1:
                raise BagError(f'{path}: the bag is split into {len(files)} files; not supported here')
            if not os.path.isfile(files[0]):
                raise BagError(f'{path}: {os.path.basename(files[0])}, listed in {METADATA_FILE}, is missing')
            return BagLocation(files[0], path, info)
        try:
            candidates = sorted(n for n in os.listdir(path) if n.endswith(STORAGE_SUFFIX))
        except OSError as err:
            raise BagError(f'{path}: cannot list the directory: {err.strerror}') from None
        own = os.path.basename(storage_path(path))
        if own in candidates:
            return BagLocation(os.path.join(path, own), path, None)
        if len(candidates) == 1:
            return BagLocation(os.path.join(path, candidates[0]), path, None)
        if not candidates:
            raise BagError(f'{path}: a directory without {METADATA_FILE} or {STORAGE_SUFFIX} file: not a bag')
        raise BagError(f'{path}: no {METADATA_FILE} and {len(candidates)} {STORAGE_SUFFIX} files: '
                       'which one is the bag?')
    if not os.path.exists(path):
        raise BagError(f'{path}: no such file or directory')
    parent = os.path.dirname(os.path.abspath(path))
    name = os.path.basename(path)
    try:
        info = read_metadata(parent)
    except BagError:
        info = None                        # a foreign metadata.yaml beside a bare file
    try:
        listed = info is not None and name in {os.path.basename(f) for f in _metadata_files(parent, info)}
    except BagError:
        listed = False
    if listed:
        return BagLocation(path, parent, info)
    if name == os.path.basename(storage_path(parent)):
        return BagLocation(path, parent, None)
    return BagLocation(path, None, None)


def has_footer(file: Any) -> bool:
    """Whether an MCAP file ends with the closing magic (its writer finished it)."""
    try:
        with open(file, 'rb') as f:
            f.seek(-len(MCAP_MAGIC), os.SEEK_END)
            return f.read() == MCAP_MAGIC
    except OSError:
        return False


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
    """Write a rosbag2 bag directory ``path``: ``storage_path(path)`` now, ``metadata.yaml`` at close().

    The directory is created if needed.  An existing bag of that name is replaced: its storage file is
    overwritten and its metadata.yaml removed at once, so that a recording that is then killed is never
    described by the old one's metadata.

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
        self.path = os.path.normpath(os.fspath(path))
        self.file = storage_path(self.path)
        self.metadata_file = metadata_path(self.path)
        try:
            os.makedirs(self.path, exist_ok=True)
            if os.path.lexists(self.metadata_file):
                os.remove(self.metadata_file)
            self._file = open(self.file, 'wb')
        except OSError as err:
            raise BagError(f'cannot create the bag {self.path}: {err.strerror}') from None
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
        """Write the final rosbag2 metadata record and the MCAP summary, then metadata.yaml; idempotent.

        metadata.yaml goes last (written to a temporary file, then renamed): when it exists, the MCAP file
        it describes is complete.
        """
        with self._lock:
            if self._closed:
                return
            metadata = self.metadata()
            try:
                self._write_metadata_record(metadata)
                self._writer.finish()
                self._file.flush()
                os.fsync(self._file.fileno())
            finally:
                self._closed = True
                self._file.close()
            temporary = self.metadata_file + '.tmp'
            try:
                with open(temporary, 'w', encoding='utf-8') as f:
                    f.write(dump_metadata({METADATA_KEY: metadata}))
                os.replace(temporary, self.metadata_file)
            except OSError as err:
                raise BagError(f'cannot write {self.metadata_file}: {err.strerror}') from None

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

    def _write_metadata_record(self, metadata: Optional[Dict[str, Any]] = None) -> None:
        """The ``rosbag2`` metadata record: ``metadata`` (default: as of now) as rosbag2 serializes it."""
        text = dump_metadata(self.metadata() if metadata is None else metadata).rstrip('\n')
        self._writer.add_metadata(METADATA_NAME, {
            'serialized_metadata': text,
            'ROS_DISTRO': ROS_DISTRO,
        })

    def metadata(self) -> Dict[str, Any]:
        """Bag metadata (version 9) as of now: metadata.yaml's ``rosbag2_bagfile_information``."""
        start = self._first_ns if self._first_ns is not None else INFINITE_NS
        duration = (self._last_ns - self._first_ns) if self._first_ns is not None else 0
        count = self.message_count
        name = os.path.basename(self.file)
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
            'storage_identifier': STORAGE_ID,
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
        return metadata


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
        self.end = 0                    # offset just after the last complete record read
        self.footer = False             # the footer record was reached
        self.zero_tail = False          # the scan stopped at zero bytes (opcode 0 is not MCAP)
        self.corrupt: Optional[str] = None  # the scan stopped at this corrupt chunk (BagError's text)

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
    """Open an MCAP file, check magic and ros2 profile; returns (file at first record, size)."""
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
    index.end = f.tell()
    in_data = True
    for opcode, offset, body in _iter_records(f, size):
        if opcode == 0:                 # a file system that lost the data leaves zeros, never opcode 0
            index.zero_tail = True
            break
        if opcode == Opcode.FOOTER:
            index.footer = True
            index.end = offset + _RECORD_HEADER.size + len(body)
            break
        if opcode == Opcode.DATA_END:
            in_data = False  # the summary only repeats schemas and channels
        elif opcode == Opcode.CHUNK and in_data:
            # A chunk that does not decompress or check is where the readable data end (a cut file whose
            # tail the file system filled with zeros, a write a full disk broke): stop there and say so.
            try:
                start_ns = _parse(path, 'chunk', offset, lambda: _CHUNK_HEADER.unpack_from(body)[0])
                records = _chunk_records(path, offset, body)
            except BagError as err:
                index.corrupt = str(err)
                break
            index.chunks.append(_ChunkRef(start_ns, offset))
            for inner in records:
                _index_record(path, index, *inner, in_chunk=True)
        elif opcode != Opcode.MESSAGE or in_data:
            _index_record(path, index, opcode, offset, body, in_chunk=False)
        index.end = offset + _RECORD_HEADER.size + len(body)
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


def _index_bag(path: Any) -> Tuple[_Index, int]:
    """Index of the MCAP file ``path`` (a file, as :func:`locate_bag` gives it) and the file's size."""
    f, size = _open_bag(path)
    try:
        return _scan(path, f, size), size
    finally:
        f.close()


class BagStatus(NamedTuple):
    """How complete a bag is, as the scan of its file found it (:attr:`OpenedBag.status`).

    ``problems`` holds one line per way the bag is not as a closed recording leaves it: no MCAP footer (the
    writer did not finish: killed, or the disk filled), unreadable bytes after the last complete record (cut
    inside a chunk), a tail of zeros, a bag directory without metadata.yaml, a metadata.yaml that disagrees
    with the file (more messages or a longer span than the file holds: the file lost data after the bag was
    closed).  A bare .mcap file is not expected to have a metadata.yaml.
    """

    file: str
    directory: Optional[str]
    metadata: Optional[Dict[str, Any]]     # metadata.yaml's rosbag2_bagfile_information, if any
    size: int                              # bytes in the file
    readable: int                          # bytes up to the end of the last complete record
    footer: bool                           # the file ends with its footer (the writer finished it)
    messages: int                          # complete messages in the file
    first_ns: Optional[int]                # log time of the first and the last of them
    last_ns: Optional[int]
    listed: Optional[int]                  # messages metadata.yaml lists (None: no metadata.yaml)
    problems: Tuple[str, ...]

    @property
    def intact(self) -> bool:
        return not self.problems

    @property
    def unread(self) -> int:
        """Bytes after the last complete record (and its closing magic) that could not be read."""
        return self.size - self.readable - (len(MCAP_MAGIC) if self.footer else 0)

    @property
    def lost_data(self) -> bool:
        """Whether data are known to be missing from the file: cut inside a record, zeros where data were,
        or fewer messages than its metadata.yaml lists.  (No footer alone may have lost only the last
        unflushed interval, or nothing.)"""
        return (self.unread > 0
                or (self.listed is not None and self.listed > self.messages))


def _metadata_total(meta: Dict[str, Any], key: str, inner: str) -> Optional[int]:
    value = meta.get(key)
    value = value.get(inner) if isinstance(value, dict) else value
    return value if isinstance(value, int) and not isinstance(value, bool) else None


def _bag_status(where: BagLocation, index: _Index, size: int) -> BagStatus:
    messages = sum(index.counts.values())
    first = min(index.first_ns.values()) if index.first_ns else None
    last = max(index.last_ns.values()) if index.last_ns else None
    problems = []
    listed = None
    if not index.footer:
        problems.append('the file has no MCAP footer: its writer did not finish it (killed, or the disk filled)')
    tail = size - index.end - (len(MCAP_MAGIC) if index.footer else 0)
    if index.corrupt is not None:
        problems.append(f'{index.corrupt.split(": ", 1)[-1]}: the {tail} of {size} bytes from there on are not '
                        'read (a broken write, or zeros where data were)')
    elif tail > 0:
        if index.zero_tail:
            problems.append(f'the file ends in {tail} bytes of zeros after its last complete record (a crash '
                            'before the file system wrote the data)')
        else:
            problems.append(f'{tail} of {size} bytes after the last complete record are unreadable (the file '
                            'was cut inside a record: a chunk lost)')
    if where.directory is not None and where.metadata is None:
        problems.append(f'the bag directory has no {METADATA_FILE} (the recorder did not close it: killed?); '
                        f'`ros2 bag reindex {where.directory}` rebuilds it for rosbag2')
    elif where.metadata is not None:
        listed = _metadata_total(where.metadata, 'message_count', '')
        span = _metadata_total(where.metadata, 'duration', 'nanoseconds')
        held = (last - first) if first is not None else 0
        if listed is not None and listed != messages:
            span_text = f' over {span / 1e9:.3f} s' if span is not None else ''
            problems.append(f'{METADATA_FILE} lists {listed} messages{span_text}, the file holds {messages} over '
                            f'{held / 1e9:.3f} s: '
                            + ('the file lost data after the bag was closed (cut or partly copied)'
                               if listed > messages else f'{METADATA_FILE} does not describe this file'))
    return BagStatus(where.file, where.directory, where.metadata, size, index.end, index.footer, messages,
                     first, last, listed, tuple(problems))


class OpenedBag:
    """A bag located (:func:`locate_bag`), checked and indexed by one scan of its file: :attr:`status`,
    :meth:`messages`, :meth:`info`.  Missing or foreign files raise BagError here."""

    def __init__(self, path: Any):
        self.location = locate_bag(path)
        self._index, size = _index_bag(self.location.file)
        self.status = _bag_status(self.location, self._index, size)

    def messages(self, topics: Optional[Iterable[str]] = None, raw: bool = False) -> Iterator[BagMessage]:
        """The messages in log-time order (file order breaks ties); see :func:`read_bag`."""
        channels = _selected_channels(self._index, topics)
        deserialize = None if raw else _Deserializer()
        return _iter_bag_messages(self.location.file, self._index, channels, deserialize)

    def info(self) -> Dict[str, Dict[str, Any]]:
        """Per-topic summary; see :func:`bag_info`."""
        index = self._index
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


def open_bag(path: Any) -> OpenedBag:
    """Locate, check and index a bag (a bag directory or an MCAP file) once; BagError if it cannot be read."""
    return OpenedBag(path)


def read_bag(path: Any, topics: Optional[Iterable[str]] = None,
             raw: bool = False) -> Iterator[BagMessage]:
    """Iterate a bag's messages in log-time order (file order breaks ties).

    ``path`` is a bag directory or an MCAP file (:func:`locate_bag`).  Works on closed bags and on bags whose
    writer was killed (complete chunks are read, the truncated tail is ignored; :func:`bag_status` says what
    is missing).  ``topics`` limits the topics; ``raw`` yields the CDR bytes instead of deserialized messages
    (no rclpy needed then).  The file is checked and indexed by this call, so a missing or foreign file raises
    BagError right away.
    """
    return open_bag(path).messages(topics, raw)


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

    ``path`` is a bag directory or an MCAP file.  ``qos`` is the stored ``offered_qos_profiles``
    YAML text; ``first_ns``/``last_ns`` are log times (None for a topic without messages).
    """
    return open_bag(path).info()


def bag_status(path: Any) -> BagStatus:
    """How complete the bag ``path`` is (:class:`BagStatus`)."""
    return open_bag(path).status


__all__ = [
    'BagError', 'BagLocation', 'BagMessage', 'BagStatus', 'BagWriter', 'DEFAULT_QOS_PROFILES', 'METADATA_FILE',
    'METADATA_KEY', 'OpenedBag', 'bag_info', 'bag_status', 'dump_metadata', 'has_footer', 'load_message_class',
    'locate_bag', 'message_definition', 'metadata_path', 'open_bag', 'qos_profiles_yaml', 'read_bag',
    'read_metadata',
    'storage_path', 'type_description_hash',
]
