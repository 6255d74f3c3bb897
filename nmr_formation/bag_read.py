"""Reading rosbag2 MCAP bags through the ``mcap`` package: :func:`open_bag`, :func:`read_bag`, :func:`bag_info`,
:func:`bag_status`.

One pass of ``mcap.stream_reader.StreamReader`` over the file (chunks emitted whole, then broken up with
their CRC checked by ``breakup_chunk``) indexes a bag: its schemas, channels and chunks, and per channel the
message count and the first and last log time.  The messages are then read chunk by chunk, as the library's
``SeekingReader`` reads them, merged into log-time order, so that a file without summary and footer (its
writer killed, or the disk full) reads like a closed one, holding at most the chunks whose log times overlap
in memory.  The pass ends quietly where such a file ends: inside the first record the file cut, at a chunk
that does not decompress or check, or at a tail of zeros (a crash before the file system wrote the data);
:class:`BagStatus` says which.  Files that are missing, empty, not MCAP, or MCAP without the ``ros2``
profile, and directories that hold no such bag raise :class:`BagError`.
"""
from __future__ import annotations

import heapq
import os
import struct
from typing import Any, Dict, Iterable, Iterator, List, NamedTuple, Optional, Tuple

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, DataEnd, Footer, Message, Schema
from mcap.stream_reader import StreamReader, breakup_chunk

from .bag_format import MCAP_MAGIC, METADATA_FILE, PROFILE, BagError, BagLocation, locate_bag
from .msg_types import load_message_class

_RECORD_HEADER = struct.Struct('<BQ')    # opcode, length: to tell a record the file cut from a corrupt one


class BagMessage(NamedTuple):
    """One message read from a bag; ``msg`` is deserialized unless read raw."""

    topic: str
    type_name: str
    log_time_ns: int
    publish_time_ns: int
    msg: Any


class _ChunkRef(NamedTuple):
    start_ns: int                      # the earliest log time in the chunk
    offset: int                        # of the chunk record
    channels: frozenset                # ids of the channels with messages in it


class _Index:
    """What one pass over a bag found: schemas, channels, chunk positions, the messages outside chunks,
    per-channel statistics and where the readable data end."""

    def __init__(self) -> None:
        self.schemas: Dict[int, Schema] = {}
        self.channels: Dict[int, Channel] = {}
        self.chunks: List[_ChunkRef] = []
        self.loose: List[Tuple[int, Message]] = []  # (offset, message) outside chunks: BagWriter writes none
        self.counts: Dict[int, int] = {}
        self.first_ns: Dict[int, int] = {}
        self.last_ns: Dict[int, int] = {}
        self.end = 0                    # offset just after the last complete record read
        self.footer = False             # the footer record was reached
        self.zero_tail = False          # the pass stopped at zero bytes (opcode 0 is not MCAP)
        self.corrupt: Optional[str] = None  # the pass stopped at this corrupt chunk (BagError's text)

    def add(self, record: Any) -> None:
        """A schema, channel or message record found in the data."""
        if isinstance(record, Schema):
            self.schemas[record.id] = record
        elif isinstance(record, Channel):
            self.channels[record.id] = record
        elif isinstance(record, Message):
            channel_id, log_time = record.channel_id, record.log_time
            self.counts[channel_id] = self.counts.get(channel_id, 0) + 1
            self.first_ns[channel_id] = min(self.first_ns.get(channel_id, log_time), log_time)
            self.last_ns[channel_id] = max(self.last_ns.get(channel_id, log_time), log_time)

    def add_chunk(self, records: List[Any], offset: int) -> None:
        for record in records:
            self.add(record)
        messages = [r for r in records if isinstance(r, Message)]
        if messages:
            self.chunks.append(_ChunkRef(min(m.log_time for m in messages), offset,
                                         frozenset(m.channel_id for m in messages)))


