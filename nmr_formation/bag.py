"""rosbag2 (Jazzy) compatible MCAP bags: one import for writing, reading and summarising them.

The concepts live in their own modules, re-exported here: the format's conventions, the bag directory
layout and metadata.yaml (:mod:`nmr_formation.bag_format`), message types (:mod:`nmr_formation.msg_types`),
the ``offered_qos_profiles`` YAML (:mod:`nmr_formation.qos_yaml`), the writer (:mod:`nmr_formation.bag_write`)
and the reader (:mod:`nmr_formation.bag_read`, through the ``mcap`` package's readers, also of files whose
writer was killed).  Writing and reading raw need no rclpy.
"""
from __future__ import annotations

from .core.config import DEFAULT_EXCLUDE
from .bag_format import (METADATA_FILE, METADATA_KEY, BagError, BagLocation, dump_metadata, has_footer,
                         locate_bag, metadata_path, read_metadata, storage_path)
from .bag_read import BagMessage, BagStatus, OpenedBag, bag_info, bag_status, open_bag, read_bag
from .bag_write import BagWriter
from .msg_types import load_message_class, message_definition, type_description_hash
from .qos_yaml import DEFAULT_QOS_PROFILES, qos_profiles_yaml


__all__ = [
    'BagError', 'BagLocation', 'BagMessage', 'BagStatus', 'BagWriter', 'DEFAULT_EXCLUDE', 'DEFAULT_QOS_PROFILES',
    'METADATA_FILE', 'METADATA_KEY', 'OpenedBag', 'bag_info', 'bag_status', 'dump_metadata', 'has_footer',
    'load_message_class', 'locate_bag', 'message_definition', 'metadata_path', 'open_bag', 'qos_profiles_yaml',
    'read_bag', 'read_metadata', 'storage_path', 'type_description_hash',
]
