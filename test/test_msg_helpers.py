"""Tests for msg_helpers: conversions, records, fixed topics, time and schemas.

Over 500 lines: every message layout of the package, each with its round trips, its malformed
inputs and its property tests, next to the shared strategies.
"""

import array
import math
import struct
import timeit

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import msg_helpers as mh
from msg_helpers import MessageError
from msg_helpers.schema import SEPARATOR, find_interface_file

from builtin_interfaces.msg import Time
from geometry_msgs.msg import AccelStamped, PointStamped
from rclpy.serialization import deserialize_message, serialize_message
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64MultiArray, Header, MultiArrayDimension

SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def roundtrip(msg):
    """Serialize to CDR and back, as a message crossing the graph does."""
    return deserialize_message(serialize_message(msg), type(msg))


def raw_multiarray(dims, data, offset=0):
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=lab, size=s, stride=st_) for lab, s, st_ in dims]
    msg.layout.data_offset = offset
    msg.data = array.array('d', data)
    return msg


# ----------------------------------------------------------- multiarrays

finite_or_not = st.floats(allow_nan=True, allow_infinity=True, width=64)
arrays = hnp.arrays(
    np.float64,
    hnp.array_shapes(min_dims=1, max_dims=4, min_side=0, max_side=5),
    elements=finite_or_not,
)
labels_st = st.text(
    st.characters(exclude_characters='\x00', exclude_categories=['Cs']), max_size=12
)


@pytest.mark.slow
@SETTINGS
@given(arrays, st.data())
def test_array_roundtrip_through_cdr(a, data):
    labels = data.draw(st.lists(labels_st, min_size=a.ndim, max_size=a.ndim))
    msg = roundtrip(mh.array_to_multiarray(a, labels))
    out = mh.multiarray_to_array(msg, expected_shape=a.shape, expected_labels=labels)
    assert out.shape == a.shape
    assert out.dtype == np.float64
    assert np.array_equal(out, a, equal_nan=True)
    assert [d.label for d in msg.layout.dim] == labels


def test_layout_matches_ros_documentation_example():
    msg = mh.array_to_multiarray(np.zeros((480, 640, 3)), ['height', 'width', 'channel'])
    got = [(d.label, d.size, d.stride) for d in msg.layout.dim]
    assert got == [('height', 480, 921600), ('width', 640, 1920), ('channel', 3, 3)]
    assert msg.layout.data_offset == 0
    assert len(msg.data) == 921600


def test_multiarray_element_addressing_follows_strides():
    a = np.arange(2 * 3 * 4, dtype=float).reshape(2, 3, 4)
    msg = mh.array_to_multiarray(a, 'ijk')
    s1, s2 = msg.layout.dim[1].stride, msg.layout.dim[2].stride
    for i, j, k in [(0, 0, 0), (1, 2, 3), (1, 0, 2)]:
        assert msg.data[s1 * i + s2 * j + k] == a[i, j, k]


def test_array_to_multiarray_fills_in_place():
    msg = mh.array_to_multiarray(np.zeros((3, 2)), ('r', 'c'))
    data_before, dims_before = msg.data, list(msg.layout.dim)
    out = mh.array_to_multiarray(np.ones((3, 2)), ('r', 'c'), msg)
    assert out is msg
    assert msg.data is data_before, 'same-size data must be overwritten in place'
    assert all(a is b for a, b in zip(msg.layout.dim, dims_before))
    assert list(msg.data) == [1.0] * 6
    mh.array_to_multiarray(np.ones((4,)), ('n',), msg)  # shape change reallocates
    assert mh.multiarray_to_array(msg).shape == (4,)


def test_multiarray_result_is_a_copy():
    msg = mh.array_to_multiarray(np.zeros(3), ['n'])
    out = mh.multiarray_to_array(msg)
    out[0] = 5.0
    assert msg.data[0] == 0.0


def test_array_to_multiarray_rejects_bad_arguments():
    with pytest.raises(ValueError, match='at least one dimension'):
        mh.array_to_multiarray(np.float64(1.0), [])
    with pytest.raises(ValueError, match='labels'):
        mh.array_to_multiarray(np.zeros((2, 2)), ['rows'])
    with pytest.raises(ValueError, match='NUL'):
        mh.array_to_multiarray(np.zeros(2), ['a\x00b'])
    with pytest.raises(ValueError, match='UTF-8'):
        mh.array_to_multiarray(np.zeros(2), ['\ud800'])


def test_no_dims_reads_as_flat_vector():
    msg = Float64MultiArray(data=[1.0, 2.0, 3.0])
    assert mh.multiarray_to_array(msg).tolist() == [1.0, 2.0, 3.0]


@pytest.mark.parametrize(
    'dims, n, offset, expected, reason',
    [
        ([('r', 2, 4), ('c', 2, 3)], 4, 0, None, 'stride 3, expected 2'),
        ([('r', 2, 5), ('c', 2, 2)], 4, 0, None, 'stride 5, expected 4'),
        ([('r', 2, 4), ('c', 2, 2)], 5, 0, None, 'describes 4 elements but data has 5'),
        ([('r', 2, 4), ('c', 2, 2)], 4, 1, None, 'data_offset must be 0'),
        ([('r', 2, 4), ('c', 2, 2)], 4, 0, (2, 3), 'expected shape (2, 3), got (2, 2)'),
        ([('r', 2, 4), ('c', 2, 2)], 4, 0, (2,), 'expected shape'),
        ([('n', 3, 3)], 2, 0, None, 'describes 3 elements but data has 2'),
    ],
)
def test_multiarray_malformed_layouts(dims, n, offset, expected, reason):
    msg = raw_multiarray(dims, [0.0] * n, offset)
    with pytest.raises(MessageError, match=reason.replace('(', r'\(').replace(')', r'\)')):
        mh.multiarray_to_array(roundtrip(msg), expected_shape=expected)


def test_multiarray_expected_shape_wildcard_and_labels():
    msg = mh.array_to_multiarray(np.zeros((7, 2)), ('p', 'd'))
    assert mh.multiarray_to_array(msg, (None, 2)).shape == (7, 2)
    with pytest.raises(MessageError, match='labels'):
        mh.multiarray_to_array(msg, expected_labels=('rows', 'cols'))


