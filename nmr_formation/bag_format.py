"""The rosbag2 (Jazzy) bag format as this project writes and reads it: conventions, layout, metadata.yaml.

A bag is a rosbag2 bag directory, as ``ros2 bag record -s mcap -o BAG`` writes it::

    BAG/metadata.yaml     rosbag2_bagfile_information (version 9), written when the bag is closed
    BAG/BAG_0.mcap        the messages (one storage file: this writer never splits)

:func:`storage_path` and :func:`metadata_path` name the two files; :func:`locate_bag` finds the MCAP file
of a bag given as its directory or as the file itself.  ``metadata.yaml`` holds the same metadata as the
file's final ``rosbag2`` metadata record.  A bag whose writer was killed has no ``metadata.yaml`` (and an
MCAP file without summary and footer): it is still read (:mod:`nmr_formation.bag_read`), and
``ros2 bag reindex BAG`` rebuilds the file for rosbag2.

The MCAP files follow the conventions of ``rosbag2_storage_mcap``:

* header profile ``ros2``; one schema per message type, encoded ``ros2msg`` with the
  "full dependency text" (:func:`nmr_formation.msg_types.message_definition`);
* one channel per topic, message encoding ``cdr``, with the channel metadata keys
  ``offered_qos_profiles`` (the publishers' QoS, YAML as rosbag2 Jazzy writes it:
  :mod:`nmr_formation.qos_yaml`) and ``topic_type_hash`` (``RIHS01_...``);
* a metadata record named ``rosbag2`` holding ``serialized_metadata`` (bag metadata
  version 9) and ``ROS_DISTRO``.

No rclpy is needed here.
"""
from __future__ import annotations

import os
from typing import Any, Dict, List, NamedTuple, Optional

import yaml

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
MCAP_MAGIC = b'\x89MCAP0\r\n'
INFINITE_NS = 2 ** 63 - 1


class BagError(Exception):
    """A bag cannot be written or read; the message is one human-readable line."""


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
