"""Per-epoch MCAP bags, written the way rosbag2's MCAP storage writes them; no DDS, no rclpy.

The learner records one bag per epoch (``runs/<run>/bags/epoch_NNNN.mcap``); ``cpi2 inspect``
and ``cpi2 replay`` read them.  The package has four parts:

:mod:`~cpi2_ros.bags.writer`
    :class:`EpochBagWriter`: writes ``PATH.partial`` and renames it to ``PATH`` only once the
    file is finished and fsynced, so a finished-looking bag is always a complete one; the
    epoch metadata (as opened, and final) and a completion status go into MCAP metadata
    records (:data:`START_METADATA_NAME`, :data:`BAG_METADATA_NAME`, :data:`STATUS_METADATA_NAME`).
:mod:`~cpi2_ros.bags.layout`
    :class:`BagLayout`: the header, schema and channel records that every bag of a run shares,
    built once and written as bytes; :mod:`~cpi2_ros.bags.direct` writes an unindexed bag's
    whole file from them, without mcap's ``Writer``.
:mod:`~cpi2_ros.bags.reader`
    :func:`read_raw` (CDR bytes), :func:`read_messages` (decoded) and :func:`bag_summary`
    (topics, counts, metadata and whether the bag is complete); they read finished bags and
    truncated ``.partial`` files alike.
:mod:`~cpi2_ros.bags.rosbag2`
    What makes the file a rosbag2 bag: the ``ros2msg`` schemas, the channels' offered QoS
    profiles (:func:`format_qos_profiles`, :data:`QOS_PRESETS`) and type hashes, and the
    ``metadata.yaml`` document stored in the ``rosbag2`` metadata record (its text, as
    ``yaml.dump`` writes it, from :mod:`~cpi2_ros.bags.yaml_text`).

Other readers open the bags as they are: ``rosbags`` (0.11.9) with
``rosbags.rosbag2.Reader(path)`` and ``rosbags.highlevel.AnyReader([Path(path)])`` (both pick
their MCAP storage reader from the ``.mcap`` suffix and need no ``metadata.yaml``; AnyReader
builds its types from the embedded schemas), and ``ros2 bag info`` / ``ros2 bag play``
(Jazzy and later) given the ``.mcap`` path.
"""

from .layout import BagLayout
from .reader import bag_summary, message_class, read_messages, read_raw
from .rosbag2 import QOS_PRESETS, format_qos_profiles
from .writer import (
    BAG_METADATA_NAME,
    PARTIAL_SUFFIX,
    START_METADATA_NAME,
    STATUS_METADATA_NAME,
    EpochBagWriter,
)

__all__ = [
    'BAG_METADATA_NAME',
    'BagLayout',
    'EpochBagWriter',
    'PARTIAL_SUFFIX',
    'QOS_PRESETS',
    'START_METADATA_NAME',
    'STATUS_METADATA_NAME',
    'bag_summary',
    'format_qos_profiles',
    'message_class',
    'read_messages',
    'read_raw',
]
