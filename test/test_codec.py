"""The codec (msg_helpers.codec) for D = 1, 2, 3: reference round trips, fast path == reference.

No node and no DDS: ``serialize_message`` / ``deserialize_message`` need only rclpy's type
support.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from rclpy.serialization import deserialize_message, serialize_message

import msg_helpers as mh
from msg_helpers import MessageError

DOFS = (1, 2, 3)
finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
stamps = st.integers(0, 2**31 * 10**9 - 1)
dofs = st.sampled_from(DOFS)


def roundtrip(msg):
    return deserialize_message(serialize_message(msg), type(msg))


def vec(D):
    return st.lists(finite, min_size=D, max_size=D)


def same_but_padding(a: bytes, b: bytes, msg) -> bool:
    """Equal bytes except the CDR alignment padding (the serializer leaves it uninitialised)."""
    _, pads = mh.cdr_padding(msg)
    skip = set(pads)
    return len(a) == len(b) and all(x == y for i, (x, y) in enumerate(zip(a, b)) if i not in skip)


# ------------------------------------------------------------------ layouts


def test_layout_labels_name_the_coordinates():
    assert [mh.state_label(D) for D in DOFS] == [
        'rollout_id,step,t,x,vx',
        'rollout_id,step,t,x,y,vx,vy',
        'rollout_id,step,t,x,y,z,vx,vy,vz',
    ]
    assert [mh.done_row_label(D) for D in DOFS] == [
        't,x,vx,ax',
        't,x,y,vx,vy,ax,ay',
        't,x,y,z,vx,vy,vz,ax,ay,az',
    ]
    assert (mh.STATE_LABEL, mh.STATE_SIZE) == (mh.state_label(2), 7)
    assert (mh.DONE_ROW_LABEL, mh.DONE_ROW_SIZE, mh.DONE_HEAD) == (mh.done_row_label(2), 7, 7)
    for D in DOFS:
        m = mh.make_stiffness_msg(D)
        assert [(d.label, d.size, d.stride) for d in m.layout.dim] == [
            ('rows', D, D * D),
            ('cols', D, D),
        ]


@pytest.mark.parametrize('bad', [0, 4, -1, 2.0, True, None, '2'])
def test_unsupported_dimensions_are_refused_by_name(bad):
    calls = [
        lambda: mh.make_state_msg(bad),
        lambda: mh.parse_state(mh.make_state_msg(), bad),
        lambda: mh.parse_command(mh.make_command_msg(), bad),
        lambda: mh.parse_point(mh.make_point_msg(), bad),
        lambda: mh.parse_stiffness(mh.make_stiffness_msg(), bad),
        lambda: mh.state_decoder(bad),
        lambda: mh.command_decoder(bad),
        lambda: mh.point_decoder(bad),
        lambda: mh.stiffness_decoder(bad),
        lambda: mh.DoneDecoder(3, bad),
    ]
    for call in calls:
        with pytest.raises(ValueError, match=rf'\(1, 2, 3\).*D = {bad!r}'):
            call()


def test_fill_refuses_arrays_of_no_supported_dimension():
    with pytest.raises(ValueError, match='D = 4'):
        mh.fill_state(mh.make_state_msg(), 0, 0, 0.0, [0.0] * 4, [0.0] * 4)
    with pytest.raises(ValueError, match='same length'):
        mh.fill_state(mh.make_state_msg(), 0, 0, 0.0, [0.0] * 2, [0.0] * 3)
    with pytest.raises(ValueError, match='D = 4'):
        mh.fill_command(mh.make_command_msg(), 0, [0.0] * 4)
    with pytest.raises(ValueError, match='D = 0'):
        mh.fill_point(mh.make_point_msg(), 0, [])
    with pytest.raises(ValueError, match='square'):
        mh.fill_stiffness(mh.make_stiffness_msg(), [[1.0, 2.0, 3.0], [4.0]])
    with pytest.raises(ValueError, match='D = 4'):
        mh.fill_stiffness(mh.make_stiffness_msg(), np.eye(4))
    with pytest.raises(ValueError, match='supported D'):
        mh.make_done_msg(0, 0, [0.0] * 8, [])
    with pytest.raises(ValueError, match='multiple of 10'):
        mh.make_done_msg(0, 0, [0.0] * 6, [0.0] * 7)


# ---------------------------------------------------------- D = 2 unchanged

# The bytes of the two-dimensional layouts, as the D = 2 codec wrote them (padding zero).
D2_BYTES = {
    'state': '00010000010000001c000000726f6c6c6f75745f69642c737465702c742c782c792c76782c7679000700'
    '00000700000000000000070000000000000000000000000008400000000000003140000000000000f43f9a'
    '9999999999b93f9a9999999999c9bf333333333333d33f9a9999999999d9bf',
    'command': '0001000001000000858ef20d06000000776f726c6400000000000000000000000000e03f'
    '333333333333e3bf0000000000000000000000000000000000000000000000000000000000000000',
    'point': '00010000020000000100000006000000776f726c6400000000000000000000000000f83f'
    '00000000000004c00000000000000000',
    'stiffness': '000100000200000005000000726f777300000000020000000400000005000000636f6c7300000000'
    '02000000020000000000000004000000000000000000000000005940000000000000f03f000000000000f03f'
    '0000000000006940',
    'done': '0001000002000000050000007374657000000000020000000e00000012000000742c782c792c76782c767'
    '92c61782c617900000007000000070000000700000015000000000000000000104000000000000000000000'
    '000000000040000000000000f03f0000000000000040000000000000084000000000000010400000000000000'
    '000000000000000f03f000000000000004000000000000008400000000000001040000000000000144000000'
    '000000018400000000000001c40000000000000204000000000000022400000000000002440000000000000264'
    '000000000000028400000000000002a40',
}


def test_d2_encodings_are_unchanged():
    state = mh.fill_state(mh.make_state_msg(), 3, 17, 1.25, (0.1, -0.2), (0.3, -0.4))
    command = mh.fill_command(mh.make_command_msg(), 1_234_000_005, (0.5, -0.6))
    point = mh.fill_point(mh.make_point_msg(), 2_000_000_001, (1.5, -2.5))
    stiff = mh.fill_stiffness(mh.make_stiffness_msg(), [[100.0, 1.0], [1.0, 200.0]])
    done = mh.make_done_msg(4, 0, (1.0, 2.0, 3.0, 4.0), [float(i) for i in range(14)])
    for name, msg in [
        ('state', state),
        ('command', command),
        ('point', point),
        ('stiffness', stiff),
        ('done', done),
    ]:
        want = bytes.fromhex(D2_BYTES[name])
        assert same_but_padding(serialize_message(msg), want, msg), name
    assert mh.state_decoder().pack(3, 17, 1.25, 0.1, -0.2, 0.3, -0.4).hex() == D2_BYTES['state']
    assert (
        mh.command_decoder().pack(1_234_000_005, 0.5, -0.6, 0, 0, 0, 0).hex()
        == (D2_BYTES['command'])
    )
    assert mh.point_decoder().pack(2_000_000_001, 1.5, -2.5, 0.0).hex() == D2_BYTES['point']
    assert mh.stiffness_decoder().pack(100.0, 1.0, 1.0, 200.0).hex() == D2_BYTES['stiffness']


# --------------------------------------------------- reference round trips


@pytest.mark.slow
@settings(max_examples=60, deadline=None)
@given(D=dofs, data=st.data())
def test_round_trips_of_every_message(D, data):
    rid, step = data.draw(st.integers(0, 2**53)), data.draw(st.integers(0, 2**31))
    t, stamp = data.draw(finite), data.draw(stamps)
    x, v, a, p = (data.draw(vec(D)) for _ in range(4))
    K = np.reshape(data.draw(st.lists(finite, min_size=D * D, max_size=D * D)), (D, D))

    got = mh.parse_state(roundtrip(mh.fill_state(mh.make_state_msg(D), rid, step, t, x, v)), D)
    assert got[:3] == (rid, step, t) and got[3].tolist() == x and got[4].tolist() == v

    cmd = roundtrip(mh.fill_command(mh.make_command_msg(), stamp, a))
    assert mh.parse_command(cmd, D)[0] == stamp and mh.parse_command(cmd, D)[1].tolist() == a
    pt = roundtrip(mh.fill_point(mh.make_point_msg(), stamp, p))
    assert mh.parse_point(pt, D)[0] == stamp and mh.parse_point(pt, D)[1].tolist() == p

    k = mh.parse_stiffness(roundtrip(mh.fill_stiffness(mh.make_stiffness_msg(D), K)), D)
    assert np.array_equal(k, K)

    n = data.draw(st.integers(0, 5))
    rows = np.reshape(
        data.draw(st.lists(finite, min_size=n * (1 + 3 * D), max_size=n * (1 + 3 * D))),
        (n, 1 + 3 * D),
    )
    done = roundtrip(mh.make_done_msg(rid % 2**40, 3, [*x, *v], rows))
    r, s, final, back = mh.parse_done(done, D)
    assert (r, s, final.tolist()) == (rid % 2**40, 3, [*x, *v]) and np.array_equal(back, rows)
    assert mh.DoneDecoder(n, D).decode(serialize_message(done))[3].tolist() == rows.tolist()
    made = mh.make_done_msg(rid % 2**40, 3, [*x, *v], rows)
    for codec in (mh.DoneDecoder(n, D), mh.DoneDecoder(n + 1, D)):  # template, reference path
        for flat in (rows, rows.ravel().tolist()):  # an array, or the simulator's flat list
            fast = codec.encode(rid % 2**40, 3, [*x, *v], flat)
            assert same_but_padding(fast, serialize_message(made), made)
            assert deserialize_message(fast, type(made)) == made

    fields = {'mu': np.reshape(x * 3, (3, D)), 'K': np.tile(K, (2, 1, 1)), 'rollout_id': rid}
    enc, dec = mh.RecordEncoder(), mh.RecordDecoder()
    for _ in range(2):  # the checked path, then the template
        kind, got_fields = dec.decode(enc.encode('cdmp', fields))
        assert kind == 'cdmp' and got_fields['mu'].shape == (3, D)
        assert np.array_equal(got_fields['K'], fields['K'])


def test_fill_relays_a_message_made_for_another_dimension():
    msg = mh.make_state_msg(2)
    mh.fill_state(msg, 1, 2, 0.5, [1.0, 2.0, 3.0], [4.0, 5.0, 6.0])
    assert msg.layout.dim[0].label == mh.state_label(3)
    assert mh.parse_state(roundtrip(msg), 3)[3].tolist() == [1.0, 2.0, 3.0]
    cmd = mh.fill_command(mh.make_command_msg(), 0, [1.0, 2.0, 3.0])
    mh.fill_command(cmd, 0, [7.0])  # the components D = 1 leaves unused go back to 0
    assert mh.parse_command(cmd, 1)[1].tolist() == [7.0]
    stiff = mh.fill_stiffness(mh.make_stiffness_msg(2), np.eye(3))
    assert mh.parse_stiffness(roundtrip(stiff), 3).tolist() == np.eye(3).tolist()


# ------------------------------------------------------ fast path == reference


def _reference(name: str, D: int, data: bytes):
    """Return what deserialize and the checked parser give, as the fast path's flat tuple."""
    from geometry_msgs.msg import AccelStamped, PointStamped
    from std_msgs.msg import Float64MultiArray

    if name == 'state':
        rid, step, t, x, v = mh.parse_state(deserialize_message(data, Float64MultiArray), D)
        return (rid, step, t, *x.tolist(), *v.tolist())
    if name == 'command':
        m = deserialize_message(data, AccelStamped)
        stamp, a = mh.parse_command(m, D)
        ang = m.accel.angular
        return (stamp, *a.tolist(), *[0.0] * (3 - D), ang.x, ang.y, ang.z)
    if name == 'point':
        stamp, p = mh.parse_point(deserialize_message(data, PointStamped), D)
        return (stamp, *p.tolist(), *[0.0] * (3 - D))
    return tuple(mh.parse_stiffness(deserialize_message(data, Float64MultiArray), D).ravel())


