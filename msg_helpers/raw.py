"""The byte codecs, re-exported from :mod:`msg_helpers.codec` where they live."""

from .codec import (
    DoneDecoder,
    FixedLayout,
    RecordDecoder,
    RecordEncoder,
    cdr_padding,
    clock_decoder,
    command_decoder,
    point_decoder,
    start_decoder,
    state_decoder,
    stiffness_decoder,
)
from .codec import decode as deserialize

__all__ = [
    'DoneDecoder',
    'FixedLayout',
    'RecordDecoder',
    'RecordEncoder',
    'cdr_padding',
    'clock_decoder',
    'command_decoder',
    'deserialize',
    'point_decoder',
    'start_decoder',
    'state_decoder',
    'stiffness_decoder',
]