def _open_bag(path: Any) -> Tuple[Any, int]:
    """Open an MCAP file and check its magic; returns (file after the magic, size)."""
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
        if size == 0:
            raise BagError(f'{path}: empty file')
        magic = f.read(len(MCAP_MAGIC))
        if magic != MCAP_MAGIC:
            if MCAP_MAGIC.startswith(magic):
                raise BagError(f'{path}: truncated MCAP file (no header)')
            raise BagError(f'{path}: not an MCAP file')
    except BaseException:
        f.close()
        raise
    return f, size


def _record_at(f: Any, offset: int, size: int) -> Optional[Tuple[int, int]]:
    """(opcode, length) of the record at ``offset`` when the whole record is in the file; None when the file
    ends inside it."""
    head = os.pread(f.fileno(), _RECORD_HEADER.size, offset)
    if len(head) < _RECORD_HEADER.size:
        return None
    opcode, length = _RECORD_HEADER.unpack(head)
    return (opcode, length) if length <= size - offset - _RECORD_HEADER.size else None


def _corrupt(path: str, what: str, offset: int, err: Exception) -> str:
    return f'{path}: corrupt {what} record at offset {offset} ({type(err).__name__})'


def _records(f: Any, size: int) -> Iterator[Any]:
    """The library's stream of records from ``f``'s position, chunks emitted whole."""
    # record_size_limit: no record is longer than the file, so a garbled length never allocates more.
    return StreamReader(f, skip_magic=True, emit_chunks=True, record_size_limit=size).records


def _scan(path: Any, f: Any, size: int) -> _Index:
    """Index every complete record of a bag opened by :func:`_open_bag` (messages only counted, except those
    outside chunks); BagError for a header that is not a ROS 2 bag's or a corrupt schema, channel or message.

    Each record is checked to end where its length says; one that does not parse is skipped (the library's
    stream reader restarted after it) unless it is one of those, or a chunk: then the readable data end there.
    """
    path = os.fspath(path)
    index = _Index()
    first = _record_at(f, f.tell(), size)
    if first is None or first[0] != Opcode.HEADER:
        raise BagError(f'{path}: truncated or invalid MCAP file (no header record)')
    records = _records(f, size)
    try:
        header = next(records)
    except Exception as err:  # noqa: BLE001 - any parse failure of a complete record means corruption
        raise BagError(_corrupt(path, 'header', 0, err)) from None
    if header.profile != PROFILE:
        raise BagError(f'{path}: MCAP profile is {header.profile!r}, not a ROS 2 bag')
    index.end = f.tell()
    in_data = True
    while True:
        offset = index.end
        if size - offset >= _RECORD_HEADER.size and f.peek(1)[:1] == b'\0':
            index.zero_tail = True      # a file system that lost the data leaves zeros, never opcode 0
            break
        framed = _record_at(f, offset, size)
        if framed is None:
            break                       # the file ends inside this record (or at it): it was cut here
        opcode, length = framed
        end = offset + _RECORD_HEADER.size + length
        try:
            record = next(records)
            if f.tell() != end:
                raise ValueError('the record overruns its length')
            chunk_records = (breakup_chunk(record, validate_crc=True)
                             if isinstance(record, Chunk) and in_data else None)
        except StopIteration:
            break
        except Exception as err:  # noqa: BLE001 - any parse failure of a complete record means corruption
            try:
                what = Opcode(opcode).name.lower()
            except ValueError:
                what = f'opcode {opcode:#04x}'
            if opcode == Opcode.CHUNK and in_data:
                # A chunk that does not decompress or check is where the readable data end (a cut file whose
                # tail the file system filled with zeros, a write a full disk broke): stop there and say so.
                index.corrupt = _corrupt(path, what, offset, err)
                break
            if opcode in (Opcode.SCHEMA, Opcode.CHANNEL) or (opcode == Opcode.MESSAGE and in_data):
                raise BagError(_corrupt(path, what, offset, err)) from None
            f.seek(end)                 # a record this bag does not need: read on after it
            records = _records(f, size)
            index.end = end
            continue
        if isinstance(record, Footer):
            index.footer = True
            index.end = end
            break
        if isinstance(record, DataEnd):
            in_data = False             # the summary only repeats schemas and channels
        elif chunk_records is not None:
            index.add_chunk(chunk_records, offset)
        elif isinstance(record, (Schema, Channel)):
            index.add(record)
        elif isinstance(record, Message) and in_data:
            index.add(record)
            index.loose.append((offset, record))
        index.end = end
    return index