def _valid_message(name: str, D: int, data):
    if name == 'state':
        return mh.fill_state(
            mh.make_state_msg(D),
            data.draw(st.integers(0, 2**40)),
            data.draw(st.integers(0, 10**6)),
            data.draw(finite),
            data.draw(vec(D)),
            data.draw(vec(D)),
        )
    if name == 'command':
        return mh.fill_command(mh.make_command_msg(), data.draw(stamps), data.draw(vec(D)))
    if name == 'point':
        return mh.fill_point(mh.make_point_msg(), data.draw(stamps), data.draw(vec(D)))
    K = np.reshape(data.draw(st.lists(finite, min_size=D * D, max_size=D * D)), (D, D))
    return mh.fill_stiffness(mh.make_stiffness_msg(D), K)


DECODERS = {
    'state': mh.state_decoder,
    'command': mh.command_decoder,
    'point': mh.point_decoder,
    'stiffness': mh.stiffness_decoder,
}


@settings(max_examples=80, deadline=None)
@given(D=dofs, name=st.sampled_from(sorted(DECODERS)), data=st.data())
def test_fast_path_equals_the_reference_on_valid_messages(D, name, data):
    dec = DECODERS[name](D)
    msg = _valid_message(name, D, data)
    ref_bytes = serialize_message(msg)
    want = _reference(name, D, ref_bytes)
    assert dec.unpack(ref_bytes) == want
    packed = dec.pack(*want)  # the fast encoder: the reference bytes but for the padding
    assert same_but_padding(packed, ref_bytes, msg)
    assert dec.unpack(packed) == want == _reference(name, D, packed)
    stamps_, values, errors = dec.decode_many([ref_bytes, packed])
    assert not errors and values.tolist() == [list(want[dec.stamped :])] * 2
    if dec.stamped:
        assert stamps_.tolist() == [want[0]] * 2


