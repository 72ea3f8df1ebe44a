"""Bag readers and replay for D = 1, 2, 3: the D comes from the recorded layouts (no DDS)."""

from __future__ import annotations

import numpy as np
import pytest
from rclpy.serialization import serialize_message
from std_msgs.msg import Float64MultiArray

import msg_helpers as mh
from cpi2_ros.graph.protocol import NS
from cpi2_ros.ros.bag_rollouts import _Grouping, trajectory
from cpi2_ros.ros.replay import _with_steps

N = 4


def _recorded(D: int, seed: int = 0):
    """Return a rollout's per-step messages by role, its report rows and final state for D."""
    rng = np.random.default_rng(seed)
    t = np.arange(N) * 0.01
    x, v, a = rng.normal(size=(N, D)), rng.normal(size=(N, D)), rng.normal(size=(N, D))
    rows = np.column_stack([t, x, v, a])
    final = rng.normal(size=2 * D)
    msgs = []
    for i in range(N):
        stamp = int(round(t[i] * NS))
        msgs.append(('state', mh.fill_state(mh.make_state_msg(D), 7, i, t[i], x[i], v[i])))
        msgs.append(('command', mh.fill_command(mh.make_command_msg(), stamp, a[i])))
        msgs.append(('desired', mh.fill_point(mh.make_point_msg(), stamp, x[i] + 1.0)))
        K = np.eye(D) * (100.0 + i)
        msgs.append(('stiffness', mh.fill_stiffness(mh.make_stiffness_msg(D), K)))
    msgs.append(('done', mh.make_done_msg(7, 0, final, rows)))
    return msgs, rows, final


@pytest.mark.parametrize('D', [1, 2, 3])
def test_recorded_rollout_is_read_in_its_dimension(D):
    msgs, rows, final = _recorded(D)
    g = _Grouping()
    for role, m in msgs:
        g.add(role, '', m)
    assert g.out['n_dof'] == D
    r = g.rollouts[7]
    assert r.report.shape == (N, 1 + 3 * D) and np.array_equal(r.report, rows)
    traj = trajectory(r, plant=None, n_steps=N)
    assert traj.x.shape == (1, N + 1, D) and traj.K.shape == (1, N, D, D)
    assert np.array_equal(traj.x[0, :N], rows[:, 1 : 1 + D])
    assert np.array_equal(traj.x[0, N], final[:D]) and np.array_equal(traj.v[0, N], final[D:])
    assert np.array_equal(traj.a[0], rows[:, 1 + 2 * D :])
    assert np.array_equal(traj.x_ref[0], rows[:, 1 : 1 + D] + 1.0)


def test_a_bag_mixing_dimensions_is_refused():
    g = _Grouping()
    for role, m in _recorded(2)[0][:4]:
        g.add(role, '', m)
    with pytest.raises(mh.MessageError, match='state for D = 3 in a bag of D = 2'):
        g.add('state', '', _recorded(3)[0][0][1])


@pytest.mark.parametrize('D', [1, 2, 3])
def test_replay_expands_a_report_in_its_dimension(D):
    _, rows, final = _recorded(D)
    done = serialize_message(mh.make_done_msg(7, 0, final, rows))
    types = {'/rollout/done': 'std_msgs/msg/Float64MultiArray'}
    out, new_types, added = _with_steps([(10**9, '/rollout/done', done)], types)
    assert added == 2 * N and set(new_types) == {'/state', '/command'}
    states = [m for m in out if m[1] == '/state']
    commands = [m for m in out if m[1] == '/command']
    sd, cd = mh.state_decoder(D), mh.command_decoder(D)
    for i, (s, c) in enumerate(zip(states, commands)):
        assert sd.unpack(s[2]) == (7, i, *rows[i, : 1 + 2 * D].tolist())
        assert cd.unpacker(D)(c[2]) == (s[0], *rows[i, 1 + 2 * D :].tolist())
    assert [m[0] for m in out] == sorted(m[0] for m in out)


def test_replay_skips_a_report_of_no_supported_dimension(capsys):
    bad = Float64MultiArray(data=[0.0] * 11)
    bad.layout.data_offset = 11
    types = {'/rollout/done': 'std_msgs/msg/Float64MultiArray'}
    out, _, added = _with_steps([(1, '/rollout/done', serialize_message(bad))], types)
    assert added == 0 and len(out) == 1
    assert 'cannot expand a report' in capsys.readouterr().err
