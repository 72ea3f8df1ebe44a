"""numpy <-> std_msgs / geometry_msgs conversions and ros2msg schema texts.

Conversions (:mod:`msg_helpers.conversions`)
    :func:`array_to_multiarray` / :func:`multiarray_to_array` for labelled
    row-major ``Float64MultiArray`` matrices, :func:`pack_record` /
    :func:`unpack_record` for several named arrays in one message, and
    preallocate/fill/parse helpers for the ``state``, ``command``,
    ``stiffness``, ``desired`` and ``/clock`` topics. Malformed messages raise
    :class:`MessageError`.

Schemas (:mod:`msg_helpers.schema`)
    :func:`schema_text` gives the ``ros2msg`` definition text that rosbag2
    stores in MCAP schemas; :func:`type_name_of` gives ``pkg/msg/Name``.
"""

from .conversions import (
    DONE_HEAD,
    DONE_ROW_LABEL,
    DONE_ROW_SIZE,
    FRAME_ID,
    MessageError,
    STATE_LABEL,
    STATE_SIZE,
    STIFFNESS_LABELS,
    array_to_multiarray,
    fill_clock,
    fill_command,
    fill_point,
    fill_state,
    fill_stiffness,
    make_clock_msg,
    make_command_msg,
    make_done_msg,
    make_point_msg,
    make_state_msg,
    make_stiffness_msg,
    multiarray_to_array,
    ns_to_time,
    pack_record,
    parse_clock,
    parse_command,
    parse_done,
    parse_point,
    parse_state,
    parse_stiffness,
    set_stamp,
    time_to_ns,
    unpack_record,
)
from .schema import (
    SchemaNotFoundError,
    find_interface_file,
    schema_text,
    type_hash,
    type_name_of,
)

__all__ = [
    'DONE_HEAD',
    'DONE_ROW_LABEL',
    'DONE_ROW_SIZE',
    'FRAME_ID',
    'MessageError',
    'STATE_LABEL',
    'STATE_SIZE',
    'STIFFNESS_LABELS',
    'SchemaNotFoundError',
    'array_to_multiarray',
    'fill_clock',
    'fill_command',
    'fill_point',
    'fill_state',
    'fill_stiffness',
    'find_interface_file',
    'make_clock_msg',
    'make_command_msg',
    'make_done_msg',
    'make_point_msg',
    'make_state_msg',
    'make_stiffness_msg',
    'multiarray_to_array',
    'ns_to_time',
    'pack_record',
    'parse_clock',
    'parse_command',
    'parse_done',
    'parse_point',
    'parse_state',
    'parse_stiffness',
    'schema_text',
    'set_stamp',
    'time_to_ns',
    'type_hash',
    'type_name_of',
    'unpack_record',
]