def _mutations(name: str, D: int, msg, rng):
    """Messages of the right type that the reference for D may refuse (or accept)."""
    from std_msgs.msg import MultiArrayDimension

    m = roundtrip(msg)
    kind = rng.integers(6)
    if name in ('command', 'point'):
        vecs = m.accel.linear if name == 'command' else m.point
        comps = ['x', 'y', 'z']
        setattr(vecs, comps[int(rng.integers(3))], [1.0, -0.0, math.nan, 0.0, 5e-324][kind % 5])
        if kind == 5:
            m.header.frame_id = 'map'
        return m
    if kind == 0:
        m.layout.dim[0].label = m.layout.dim[0].label[:-1] + 'q'
    elif kind == 1:
        m.data = list(m.data)[:-1]
    elif kind == 2:
        d = list(m.data)
        d[0] = math.nan
        m.data = d
    elif kind == 3:
        m.layout.dim.append(MultiArrayDimension(label='extra', size=1, stride=1))
    elif kind == 4:
        m.layout.dim[0].size += 1
    else:
        m.layout.data_offset = 1
    return m


@settings(max_examples=150, deadline=None)
@given(
    D=dofs,
    name=st.sampled_from(sorted(DECODERS)),
    seed=st.integers(0, 2**32 - 1),
    data=st.data(),
)
@pytest.mark.slow
def test_fast_path_refuses_what_the_reference_refuses(D, name, seed, data):
    rng = np.random.default_rng(seed)
    dec = DECODERS[name](D)
    raw = serialize_message(_mutations(name, D, _valid_message(name, D, data), rng))
    try:
        want = _reference(name, D, raw)
    except MessageError:
        with pytest.raises(MessageError):
            dec.unpack(raw)
        assert dec.decode_many([raw])[2][0][0] == 0
        return
    got = dec.unpack(raw)
    assert len(got) == len(want) and all(
        g == w or (math.isnan(g) and math.isnan(w)) for g, w in zip(got, want)
    )


