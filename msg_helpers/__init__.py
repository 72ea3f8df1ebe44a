"""numpy <-> std_msgs / geometry_msgs conversions and ros2msg schema texts.

Codec (:mod:`msg_helpers.codec`, everything re-exported here)
    The graph's message layouts for D = 1, 2, 3; message objects (``make_*`` / ``fill_*`` /
    ``parse_*``, :func:`pack_record` / :func:`unpack_record`, labelled row-major
    ``Float64MultiArray`` matrices) and their bytes (``serialize_message`` as the reference,
    ``*_decoder`` fixed-template codecs as the fast path). Malformed messages raise
    :class:`MessageError`.

Schemas (:mod:`msg_helpers.schema`)
    :func:`schema_text` gives the ``ros2msg`` definition text that rosbag2
    stores in MCAP schemas; :func:`type_name_of` gives ``pkg/msg/Name``.
"""

# The package's interface is its two modules' public names, listed once, in each module.
from . import codec, schema
from .codec import *  # noqa: F401, F403
from .schema import *  # noqa: F401, F403

__all__ = sorted({*codec.__all__, *schema.__all__})