def _chunk_records(f: Any, offset: int) -> List[Any]:
    """The records of the chunk record at ``offset``, its CRC checked (as ``SeekingReader`` reads a chunk)."""
    f.seek(offset + _RECORD_HEADER.size)
    return breakup_chunk(Chunk.read(ReadDataStream(f)), validate_crc=True)


def _messages_in_log_order(f: Any, index: _Index, channel_ids: set) -> Iterator[Tuple[int, int, int, Message]]:
    """(log time, offset, i, message) of the messages on ``channel_ids`` in log-time order, file order
    breaking ties; only the chunks whose log times overlap are held at once.

    The same merge as ``SeekingReader.iter_messages(log_time_order=True)`` does over a summary's chunk
    index, on plain tuples: the library's queue compares its items in Python and costs twice the time.
    """
    sources = sorted([(c.start_ns, c.offset, None) for c in index.chunks if c.channels & channel_ids]
                     + [(m.log_time, offset, m) for offset, m in index.loose if m.channel_id in channel_ids],
                     key=lambda s: (s[0], s[1]))
    pending: List[Tuple[int, int, int, Message]] = []
    for start_ns, offset, loose in sources:
        while pending and pending[0][0] < start_ns:
            yield heapq.heappop(pending)
        if loose is not None:
            heapq.heappush(pending, (loose.log_time, offset, 0, loose))
            continue
        for i, record in enumerate(_chunk_records(f, offset)):
            if isinstance(record, Message) and record.channel_id in channel_ids:
                heapq.heappush(pending, (record.log_time, offset, i, record))
    while pending:
        yield heapq.heappop(pending)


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


def _channel_type(index: _Index, channel: Channel) -> str:
    schema = index.schemas.get(channel.schema_id)
    return schema.name if schema is not None else ''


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
        deserialize = None if raw else _Deserializer()
        return _iter_bag_messages(self.location.file, self._index, topics, deserialize)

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


def _iter_bag_messages(path: str, index: _Index, topics: Optional[Iterable[str]],
                       deserialize: Optional[_Deserializer]) -> Iterator[BagMessage]:
    wanted = None if topics is None else {topics} if isinstance(topics, str) else set(topics)
    channels = {cid: ch for cid, ch in index.channels.items() if wanted is None or ch.topic in wanted}
    try:
        f = open(path, 'rb')
    except OSError as err:
        raise BagError(f'{path}: cannot open: {err.strerror}') from None
    with f:
        for _, _, _, message in _messages_in_log_order(f, index, set(channels)):
            channel = channels[message.channel_id]
            type_name = _channel_type(index, channel)
            msg = message.data if deserialize is None else deserialize(type_name, message.data)
            yield BagMessage(channel.topic, type_name, message.log_time, message.publish_time, msg)


def bag_info(path: Any) -> Dict[str, Dict[str, Any]]:
    """Per-topic summary: {topic: {type, count, qos, type_hash, first_ns, last_ns}}.

    ``path`` is a bag directory or an MCAP file.  ``qos`` is the stored ``offered_qos_profiles``
    YAML text; ``first_ns``/``last_ns`` are log times (None for a topic without messages).
    """
    return open_bag(path).info()


def bag_status(path: Any) -> BagStatus:
    """How complete the bag ``path`` is (:class:`BagStatus`)."""
    return open_bag(path).status


__all__ = ['BagMessage', 'BagStatus', 'OpenedBag', 'bag_info', 'bag_status', 'open_bag', 'read_bag']