@pytest.mark.parametrize('D', DOFS)
def test_unused_components_must_be_zero(D):
    if D == 3:
        return  # nothing is unused
    cmd = mh.fill_command(mh.make_command_msg(), 5, [1.0] * D)
    cmd.accel.linear.z = 0.25
    with pytest.raises(MessageError, match=rf'accel\.linear\.z must be 0 for D = {D}'):
        mh.parse_command(cmd, D)
    with pytest.raises(MessageError, match='must be 0'):
        mh.command_decoder(D).unpack(serialize_message(cmd))
    pt = mh.fill_point(mh.make_point_msg(), 5, [1.0] * D)
    pt.point.z = math.nan
    with pytest.raises(MessageError, match=rf'point\.z must be 0 for D = {D}'):
        mh.parse_point(pt, D)
    with pytest.raises(MessageError, match='must be 0'):
        mh.point_decoder(D).unpacker(D)(serialize_message(pt))
    # a D = 3 message read as D = 2: its z is not 0
    three = mh.fill_point(mh.make_point_msg(), 5, [1.0, 2.0, 3.0])
    if D == 2:
        with pytest.raises(MessageError, match='point.z'):
            mh.point_decoder(2).unpack(serialize_message(three))


def test_malformed_messages_give_clear_errors():
    s3 = mh.fill_state(mh.make_state_msg(3), 1, 2, 0.5, [0.0] * 3, [0.0] * 3)
    with pytest.raises(MessageError, match=r'state dim for D = 2 must be'):
        mh.parse_state(s3, 2)
    with pytest.raises(MessageError, match=r'state dim for D = 2 must be'):
        mh.state_decoder(2).unpack(serialize_message(s3))
    bad = roundtrip(s3)
    bad.data[1] = math.nan
    with pytest.raises(MessageError, match='rollout_id and step must be integers'):
        mh.parse_state(bad, 3)
    with pytest.raises(MessageError, match='expected shape'):
        mh.parse_stiffness(mh.make_stiffness_msg(3), 2)
    relabel = mh.make_stiffness_msg(2)
    relabel.layout.dim[1].label = 'columns'
    with pytest.raises(MessageError, match='labels'):
        mh.stiffness_decoder(2).unpack(serialize_message(relabel))
    done3 = mh.make_done_msg(1, 0, [0.0] * 6, np.zeros((2, 10)))
    with pytest.raises(MessageError, match='for D = 2'):
        mh.parse_done(done3, 2)
    with pytest.raises(MessageError, match='for D = 2'):
        mh.DoneDecoder(2, 2).decode(serialize_message(done3))
    assert mh.DoneDecoder(2, 3).decode(serialize_message(done3))[3].shape == (2, 10)
    with pytest.raises(MessageError, match='undecodable'):
        mh.decode(b'\x00\x01\x00\x00garbage', type(s3))


