"""The per-step messages rebuilt from a report equal the ones the nodes serialize."""

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message

from cpi2_ros.ros.step_records import (
    STEP_KEYS,
    SlotTemplate,
    TemplateRows,
    step_messages,
    step_rows,
)
from geometry_msgs.msg import AccelStamped, PointStamped
from msg_helpers import (
    fill_command,
    fill_point,
    fill_state,
    fill_stiffness,
    make_command_msg,
    make_point_msg,
    make_state_msg,
    make_stiffness_msg,
)
from msg_helpers.raw import cdr_padding
from std_msgs.msg import Float64MultiArray


def _serialized(msg) -> bytes:
    """Serialize ``msg`` with rclpy, its alignment padding zeroed."""
    b = bytearray(serialize_message(msg))
    for p in cdr_padding(msg)[1]:
        b[p] = 0
    return bytes(b)


def _rollout(rng, N, D=2):
    t_ns = 1_234_567 + np.arange(N, dtype=np.int64) * 2_000_000
    return dict(
        rollout_id=int(rng.integers(0, 2**40)),
        t=t_ns / 1e9,
        t_ns=t_ns,
        x=rng.normal(size=(N + 1, D)),
        v=rng.normal(size=(N + 1, D)),
        a=rng.normal(size=(N, D)) * 50,
        K=rng.normal(size=(N, D, D)) * 100,
        x_ref=rng.normal(size=(N, D)),
    )


@pytest.mark.parametrize("seed", range(5))
def test_every_step_equals_the_reference_serialization(seed):
    rng = np.random.default_rng(seed)
    r = _rollout(rng, N=int(rng.integers(1, 40)))
    m = step_messages(**r)
    assert set(m) == set(STEP_KEYS)
    for i in range(len(r["t"])):
        stamp = int(r["t_ns"][i])
        state = fill_state(make_state_msg(), r["rollout_id"], i, r["t"][i], r["x"][i], r["v"][i])
        assert m["state"][i] == _serialized(state)
        assert m["command"][i] == _serialized(fill_command(make_command_msg(), stamp, r["a"][i]))
        assert m["stiffness"][i] == _serialized(fill_stiffness(make_stiffness_msg(), r["K"][i]))
        assert m["desired"][i] == _serialized(fill_point(make_point_msg(), stamp, r["x_ref"][i]))


def test_messages_decode_to_the_rollout():
    r = _rollout(np.random.default_rng(9), N=7)
    m = step_messages(**r)
    for i in range(7):
        s = deserialize_message(m["state"][i], Float64MultiArray)
        assert list(s.data) == [r["rollout_id"], i, r["t"][i], *r["x"][i], *r["v"][i]]
        c = deserialize_message(m["command"][i], AccelStamped)
        assert c.header.stamp.sec * 10**9 + c.header.stamp.nanosec == r["t_ns"][i]
        assert [c.accel.linear.x, c.accel.linear.y] == r["a"][i].tolist()
        k = deserialize_message(m["stiffness"][i], Float64MultiArray)
        assert list(k.data) == r["K"][i].ravel().tolist()
        p = deserialize_message(m["desired"][i], PointStamped)
        assert [p.point.x, p.point.y] == r["x_ref"][i].tolist()


def test_only_the_asked_keys_and_unknown_ones_refused():
    r = _rollout(np.random.default_rng(1), N=3)
    assert set(step_messages(**r, keys=("command",))) == {"command"}
    with pytest.raises(ValueError, match="unknown per-step key 'clock'"):
        step_messages(**r, keys=("clock",))


def test_a_slot_that_is_not_unique_is_refused():
    # a fill that writes the same value twice cannot be located unambiguously
    def fill(_t, v):
        return fill_point(make_point_msg(), 0, [v[0], v[0]])

    with pytest.raises(ValueError, match="not unique"):
        SlotTemplate(fill, 1, stamped=False)


def test_stacked_rows_taken_in_any_order_equal_the_rows():
    """TemplateRows.stack of several rollouts, rows in a given order, written into a view."""
    rng = np.random.default_rng(4)
    rollouts = [_rollout(rng, N=n) for n in (5, 1, 8)]
    lazy = [step_rows(**r, lazy=True) for r in rollouts]
    index = rng.permutation(14)
    for key in STEP_KEYS:
        rows = np.concatenate([np.asarray(m[key]) for m in lazy])[index]
        stacked = TemplateRows.stack([m[key] for m in lazy], index)
        assert np.array_equal(np.asarray(stacked), rows)
        wide = np.full((14, rows.shape[1] + 9), 7, np.uint8)  # rows 9 bytes apart more
        view = wide[:, 4 : 4 + rows.shape[1]]
        view[:] = stacked.row_template
        stacked.write_values(view)
        assert np.array_equal(view, rows)
        assert (wide[:, :4] == 7).all() and (wide[:, 4 + rows.shape[1] :] == 7).all()