class Junk:
    """An object with arbitrary attributes, like a message with check_fields off."""

    def __init__(self, **kw):
        self.__dict__.update(kw)


garbage = st.one_of(
    st.none(),
    st.integers(-5, 2**40),
    st.floats(),
    st.text(max_size=4),
    st.lists(st.integers(-3, 3), max_size=3),
    st.booleans(),
)


@SETTINGS
@given(
    st.lists(
        st.tuples(st.text(max_size=6), st.integers(0, 2**32 - 1), st.integers(0, 2**32 - 1)),
        max_size=5,
    ),
    st.lists(st.floats(width=64), max_size=40),
    st.integers(0, 2**32 - 1),
)
@pytest.mark.slow
def test_fuzz_multiarray_layouts_raise_only_message_error(dims, data, offset):
    # small sizes/strides are drawn often enough by shrinking towards 0
    msg = roundtrip(raw_multiarray(dims, data, offset))
    try:
        out = mh.multiarray_to_array(msg)
    except MessageError as exc:
        assert str(exc)
    else:
        assert out.size == len(data)
        assert offset == 0
        assert out.shape == (tuple(s for _, s, _ in dims) if dims else (len(data),))


@SETTINGS
@given(garbage, garbage, garbage, garbage, garbage)
def test_fuzz_garbage_objects_raise_only_message_error(label, size, stride, offset, data):
    dim = Junk(label=label, size=size, stride=stride)
    msg = Junk(layout=Junk(dim=[dim], data_offset=offset), data=data)
    for fn in (mh.multiarray_to_array, mh.unpack_record, mh.parse_state, mh.parse_stiffness):
        with pytest.raises(MessageError):
            fn(msg)
    for bad in (None, 3, 'x', Junk(layout=None, data=[]), Junk(layout=Junk(dim=5))):
        for fn in (
            mh.multiarray_to_array,
            mh.unpack_record,
            mh.parse_state,
            mh.parse_command,
            mh.parse_point,
            mh.parse_clock,
        ):
            with pytest.raises(MessageError):
                fn(bad)


# --------------------------------------------------------------- records

names = st.from_regex(r'[A-Za-z_][A-Za-z0-9_]{0,8}', fullmatch=True)
field_values = st.one_of(
    hnp.arrays(
        np.float64,
        hnp.array_shapes(min_dims=1, max_dims=3, min_side=0, max_side=4),
        elements=finite_or_not,
    ),
    st.floats(allow_nan=False, width=64),
    st.integers(-(2**40), 2**40),
)
kinds = st.text(
    st.characters(exclude_characters=':\x00', exclude_categories=['Cs']), min_size=1, max_size=10
)


@pytest.mark.slow
@SETTINGS
@given(kinds, st.dictionaries(names, field_values, max_size=6))
def test_record_roundtrip_through_cdr(kind, fields):
    msg = roundtrip(mh.pack_record(kind, fields))
    got_kind, got = mh.unpack_record(msg)
    assert got_kind == kind
    assert list(got) == list(fields)
    for name, value in fields.items():
        want = np.asarray(value, dtype=np.float64)
        want = want.reshape(1) if want.ndim == 0 else want
        assert got[name].shape == want.shape
        assert np.array_equal(got[name], want, equal_nan=True)


def test_record_layout_convention():
    msg = mh.pack_record(
        'policy', {'mu': np.zeros((10, 2)), 'K': np.zeros((10, 2, 2)), 'rollout_id': 7}
    )
    dims = [(d.label, d.size, d.stride) for d in msg.layout.dim]
    assert dims == [
        ('policy', 61, 61),
        ('mu:10x2', 20, 20),
        ('K:10x2x2', 40, 40),
        ('rollout_id:1', 1, 1),
    ]
    assert msg.layout.data_offset == 0
    assert msg.data[-1] == 7.0


def test_pack_record_in_place_and_segments_are_copies():
    msg = mh.pack_record('r', {'a': [1.0, 2.0]})
    data = msg.data
    assert mh.pack_record('r', {'a': [3.0, 4.0]}, msg) is msg
    assert msg.data is data and list(data) == [3.0, 4.0]
    _, fields = mh.unpack_record(msg)
    fields['a'][0] = 99.0
    assert msg.data[0] == 3.0


def test_empty_record():
    kind, fields = mh.unpack_record(roundtrip(mh.pack_record('ping', {})))
    assert kind == 'ping' and fields == {}


@pytest.mark.parametrize(
    'kind, fields',
    [('', {}), ('a:b', {}), ('a\x00', {}), ('ok', {'1x': 1}), ('ok', {'a:b': 1}), ('ok', {'': 1})],
)
def test_pack_record_rejects_bad_names(kind, fields):
    with pytest.raises(ValueError):
        mh.pack_record(kind, fields)


@pytest.mark.parametrize(
    'dims, n, reason',
    [
        ([], 0, 'no dims'),
        ([('r', 3, 3), ('a:2', 2, 2)], 2, 'must equal len'),
        ([('r', 2, 3), ('a:2', 2, 2)], 2, 'must equal len'),
        ([('r', 2, 2), ('a', 2, 2)], 2, 'is not "name:AxB'),
        ([('r', 2, 2), ('a:2y1', 2, 2)], 2, 'is not "name:AxB'),
        ([('r', 2, 2), ('9a:2', 2, 2)], 2, 'is not "name:AxB'),
        ([('r', 2, 2), ('a:', 2, 2)], 2, 'is not "name:AxB'),
        ([('r', 2, 2), ('a:02', 2, 2)], 2, 'is not "name:AxB'),
        ([('r', 4, 4), ('a:2', 2, 2), ('a:2', 2, 2)], 4, 'duplicate field name'),
        ([('r', 4, 4), ('a:2x2', 3, 3)], 4, 'has 4 elements but dim'),
        ([('r', 4, 4), ('a:2x2', 4, 1)], 4, 'has 4 elements but dim'),
        ([('r', 5, 5), ('a:2x2', 4, 4)], 5, 'segments hold 4 elements but data has 5'),
        ([('r', 3, 3), ('a:2', 2, 2), ('b:2', 2, 2)], 3, 'segments hold'),
        ([('', 0, 0)], 0, 'kind'),
        ([('x:y', 0, 0)], 0, 'kind'),
    ],
)
def test_unpack_record_malformed(dims, n, reason):
    with pytest.raises(MessageError, match=reason):
        mh.unpack_record(roundtrip(raw_multiarray(dims, [0.0] * n)))


