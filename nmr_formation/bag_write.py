"""Writing a rosbag2 (Jazzy) compatible MCAP bag: :class:`BagWriter` (no rclpy needed).

The writer closes a chunk at least every ``flush_interval`` seconds and hands it to the OS, so a writer
killed with SIGKILL leaves a file whose complete chunks can still be read (:mod:`nmr_formation.bag_read`).
The layout, the conventions and metadata.yaml are :mod:`nmr_formation.bag_format`'s.
"""
from __future__ import annotations

import os
import threading
import time
from typing import Any, Dict, List, Optional

import yaml
from mcap.writer import CompressionType, Writer

from .bag_format import (INFINITE_NS, MESSAGE_ENCODING, METADATA_KEY, METADATA_NAME, METADATA_VERSION, PROFILE,
                         ROS_DISTRO, SCHEMA_ENCODING, STORAGE_ID, BagError, dump_metadata, metadata_path,
                         storage_path)
from .msg_types import full_type_name, message_definition, type_description_hash
from .qos_yaml import DEFAULT_QOS_PROFILES

LIBRARY = 'nmr_formation.bag'                    # the MCAP header's library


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
            full_type = full_type_name(type_name)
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