@pytest.mark.parametrize('D', DOFS)
def test_a_report_decodes_as_the_reference_parses_it(D):
    """Head, final state and rows as ``parse_done`` gives them; a bad head gets its error."""
    n, rng = 7, np.random.default_rng(D)
    rows, final = rng.standard_normal((n, 1 + 3 * D)), rng.standard_normal(2 * D)
    codec = mh.DoneDecoder(n, D)
    good = serialize_message(mh.make_done_msg(2**40 + 3, 1, final, rows))
    got = codec.decode(good)
    want = mh.parse_done(deserialize_message(good, type(mh.make_done_msg(0, 0, final, rows))), D)
    assert got[:2] == want[:2] == (2**40 + 3, 1)
    for a, b in zip(got[2:], want[2:]):
        assert a.dtype == np.float64 and a.shape == b.shape and a.tobytes() == b.tobytes()
        assert a.flags.c_contiguous and a.flags.writeable
    got[3][0, 0] = 99.0  # the arrays are the decoder's own, not the message's
    assert codec.decode(good)[3][0, 0] == rows[0, 0]
    at = len(good) - 8 * (3 + 2 * D + n * (1 + 3 * D))
    for i, value in [(0, 1.5), (0, math.nan), (0, math.inf), (1, -0.5), (2, n + 1.0)]:
        bad = bytearray(good)
        bad[at + 8 * i : at + 8 * i + 8] = np.float64(value).tobytes()
        msg = deserialize_message(bytes(bad), type(mh.make_done_msg(0, 0, final, rows)))
        with pytest.raises(MessageError) as ref:
            mh.parse_done(msg, D)
        with pytest.raises(MessageError) as fast:
            codec.decode(bytes(bad))
        assert str(fast.value) == str(ref.value)