def test_unpack_record_rejects_data_offset():
    msg = mh.pack_record('r', {'a': [1.0]})
    msg.layout.data_offset = 1
    with pytest.raises(MessageError, match='data_offset'):
        mh.unpack_record(msg)


segment_labels = st.one_of(
    st.builds(
        lambda n, s: f'{n}:{"x".join(map(str, s))}',
        names,
        st.lists(st.integers(0, 4), min_size=1, max_size=3),
    ),
    st.text(max_size=8),
)


@SETTINGS
@given(
    st.text(max_size=5),
    st.integers(0, 40),
    st.integers(0, 40),
    st.lists(st.tuples(segment_labels, st.integers(0, 20), st.integers(0, 20)), max_size=5),
    st.integers(0, 40),
)
@pytest.mark.slow
def test_fuzz_record_layouts_raise_only_message_error(kind, size0, stride0, segs, n):
    msg = roundtrip(raw_multiarray([(kind, size0, stride0)] + segs, [1.0] * n))
    try:
        got_kind, fields = mh.unpack_record(msg)
    except MessageError as exc:
        assert str(exc)
    else:
        assert got_kind == msg.layout.dim[0].label and size0 == stride0 == n
        assert sum(v.size for v in fields.values()) == n
        assert len(fields) == len(segs)


# ----------------------------------------------------------------- state

vec2 = st.lists(st.floats(allow_nan=False, width=64), min_size=2, max_size=2)


@SETTINGS
@given(
    st.integers(0, 2**40),
    st.integers(0, 2**31),
    st.floats(0, 1e6),
    vec2,
    vec2,
    st.sampled_from(['numpy', 'list', 'tuple']),
)
def test_state_roundtrip(rollout_id, step, t, x, v, kind):
    conv = {'numpy': np.array, 'list': list, 'tuple': tuple}[kind]
    msg = mh.make_state_msg()
    buffer = msg.data
    assert mh.fill_state(msg, rollout_id, step, t, conv(x), conv(v)) is msg
    assert msg.data is buffer, 'fill_state must write in place'
    rid, stp, tt, xx, vv = mh.parse_state(roundtrip(msg))
    assert (rid, stp, tt) == (rollout_id, step, t)
    assert type(rid) is int and type(stp) is int and type(tt) is float
    assert xx.tolist() == list(x) and vv.tolist() == list(v)
    assert xx.shape == (2,) and vv.shape == (2,)


def test_state_layout():
    msg = mh.make_state_msg()
    assert [(d.label, d.size, d.stride) for d in msg.layout.dim] == [
        ('rollout_id,step,t,x,y,vx,vy', 7, 7)
    ]
    assert msg.layout.data_offset == 0 and len(msg.data) == 7
    assert mh.multiarray_to_array(msg).shape == (7,)


def test_state_malformed():
    good = mh.fill_state(mh.make_state_msg(), 1, 2, 0.5, [0.0, 0.0], [0.0, 0.0])
    bad = roundtrip(good)
    bad.data = array.array('d', [1.0] * 6)
    with pytest.raises(MessageError, match='7 elements'):
        mh.parse_state(bad)
    bad = roundtrip(good)
    bad.layout.dim[0].label = 'x,y'
    with pytest.raises(MessageError, match='state dim'):
        mh.parse_state(bad)
    bad = roundtrip(good)
    bad.layout.dim.append(MultiArrayDimension(label='extra', size=1, stride=1))
    with pytest.raises(MessageError, match='exactly one dim'):
        mh.parse_state(bad)
    for rid in (1.5, math.nan, math.inf):
        bad = roundtrip(good)
        bad.data[0] = rid
        with pytest.raises(MessageError):
            mh.parse_state(bad)
    with pytest.raises(MessageError):
        mh.parse_state(mh.make_command_msg())


def test_fill_state_repairs_a_replaced_buffer():
    msg = mh.make_state_msg()
    msg.data = [0.0]
    mh.fill_state(msg, 1, 2, 3.0, [4.0, 5.0], [6.0, 7.0])
    assert list(roundtrip(msg).data) == [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0]


# ------------------------------------------------------ command & others


@SETTINGS
@given(st.integers(0, (2**31 - 1) * 10**9), vec2, st.sampled_from([np.array, list, tuple]))
def test_command_roundtrip(stamp_ns, a, conv):
    msg = mh.make_command_msg()
    assert mh.fill_command(msg, stamp_ns, conv(a)) is msg
    back = roundtrip(msg)
    assert back.header.frame_id == 'world'
    got_ns, got_a = mh.parse_command(back)
    assert got_ns == stamp_ns
    assert got_a.tolist() == list(a)
    assert back.accel.linear.z == 0.0
    assert (back.accel.angular.x, back.accel.angular.y, back.accel.angular.z) == (0, 0, 0)


def test_integer_inputs_are_stored_as_floats():
    # rclpy's C converter reads float fields with PyFloat_AS_DOUBLE: an int would be garbage
    c = roundtrip(mh.fill_command(mh.make_command_msg(), np.int64(5), np.array([3, -4])))
    assert mh.parse_command(c)[1].tolist() == [3.0, -4.0]
    assert mh.parse_command(c)[0] == 5
    p = roundtrip(mh.fill_point(mh.make_point_msg(), 7, [1, 2]))
    assert mh.parse_point(p)[1].tolist() == [1.0, 2.0]
    k = roundtrip(mh.fill_stiffness(mh.make_stiffness_msg(), np.array([[1, 2], [3, 4]])))
    assert mh.parse_stiffness(k).tolist() == [[1.0, 2.0], [3.0, 4.0]]


