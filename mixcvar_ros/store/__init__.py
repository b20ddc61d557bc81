"""The MCAP episode store: rosbag2-compatible bag directories, crash-safe writer and reader.

``BagWriter`` writes already-serialized CDR messages into a rosbag2 bag directory
(metadata.yaml version 9 + split ``.mcap`` files, profile ros2, full ros2msg schemas);
``BagReader`` reads a bag directory or a single ``.mcap`` file back, recovering what is
readable from damaged or truncated files. Neither needs rclpy. See ``docs/store.md``.
"""

from .bagfiles import BagFileInfo, TopicInfo
from .errors import (
    BagExistsError,
    DefinitionNotFoundError,
    StoreClosedError,
    StoreConfigError,
    StoreError,
    StoreWarning,
    UnknownTopicError,
)
from .msgdefs import full_definition, type_description_hash
from .reader import BagMessage, BagReader, FileReport, TopicSummary
from .writer import BagWriter, DroppedFile
from msg_schemas.qos_yaml import qos_profile_dict, qos_profile_yaml, qos_profiles_yaml

__all__ = [
    'BagExistsError', 'BagFileInfo', 'BagMessage', 'BagReader', 'BagWriter',
    'DefinitionNotFoundError', 'DroppedFile', 'FileReport', 'StoreClosedError',
    'StoreConfigError', 'StoreError', 'StoreWarning', 'TopicInfo', 'TopicSummary',
    'UnknownTopicError', 'full_definition', 'qos_profile_dict', 'qos_profile_yaml',
    'qos_profiles_yaml', 'type_description_hash',
]