@SETTINGS
@given(hnp.arrays(np.float64, (2, 2), elements=st.floats(allow_nan=False, width=64)))
def test_stiffness_roundtrip(K):
    msg = mh.make_stiffness_msg()
    buffer = msg.data
    mh.fill_stiffness(msg, K)
    assert msg.data is buffer
    back = roundtrip(msg)
    assert [(d.label, d.size, d.stride) for d in back.layout.dim] == [
        ('rows', 2, 4),
        ('cols', 2, 2),
    ]
    assert np.array_equal(mh.parse_stiffness(back), K)


def test_stiffness_parse_rejects_other_shapes():
    with pytest.raises(MessageError, match='expected shape'):
        mh.parse_stiffness(mh.array_to_multiarray(np.zeros((3, 3)), ('rows', 'cols')))
    with pytest.raises(MessageError, match='labels'):
        mh.parse_stiffness(mh.array_to_multiarray(np.zeros((2, 2)), ('a', 'b')))


@SETTINGS
@given(st.integers(0, (2**31 - 1) * 10**9), vec2)
def test_point_roundtrip(stamp_ns, p):
    back = roundtrip(mh.fill_point(mh.make_point_msg(), stamp_ns, np.array(p)))
    assert back.header.frame_id == 'world' and back.point.z == 0.0
    got_ns, got_p = mh.parse_point(back)
    assert got_ns == stamp_ns and got_p.tolist() == p


@SETTINGS
@given(st.integers(0, (2**31 - 1) * 10**9 + 999_999_999))
def test_clock_roundtrip(ns):
    msg = mh.make_clock_msg()
    assert mh.fill_clock(msg, ns) is msg
    assert mh.parse_clock(roundtrip(msg)) == ns


# ------------------------------------------------------------------ time

int32_ns = st.integers(-(2**31) * 10**9, (2**31 - 1) * 10**9 + 999_999_999)


@SETTINGS
@given(int32_ns)
def test_time_roundtrip(ns):
    t = mh.ns_to_time(ns)
    assert isinstance(t, Time)
    assert 0 <= t.nanosec < 10**9
    assert mh.time_to_ns(roundtrip(t)) == ns
    h = Header()
    mh.set_stamp(h, ns)
    assert mh.time_to_ns(roundtrip(h).stamp) == ns
    t2 = Time()
    mh.set_stamp(t2, np.int64(ns))
    assert type(t2.sec) is int and mh.time_to_ns(roundtrip(t2)) == ns


def test_ns_to_time_range():
    with pytest.raises(ValueError, match='int32'):
        mh.ns_to_time(2**31 * 10**9)
    assert (mh.ns_to_time(-1).sec, mh.ns_to_time(-1).nanosec) == (-1, 999_999_999)


def test_parse_command_rejects_invalid_stamp():
    msg = mh.make_command_msg()
    msg.header.stamp.nanosec = 2 * 10**9
    with pytest.raises(MessageError, match='stamp'):
        mh.parse_command(msg)


# --------------------------------------------------------------- schemas

TYPES = [
    'std_msgs/msg/Float64MultiArray',
    'geometry_msgs/msg/AccelStamped',
    'geometry_msgs/msg/PointStamped',
    'rosgraph_msgs/msg/Clock',
]


def read_msg(name):
    return find_interface_file(name).read_text()


def test_schema_text_matches_rosbag2_format_exactly():
    # what rosbag2's LocalMessageDefinitionSource produces: verbatim files, deps
    # named as referenced, sorted per definition, depth first, "\n" + 80 '=' + MSG:
    sep = '\n' + '=' * 80 + '\nMSG: '
    expected = (
        read_msg('geometry_msgs/msg/AccelStamped')
        + sep
        + 'geometry_msgs/Accel\n'
        + read_msg('geometry_msgs/msg/Accel')
        + sep
        + 'geometry_msgs/Vector3\n'
        + read_msg('geometry_msgs/msg/Vector3')
        + sep
        + 'std_msgs/Header\n'
        + read_msg('std_msgs/msg/Header')
        + sep
        + 'builtin_interfaces/Time\n'
        + read_msg('builtin_interfaces/msg/Time')
    )
    assert mh.schema_text('geometry_msgs/msg/AccelStamped') == expected
    assert SEPARATOR == '=' * 80
    fma = mh.schema_text('std_msgs/msg/Float64MultiArray')
    assert fma.startswith(read_msg('std_msgs/msg/Float64MultiArray'))
    headers = [line for line in fma.splitlines() if line.startswith('MSG: ')]
    assert headers == ['MSG: std_msgs/MultiArrayLayout', 'MSG: std_msgs/MultiArrayDimension']
    assert fma.count('\n' + '=' * 80 + '\n') == 2
    # each dependency appears once even when referenced twice
    clock = mh.schema_text('rosgraph_msgs/msg/Clock')
    assert clock.count('MSG: builtin_interfaces/Time') == 1


def test_schema_text_is_cached_and_accepts_short_names():
    assert mh.schema_text(TYPES[0]) is mh.schema_text(TYPES[0])
    assert mh.schema_text('std_msgs/Float64MultiArray') == mh.schema_text(TYPES[0])


@pytest.mark.parametrize('type_name', TYPES)
def test_schema_text_decodable_by_mcap_ros2_and_rosbags(type_name):
    from mcap_ros2._dynamic import generate_dynamic
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    decoders = generate_dynamic(type_name, mh.schema_text(type_name))
    assert type_name in decoders
    typestore = get_typestore(Stores.EMPTY)
    typestore.register(get_types_from_msg(mh.schema_text(type_name), type_name))
    # the RIHS01 hash covers every field of every nested type: an exact fidelity check
    assert mh.type_hash(type_name).startswith('RIHS01_')
    assert typestore.hash_rihs01(type_name) == mh.type_hash(type_name)


def test_schema_errors():
    with pytest.raises(mh.SchemaNotFoundError):
        mh.schema_text('std_msgs/msg/DoesNotExist')
    with pytest.raises(ValueError):
        mh.schema_text('not a type')
    assert mh.type_hash('std_msgs/msg/DoesNotExist') == ''


def test_type_name_of():
    assert mh.type_name_of(Float64MultiArray) == 'std_msgs/msg/Float64MultiArray'
    assert mh.type_name_of(AccelStamped()) == 'geometry_msgs/msg/AccelStamped'
    assert mh.type_name_of(PointStamped) == 'geometry_msgs/msg/PointStamped'
    assert mh.type_name_of(Clock()) == 'rosgraph_msgs/msg/Clock'
    with pytest.raises(TypeError):
        mh.type_name_of(dict)


# ------------------------------------------------------------ performance


@pytest.mark.slow
def test_measure_fill_speed():
    """Print per-call costs of the hot-path helpers (informational)."""
    x, v = np.array([0.1, 0.2]), np.array([0.3, 0.4])
    state, cmd, k, clock = (
        mh.make_state_msg(),
        mh.make_command_msg(),
        mh.make_stiffness_msg(),
        mh.make_clock_msg(),
    )
    K = np.eye(2)
    n = 20000
    for name, fn in [
        ('fill_state', lambda: mh.fill_state(state, 3, 17, 0.25, x, v)),
        (
            'msg.data = list (for comparison)',
            lambda: setattr(state, 'data', [3.0, 17.0, 0.25, *x.tolist(), *v.tolist()]),
        ),
        ('fill_command', lambda: mh.fill_command(cmd, 123456789, x)),
        ('fill_stiffness', lambda: mh.fill_stiffness(k, K)),
        ('fill_clock', lambda: mh.fill_clock(clock, 123456789)),
        ('parse_state', lambda: mh.parse_state(state)),
    ]:
        cost = min(timeit.repeat(fn, number=n, repeat=3)) / n
        print(f'{name}: {cost * 1e9:.0f} ns')
    assert mh.parse_state(state)[0] == 3


# ------------------------------------------------------------ raw (CDR) decoders


def _raw_batch(rng, n=40):
    """Return serialized state and command messages, as raw subscriptions receive them."""
    s, c = mh.make_state_msg(), mh.make_command_msg()
    states, commands = [], []
    for i in range(n):
        x, v, a = rng.normal(0, 1, 2), rng.normal(0, 1, 2), rng.normal(0, 50, 2)
        t_ns = 10**9 * 7 + 2_000_000 * i
        states.append(serialize_message(mh.fill_state(s, 3, i, t_ns / 1e9, x, v)))
        commands.append(serialize_message(mh.fill_command(c, t_ns, a)))
    return states, commands


def test_decode_many_equals_decode_one_by_one():
    from msg_helpers.raw import command_decoder, state_decoder

    states, commands = _raw_batch(np.random.default_rng(0))
    for dec, datas in ((state_decoder(), states), (command_decoder(), commands)):
        stamps, values, errors = dec.decode_many(datas)
        assert errors == []
        one = [dec.decode(d) for d in datas]
        assert np.array_equal(values, np.array([v for _, v in one]))
        assert stamps.tolist() == [-1 if st is None else st for st, _ in one]
    assert stamps[5] == 7 * 10**9 + 10_000_000


def test_decode_many_isolates_malformed_messages():
    """Garbage, a wrong layout and a bad stamp each give an error at their index; rest decode."""
    from msg_helpers.raw import command_decoder, state_decoder

    states, commands = _raw_batch(np.random.default_rng(1), 10)
    bad = list(states)
    bad[2] = b"\x00\x01\x00\x00garbage"
    bad[4] = states[4][:-8]  # truncated
    relabel = mh.make_state_msg()
    relabel.layout.dim[0].label = "other"  # a valid Float64MultiArray, but not a state
    bad[6] = serialize_message(relabel)
    dec = state_decoder()
    _, values, errors = dec.decode_many(bad)
    assert sorted(i for i, _ in errors) == [2, 4, 6]
    assert all(isinstance(e, MessageError) for _, e in errors)
    assert np.isnan(values[[2, 4, 6]]).all()
    good = [0, 1, 3, 5, 7, 8, 9]
    assert np.array_equal(values[good], np.array([dec.decode(states[i])[1] for i in good]))
    cmd = bytearray(commands[3])
    cmd[8:12] = (2 * 10**9).to_bytes(4, "little")  # nanosec >= 1e9
    stamps, _, errors = command_decoder().decode_many([commands[0], bytes(cmd)])
    assert [i for i, _ in errors] == [1] and stamps[1] == -1 and stamps[0] == 7 * 10**9
    assert state_decoder().decode_many([])[1].shape == (0, 7)


def test_fast_path_ignores_cdr_padding_garbage():
    """Read bytes whose alignment padding differs (the serializer leaves it uninitialised).

    Bytes from another process differ there, and must still be read by the fast path (not by
    the much slower deserializer).
    """
    from msg_helpers.raw import cdr_padding, command_decoder, state_decoder, stiffness_decoder

    states, commands = _raw_batch(np.random.default_rng(2), 3)
    stiff = serialize_message(mh.fill_stiffness(mh.make_stiffness_msg(), ((1.0, 2.0), (2.0, 3.0))))
    for dec, data, template in (
        (state_decoder(), states[1], mh.make_state_msg()),
        (command_decoder(), commands[1], mh.make_command_msg()),
        (stiffness_decoder(), stiff, mh.make_stiffness_msg()),
    ):
        size, pads = cdr_padding(template)
        assert size == len(data) and pads  # each of these layouts has padding
        dirty = bytearray(data)
        for i in pads:
            dirty[i] = 0xA5
        fallbacks = []
        fallback, dec._fallback = dec._fallback, lambda m: fallbacks.append(m) or fallback(m)
        assert np.array_equal(dec.decode(bytes(dirty))[1], dec.decode(data)[1])
        assert np.array_equal(dec.decode_many([bytes(dirty)])[1], dec.decode_many([data])[1])
        assert fallbacks == []
        dirty[dec._segments[-1][1] - 1] ^= 0xFF  # a constant byte: the checked path decides
        errors = dec.decode_many([bytes(dirty)])[2]
        assert fallbacks or errors


def test_cdr_padding_walk_matches_the_serializer():
    from geometry_msgs.msg import PoseStamped, WrenchStamped
    from std_msgs.msg import Header, Int8MultiArray, String, UInt64MultiArray

    from msg_helpers.raw import cdr_padding

    for msg in (
        String(),
        String(data="abcdefg"),
        UInt64MultiArray(),
        UInt64MultiArray(data=[1]),
        mh.make_state_msg(),
        mh.make_command_msg(),
        mh.make_clock_msg(),
        PoseStamped(),
        Int8MultiArray(data=[1, 2, 3]),
        Header(frame_id="a"),
        WrenchStamped(),
        mh.pack_record("cdmp", {"mu": np.zeros((3, 2))}),
    ):
        assert cdr_padding(msg)[0] == len(serialize_message(msg)), type(msg).__name__


# ------------------------------------------------------------ rollout/done


def test_done_message_round_trip_and_layout():
    rows = np.random.default_rng(3).normal(size=(5, 7))
    msg = mh.make_done_msg(12, 0, (1.0, 2.0, 3.0, 4.0), rows)
    assert msg.layout.data_offset == mh.DONE_HEAD == 7
    assert [(d.label, d.size, d.stride) for d in msg.layout.dim] == [
        ("step", 5, 35),
        (mh.DONE_ROW_LABEL, 7, 7),
    ]
    back = deserialize_message(serialize_message(msg), type(msg))
    rid, status, final, got = mh.parse_done(back)
    assert (rid, status) == (12, 0) and final.tolist() == [1.0, 2.0, 3.0, 4.0]
    assert np.array_equal(got, rows)
    empty = mh.parse_done(mh.make_done_msg(3, 3, (0, 0, 0, 0), []))
    assert empty[3].shape == (0, 7) and empty[1] == 3


@pytest.mark.parametrize(
    "damage", ["offset", "label", "count", "steps", "rid", "nan_head", "dims"]
)
def test_done_message_malformed(damage):
    msg = mh.make_done_msg(12, 0, (1.0, 2.0, 3.0, 4.0), np.zeros((3, 7)))
    if damage == "offset":
        msg.layout.data_offset = 0
    elif damage == "label":
        msg.layout.dim[1].label = "x,y"
    elif damage == "count":
        msg.data = list(msg.data)[:-1]
    elif damage == "steps":
        d = list(msg.data)
        d[2] = 4.0
        msg.data = d
    elif damage == "rid":
        d = list(msg.data)
        d[0] = 1.5
        msg.data = d
    elif damage == "nan_head":
        d = list(msg.data)
        d[1] = float("nan")
        msg.data = d
    else:
        msg.layout.dim = msg.layout.dim[:1]
    with pytest.raises(MessageError):
        mh.parse_done(msg)


# ------------------------------------------------------------ record / report / start fast paths


def _policy_bytes(rid: float, mu, token: float = 0.0) -> bytes:
    fields = {
        "rollout_id": np.array([rid]),
        "n_steps": np.array([250.0]),
        "mu": np.asarray(mu, float),
        "K": np.tile(np.eye(2), (len(mu), 1, 1)) * 100.0,
        "token": np.array([token]),
    }
    return serialize_message(mh.pack_record("cdmp", fields))


def test_record_decoder_equals_unpack_record_on_both_paths():
    """Decode a repeated record layout the checked way first, then from the bytes.

    The next ones are sliced from the bytes, with the same result as unpack_record, in fresh
    writable arrays.
    """
    from std_msgs.msg import Float64MultiArray

    from msg_helpers.raw import RecordDecoder

    rng = np.random.default_rng(5)
    dec = RecordDecoder()
    checked = []
    unpack = mh.unpack_record
    for i in range(4):
        data = _policy_bytes(i + 1, rng.normal(size=(3, 2)))
        kind, fields = dec.decode(data)
        want_kind, want = unpack(deserialize_message(data, Float64MultiArray))
        assert kind == want_kind == "cdmp" and list(fields) == list(want)
        for name in want:
            assert fields[name].shape == want[name].shape and np.array_equal(
                fields[name], want[name]
            )
            assert fields[name].flags.writeable
        checked.append(dec._fixed is not None and dec._fixed._matches(data))
    assert checked == [True] * 4  # the layout was learnt from the first record
    # another layout (one basis more) is read by the checked path, then becomes the fast one
    other = _policy_bytes(9, np.ones((4, 2)))
    assert not dec._fixed._matches(other)
    assert dec.decode(other)[1]["mu"].shape == (4, 2) and dec._fixed._matches(other)


def test_record_decoder_rejects_garbage_and_bad_layouts():
    from msg_helpers.raw import RecordDecoder

    dec = RecordDecoder()
    good = _policy_bytes(1, np.zeros((3, 2)))
    dec.decode(good)
    for bad in (b"", b"\x00\x01\x00\x00garbage", good[:-8], good[:40]):
        with pytest.raises(MessageError):
            dec.decode(bad)
    relabel = mh.pack_record("cdmp", {"mu": np.zeros((3, 2))})
    relabel.layout.dim[1].label = "mu:3x3"  # shape and count disagree
    with pytest.raises(MessageError):
        dec.decode(serialize_message(relabel))
    assert dec.decode(good)[1]["mu"].shape == (3, 2)  # a rejected record leaves the decoder usable


def test_done_decoder_equals_parse_done():
    from std_msgs.msg import Float64MultiArray

    from msg_helpers.raw import DoneDecoder

    rng = np.random.default_rng(6)
    dec = DoneDecoder(5)
    rows = rng.normal(size=(5, 7))
    data = serialize_message(mh.make_done_msg(12, 0, (1.0, 2.0, 3.0, 4.0), rows))
    assert dec._fixed._matches(data)
    got, want = dec.decode(data), mh.parse_done(deserialize_message(data, Float64MultiArray))
    assert got[:2] == want[:2] == (12, 0)
    assert (
        np.array_equal(got[2], want[2]) and np.array_equal(got[3], rows) and got[3].flags.writeable
    )
    # an aborted rollout reports fewer steps: the checked path reads it
    short = serialize_message(mh.make_done_msg(13, 3, (0.0, 0.0, 0.0, 0.0), rows[:2]))
    assert not dec._fixed._matches(short)
    rid, status, _, r2 = dec.decode(short)
    assert (rid, status) == (13, 3) and np.array_equal(r2, rows[:2])
    # a head that does not hold integers is refused on the fast path too
    bad = mh.make_done_msg(12, 0, (1.0, 2.0, 3.0, 4.0), rows)
    bad.data[0] = 1.5
    with pytest.raises(MessageError):
        dec.decode(serialize_message(bad))
    with pytest.raises(MessageError):
        dec.decode(b"\x00\x01\x00\x00junk")


def test_start_decoder_reads_uint64_starts():
    from std_msgs.msg import UInt64MultiArray

    from msg_helpers.raw import start_decoder

    dec = start_decoder()
    big = 2**63 + 5  # beyond float64 and int64: must come back exactly
    six = serialize_message(UInt64MultiArray(data=[7, 250, big, 42, 1, 2**64 - 1]))
    assert dec._matches(six) and dec.decode(six)[1].tolist() == [7, 250, big, 42, 1, 2**64 - 1]
    assert dec.decode(dec.pack(7, 250, big, 42, 1, 2**64 - 1))[1].tolist() == [
        7,
        250,
        big,
        42,
        1,
        2**64 - 1,
    ]
    four = serialize_message(UInt64MultiArray(data=[7, 250, 0, 42]))
    assert not dec._matches(four) and dec.decode(four)[1].tolist() == [7, 250, 0, 42]
    from std_msgs.msg import MultiArrayDimension

    for layout in (
        {"data_offset": 1},
        {"dim": [MultiArrayDimension(label="x", size=6, stride=6)]},
    ):
        m = UInt64MultiArray(data=[7, 250, 0, 42, 0, 1])
        for k, v in layout.items():
            setattr(m.layout, k, v)
        with pytest.raises(MessageError, match="no layout"):  # the numbers alone would pass
            dec.decode(serialize_message(m))
    with pytest.raises(MessageError):
        dec.decode(b"\x00\x01\x00\x00x")


# ------------------------------------------------- bytes out, tuples in (the per-step path)


def _decoders():
    from msg_helpers.raw import (
        clock_decoder,
        command_decoder,
        point_decoder,
        state_decoder,
        stiffness_decoder,
    )

    return {
        "state": state_decoder(),
        "command": command_decoder(),
        "stiffness": stiffness_decoder(),
        "point": point_decoder(),
        "clock": clock_decoder(),
    }


@settings(max_examples=60, deadline=None)
@given(
    stamp=st.integers(0, 2**31 * 10**9 - 1),
    values=st.lists(
        st.floats(allow_nan=False, allow_infinity=True, width=64), min_size=7, max_size=7
    ),
)
def test_pack_is_the_serialized_message_and_unpack_reads_it(stamp, values):
    """Pack bytes that deserialize to the filled template and unpack them back exactly.

    Both agree with ``decode`` on the serializer's own bytes.
    """
    for name, dec in _decoders().items():
        vals = list(values[: dec.n_values])
        if name in ("command", "point"):
            vals[2] = 0.0  # z: unused for D = 2, must be 0
        if name == "state":
            vals[:2] = [float(round(v)) if math.isfinite(v) else 0.0 for v in vals[:2]]
        nums = ((stamp,) if dec.stamped else ()) + tuple(vals)
        data = dec.pack(*nums)
        assert len(data) == dec.size and dec._matches(data), name
        assert dec.unpack(data) == nums, name
        msg = deserialize_message(data, dec.msg_type)
        again = serialize_message(msg)
        assert dec.unpack(again) == nums, (
            name
        )  # the serializer's bytes (its own padding) read the same
        st_ns, vals = dec.decode(again)
        assert (st_ns if dec.stamped else None) == (stamp if dec.stamped else None)
        assert vals is None or vals.tolist() == list(nums[len(nums) - dec.n_values :])


def test_pack_zeroes_the_padding_and_equals_the_fill_functions():
    from msg_helpers.raw import cdr_padding, command_decoder, state_decoder

    sd, cd = state_decoder(), command_decoder()
    data = sd.pack(3, 17, 1.25, 0.1, -0.2, 0.3, -0.4)
    ref = serialize_message(
        mh.fill_state(mh.make_state_msg(), 3, 17, 1.25, (0.1, -0.2), (0.3, -0.4))
    )
    _, pads = cdr_padding(mh.make_state_msg())
    assert all(data[i] == 0 for i in pads)
    assert [b for i, b in enumerate(data) if i not in pads] == [
        b for i, b in enumerate(ref) if i not in pads
    ]
    cmd = cd.pack(1_234_000_005, 0.5, -0.6, 0.0, 0.0, 0.0, 0.0)
    m = deserialize_message(cmd, AccelStamped)
    assert (m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id) == (
        1,
        234_000_005,
        mh.FRAME_ID,
    )
    assert (m.accel.linear.x, m.accel.linear.y) == (0.5, -0.6)
    assert sd.pack(1, 2, 3, 4, 5, 6, 7) == sd.pack(
        1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0
    )  # ints are stored as floats
    for bad in ((1.0,) * 6, ("x",) * 7):
        with pytest.raises(Exception):
            sd.pack(*bad)
    with pytest.raises(Exception):
        cd.pack(
            2**31 * 10**9, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
        )  # beyond builtin_interfaces/Time's int32 seconds


def test_unpack_takes_the_checked_path_for_anything_else():
    from msg_helpers.raw import command_decoder, state_decoder

    sd, cd = state_decoder(), command_decoder()
    for bad in (b"", b"\x00\x01\x00\x00garbage", sd.pack(0, 0, 0, 0, 0, 0, 0)[:-8]):
        with pytest.raises(MessageError):
            sd.unpack(bad)
    relabel = mh.make_state_msg()
    relabel.layout.dim[0].label = "other"  # a valid Float64MultiArray, but not a state
    with pytest.raises(MessageError):
        sd.unpack(serialize_message(relabel))
    cmd = bytearray(cd.pack(7 * 10**9, 1.0, 2.0, 0.0, 0.0, 0.0, 0.0))
    cmd[8:12] = (2 * 10**9).to_bytes(4, "little")  # nanosec >= 1e9
    with pytest.raises(MessageError):
        cd.unpack(bytes(cmd))
    # another frame id is a valid command with another layout: the checked path reads it
    other = mh.fill_command(mh.make_command_msg(), 5 * 10**9 + 3, (1.5, -2.5))
    other.header.frame_id = "map"
    assert cd.unpack(serialize_message(other)) == (5 * 10**9 + 3, 1.5, -2.5, 0.0, 0.0, 0.0, 0.0)


def test_record_encoder_equals_pack_record():
    from msg_helpers.raw import RecordDecoder, RecordEncoder

    rng = np.random.default_rng(7)
    enc, dec = RecordEncoder(), RecordDecoder()
    layouts = [{"mu": (5, 2), "K": (5, 2, 2), "rollout_id": ()}, {"mu": (3, 2), "rollout_id": ()}]
    for shapes in (
        layouts[0],
        layouts[0],
        layouts[1],
        layouts[0],
    ):  # repeats take the template path
        fields = {k: rng.normal(size=s) for k, s in shapes.items()}
        data = enc.encode("cdmp", fields)
        want = mh.pack_record("cdmp", fields)
        assert deserialize_message(data, Float64MultiArray) == want
        kind, got = dec.decode(data)
        assert kind == "cdmp" and all(
            np.array_equal(got[k], np.reshape(v, got[k].shape)) for k, v in fields.items()
        )
    assert enc.encode("pdmp", {"mu": np.zeros(2)}) == enc.encode("pdmp", {"mu": np.zeros(2)})
    assert (
        deserialize_message(enc.encode("other", {"mu": np.ones(2)}), Float64MultiArray)
        .layout.dim[0]
        .label
        == "other"
    )
    with pytest.raises(ValueError):
        enc.encode("bad:kind", {"mu": np.zeros(2)})


def test_done_encoder_equals_make_done_msg():
    from msg_helpers.raw import DoneDecoder

    rng = np.random.default_rng(8)
    dec = DoneDecoder(6)
    rows = rng.normal(size=6 * 7).tolist()
    for n_rows, status in (
        (6, 0),
        (2, 3),
        (0, 1),
    ):  # a complete report, an aborted one, an empty one
        part = rows[: 7 * n_rows]
        data = dec.encode(21, status, (1.0, 2.0, 3.0, 4.0), part)
        want = mh.make_done_msg(21, status, (1.0, 2.0, 3.0, 4.0), part)
        assert deserialize_message(data, Float64MultiArray) == want
        rid, st_, final, got = dec.decode(data)
        assert (rid, st_) == (21, status) and final.tolist() == [1.0, 2.0, 3.0, 4.0]
        assert got.ravel().tolist() == part


def test_packer_is_pack_with_the_other_values_zero():
    """``packer(k)`` packs the first ``k`` values and zeros the rest, byte for byte as ``pack``."""
    rng = np.random.default_rng(10)
    for name, dec in _decoders().items():
        lead = (int(rng.integers(0, 2**40)),) if dec.stamped else ()
        for k in range(dec.n_values + 1):
            vals = tuple(rng.normal(size=k)) if dec.dtype == "<f8" else tuple(range(1, k + 1))
            zero = (0.0 if dec.dtype == "<f8" else 0,) * (dec.n_values - k)
            assert dec.packer(k)(*lead, *vals) == dec.pack(*lead, *vals, *zero), (name, k)
        with pytest.raises(ValueError):
            dec.packer(dec.n_values + 1)
        with pytest.raises(struct.error):  # a wrong count, as pack
            dec.packer(dec.n_values)(*lead, *([0] * (dec.n_values + 1)))


def test_unpack_equals_the_checked_decode():
    """Check ``unpack`` and ``unpacker(k)`` against ``decode``.

    ``decode`` is the template check and the checked parser; on matching bytes, on other
    layouts that must take the checked path, and on garbage.
    """
    rng = np.random.default_rng(9)
    for name, dec in _decoders().items():
        vals = rng.normal(size=dec.n_values)
        if name in ("command", "point"):
            vals[2] = 0.0  # z: unused for D = 2
        if name == "state":
            vals[:2] = [3.0, 17.0]  # rollout_id, step: integers
        nums = ((int(rng.integers(0, 2**40)),) if dec.stamped else ()) + tuple(vals)
        good = dec.pack(*nums)
        stamp, decoded = dec.decode(good)
        assert dec.unpack(good) == nums, name
        got = () if decoded is None else tuple(decoded.tolist())
        assert ((stamp,) if dec.stamped else ()) + got == nums, name
        lead = 1 if dec.stamped else 0
        for k in range(dec.n_values + 1):
            assert dec.unpacker(k)(good) == nums[: lead + k], (name, k)
        with pytest.raises(ValueError):
            dec.unpacker(dec.n_values + 1)
        for bad in (b"", good[:-1], b"\x00\x01\x00\x00" + b"\xff" * (len(good) - 4)):
            for fn in (dec.unpack, dec.unpacker(min(1, dec.n_values))):
                with pytest.raises(MessageError):
                    fn(bad)
    cd = _decoders()["command"]
    other = mh.fill_command(mh.make_command_msg(), 5 * 10**9 + 3, (1.5, -2.5))
    other.header.frame_id = "map"  # valid, another layout: the checked path
    assert cd.unpacker(2)(serialize_message(other)) == (5 * 10**9 + 3, 1.5, -2.5)
    late = bytearray(cd.pack(7 * 10**9, 1.0, 2.0, 0.0, 0.0, 0.0, 0.0))
    late[8:12] = (10**9).to_bytes(4, "little")  # nanosec == 1e9
    for fn in (cd.unpack, cd.unpacker(2)):
        with pytest.raises(MessageError):
            fn(bytes(late))
