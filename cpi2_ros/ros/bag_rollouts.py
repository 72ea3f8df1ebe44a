"""An epoch bag's rollouts, rebuilt.

Its messages grouped by rollout, and each rollout's Trajectory.

:func:`read_rollouts` decodes the topics of a bag written by the learner node (a worker's
``state`` / ``command`` / ``stiffness`` / ``desired`` / ``policy`` / ``rollout/start`` /
``rollout/done`` under any namespace, and the learner's ``learning/*``) and groups the per-step
messages by rollout; :func:`trajectory` rebuilds a rollout's
:class:`~cpi2_ros.core.engine.Trajectory` from them (its ``rollout/done`` report first), which
the core can score again (:mod:`cpi2_ros.ros.inspect_bag`).  Nothing here raises for a foreign
or garbled message: it is counted and reported.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import numpy as np

from ..bags import message_class, read_raw
from ..graph.protocol import (
    COMMAND,
    DESIRED,
    LEARNED_POLICY,
    NOISELESS_COST,
    NS,
    POLICY,
    ROLLOUT_COSTS,
    ROLLOUT_DONE,
    ROLLOUT_START,
    STATE,
    STIFFNESS,
)

__all__ = [
    'Rollout',
    'policy_from_record',
    'read_rollouts',
    'same_theta',
    'topic_role',
    'trajectory',
]

# Policy-record fields for the transport, not the policy: the learner's run token and the
# record's check value (the controller drops them before validating, so do we).
_TRANSPORT_FIELDS = ('token', 'check')

# Topic roles by the last components of the name (a worker namespace may precede them).
_WORKER_ROLES = {
    STATE: ('state', 'std_msgs/msg/Float64MultiArray'),
    COMMAND: ('command', 'geometry_msgs/msg/AccelStamped'),
    STIFFNESS: ('stiffness', 'std_msgs/msg/Float64MultiArray'),
    DESIRED: ('desired', 'geometry_msgs/msg/PointStamped'),
    POLICY: ('policy', 'std_msgs/msg/Float64MultiArray'),
    ROLLOUT_START: ('start', 'std_msgs/msg/UInt64MultiArray'),
    ROLLOUT_DONE: ('done', 'std_msgs/msg/Float64MultiArray'),
}
_LEARNING_ROLES = {
    NOISELESS_COST: ('noiseless_cost', 'std_msgs/msg/Float64'),
    LEARNED_POLICY: ('learned_policy', 'std_msgs/msg/Float64MultiArray'),
    ROLLOUT_COSTS: ('costs', 'std_msgs/msg/Float64MultiArray'),
}


def topic_role(topic: str) -> tuple[str | None, str, str | None]:
    """``(role, namespace, expected type)`` of a topic name, or ``(None, '', None)``."""
    name = topic.rstrip('/')
    for suffix, (role, typ) in _LEARNING_ROLES.items():
        if name == '/' + suffix or name.endswith('/' + suffix):
            return role, name[: -len(suffix) - 1], typ
    for suffix, (role, typ) in _WORKER_ROLES.items():
        if name == '/' + suffix or name.endswith('/' + suffix):
            return role, name[: -len(suffix) - 1], typ
    return None, '', None


class Rollout:
    """One recorded rollout's messages, decoded (``ns``: the worker namespace it ran in)."""

    __slots__ = (
        'rollout_id',
        'ns',
        'policy',
        'start',
        'done',
        'report',
        'states',
        'commands',
        'stiffness',
        'desired',
        'problems',
    )

    def __init__(self, rollout_id: int, ns: str):
        self.rollout_id, self.ns = rollout_id, ns
        self.policy = None  # (kind, fields) of its policy message
        self.start = None  # [rollout_id, n_steps, t_floor]
        self.done = None  # the rollout/done head [rollout_id, status, steps, x (D), v (D)]
        self.report = None  # its trajectory rows (steps, 1 + 3D): t, x, v, a
        self.states: list[list[float]] = []
        self.commands: list[tuple[int, np.ndarray]] = []
        self.stiffness: list[np.ndarray] = []
        self.desired: list[tuple[int, np.ndarray]] = []
        self.problems: list[str] = []


def _topic_roles(types: Mapping[str, str], problems: list[str]) -> dict[str, tuple[str, str, Any]]:
    """``{topic: (role, namespace, message class)}`` of the topics the checks read."""
    roles: dict[str, tuple[str, str, Any]] = {}
    for topic, typ in types.items():
        role, ns, want = topic_role(topic)
        if role is None:
            continue
        if typ != want:
            problems.append(f'topic {topic} has type {typ}, expected {want}: ignored')
            continue
        try:
            roles[topic] = (role, ns, message_class(typ))
        except (ImportError, AttributeError, ValueError) as exc:
            problems.append(f'cannot import message type {typ} for {topic}: {exc}')
    return roles


class _Grouping:
    """Sorts decoded messages into rollouts.

    A worker's per-step messages belong to the rollout of its last state or start; a policy may
    come before its rollout's first message.
    """

    def __init__(self):
        self.out: dict[str, Any] = {
            'rollouts': {},
            'order': [],
            'noiseless_cost': None,
            'learned_policy': None,
            'costs': None,
            'decode_errors': 0,
            'n_dof': None,
        }
        self.rollouts: dict[int, Rollout] = self.out['rollouts']
        self.current: dict[
            str, Rollout
        ] = {}  # per namespace: the rollout whose steps are being read
        self.pending_policy: dict[str, tuple] = {}

    def get(self, rid: int, ns: str) -> Rollout:
        r = self.rollouts.get(rid)
        if r is None:
            r = self.rollouts[rid] = Rollout(rid, ns)
            self.out['order'].append(rid)
        return r

    def _begin(self, rid: int, ns: str, keep_policy: bool) -> Rollout:
        """Make rollout ``rid`` of ``ns`` the one that receives the steps; return it.

        It takes a policy that came first (a state only if it has none yet, a start in any case).
        """
        r = self.get(rid, ns)
        self.current[ns] = r
        if (
            not (keep_policy and r.policy is not None)
            and self.pending_policy.get(ns, (None,))[0] == rid
        ):
            r.policy = self.pending_policy.pop(ns)[1]
        return r

    def _dof(self, D: int, what: str) -> int:
        """Return the bag's D: the first state or report fixes it, every later one must agree."""
        from msg_helpers import MessageError

        known = self.out['n_dof']
        if known is None:
            self.out['n_dof'] = known = D
        elif D != known:
            raise MessageError(f'{what} for D = {D} in a bag of D = {known}')
        return D

    def add(self, role: str, ns: str, msg) -> None:
        """Take one decoded message of ``role`` on namespace ``ns`` (raises for a malformed one).

        D comes from the messages that carry it in their layout (state, rollout/done); the
        others of a rollout are read with it.
        """
        import msg_helpers as mh

        if role == 'state':
            rid, step, t, x, v = mh.parse_state(msg, self._dof(mh.state_dof(msg), 'state'))
            self._begin(rid, ns, keep_policy=True).states.append(
                [rid, step, t, *x.tolist(), *v.tolist()]
            )
        elif role in ('command', 'stiffness', 'desired'):
            r = self.current.get(ns)
            if r is None:
                raise mh.MessageError(f'{role} message before any state on {ns or "/"}')
            D = self.out['n_dof']
            if role == 'command':
                r.commands.append(mh.parse_command(msg, D))
            elif role == 'desired':
                r.desired.append(mh.parse_point(msg, D))
            else:
                r.stiffness.append(mh.parse_stiffness(msg, D))
        elif role == 'policy':
            self._policy(ns, mh.unpack_record(msg))
        elif role == 'start':
            d = [int(v) for v in msg.data]
            if len(d) < 1:
                raise mh.MessageError('empty rollout/start')
            self._begin(d[0], ns, keep_policy=False).start = d
        elif role == 'done':
            rid, status, final, report = mh.parse_done(msg, self._dof(mh.done_dof(msg), 'report'))
            r = self.get(rid, ns)
            r.done, r.report = [rid, status, report.shape[0], *final.tolist()], report
        elif role == 'noiseless_cost':
            self.out['noiseless_cost'] = float(msg.data)
        elif role == 'learned_policy':
            self.out['learned_policy'] = mh.unpack_record(msg)
        elif role == 'costs':
            self.out['costs'] = [float(c) for c in msg.data]

    def _policy(self, ns: str, record) -> None:
        from msg_helpers import MessageError

        kind, fields = record
        rid_f = fields.get('rollout_id')
        if rid_f is None or rid_f.size != 1:
            raise MessageError('policy record without a rollout_id')
        rid = int(rid_f[0])
        if rid in self.rollouts:
            self.rollouts[rid].policy = (kind, fields)
        else:
            self.pending_policy[ns] = (rid, (kind, fields))


def read_rollouts(path: Path, types: Mapping[str, str], problems: list[str]) -> dict:
    """Decode the topics the checks need; group the per-step messages by rollout."""
    from rclpy.serialization import deserialize_message

    roles = _topic_roles(types, problems)
    grouping = _Grouping()
    first_errors: dict[str, str] = {}
    try:
        for topic, _typ, _t, data in read_raw(path):
            info = roles.get(topic)
            if info is None:
                continue
            role, ns, cls = info
            try:
                grouping.add(role, ns, deserialize_message(bytes(data), cls))
            except Exception as exc:  # noqa: BLE001 - a foreign or garbled message is reported, not fatal
                grouping.out['decode_errors'] += 1
                first_errors.setdefault(role, f'{type(exc).__name__}: {exc}')
    except Exception as exc:  # noqa: BLE001 - read_raw already stops quietly; belt and braces
        problems.append(f'reading stopped: {type(exc).__name__}: {exc}')
    for role, err in first_errors.items():
        problems.append(f'undecodable {role} message(s), first: {err}')
    for ns, (rid, _) in grouping.pending_policy.items():
        if rid not in grouping.rollouts:
            problems.append(f'policy for rollout {rid} on {ns or "/"} without any of its steps')
    return grouping.out


def policy_from_record(record) -> tuple[Any, np.ndarray, dict]:
    """Validate a ``(kind, fields)`` policy record; return ``(policy, theta, validated)``."""
    from ..core.policies import build_policy
    from ..core.validation import validate_policy

    kind, fields = record
    fields = {k: v for k, v in fields.items() if k not in _TRANSPORT_FIELDS}
    checked = validate_policy(kind, fields)
    policy = build_policy(kind, checked['structure'])
    theta = policy.join(checked['params'])
    return policy, theta, checked


def trajectory(r: Rollout, plant, n_steps: int | None):
    """Rebuild a recorded rollout's Trajectory; raise ValueError saying what is missing.

    The states and commands come from the rollout/done report, which recorded per-step
    messages must agree with; a bag without reports (or a damaged one) falls back to the
    per-step messages.
    """
    from ..core.engine import Trajectory

    want = n_steps or (r.start[1] if r.start and len(r.start) > 1 else None) or len(r.states)
    # K_t and x_d as recorded, or (the default recording) those of the rollout's own policy
    sch = None
    if not (r.stiffness and r.desired):
        if r.policy is None:
            raise ValueError(
                'no stiffness/desired messages and no policy message to take K_t and x_d from'
            )
        pol, theta, _ = policy_from_record(r.policy)
        sch = pol.schedules(theta[None])
    if (r.stiffness and len(r.stiffness) != want) or (r.desired and len(r.desired) != want):
        raise ValueError(
            f'{len(r.stiffness)} stiffness, {len(r.desired)} desired messages for {want} steps'
        )
    if r.report is not None:
        if r.report.shape[0] != want:
            raise ValueError(f'rollout/done reports {r.report.shape[0]} of {want} steps')
        D = (r.report.shape[1] - 1) // 3  # rows t, x, v, a
        S = np.column_stack(
            [
                np.full(want, float(r.rollout_id)),
                np.arange(want, dtype=float),
                r.report[:, : 1 + 2 * D],
            ]
        )
        a = r.report[:, 1 + 2 * D :]
        if r.states and (
            len(r.states) != want or not np.array_equal(np.array(r.states, float), S)
        ):
            raise ValueError('the recorded states differ from the rollout/done report')
        if r.commands and (
            len(r.commands) != want or not np.array_equal(np.array([c[1] for c in r.commands]), a)
        ):
            raise ValueError('the recorded commands differ from the rollout/done report')
        x_last, v_last = np.array(r.done[3 : 3 + D], float), np.array(r.done[3 + D :], float)
    else:
        S = np.array(r.states, float).reshape(len(r.states), -1)
        D = (S.shape[1] - 3) // 2  # rows rollout_id, step, t, x, v
        if S[:, 1].tolist() != list(range(len(S))):
            raise ValueError(f'state steps are not 0..{len(S) - 1} in order')
        if len(S) != want:
            raise ValueError(f'{len(S)} of {want} states recorded')
        if len(r.commands) != want:
            raise ValueError(f'{len(r.commands)} commands for {want} steps')
        a = np.array([c[1] for c in r.commands], float)
        # Without a report there is no final state: it is one plant step from the last one,
        # the same step the simulator takes (only a via time at T would need it).
        x_last, v_last = plant.step(S[-1, 3 : 3 + D], S[-1, 3 + D :], a[-1])
    stamps = [int(round(t * NS)) for t in S[:, 2].tolist()]
    for what, seq in (('command', r.commands), ('desired', r.desired)):
        bad = sum(1 for (st, _), t in zip(seq, stamps) if st != t)
        if bad:
            raise ValueError(f'{bad} {what} stamps differ from their states\' times')
    K = np.array(r.stiffness, float).reshape(want, D, D) if r.stiffness else sch.K[0]
    x_ref = np.array([d[1] for d in r.desired], float) if r.desired else sch.x_ref[0]
    x = np.concatenate([S[:, 3 : 3 + D], x_last[None]])[None]
    v = np.concatenate([S[:, 3 + D :], v_last[None]])[None]
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(a)) and np.all(np.isfinite(K))):
        raise ValueError('non-finite values in the recorded rollout')
    return Trajectory(x=x, v=v, a=a[None], K=K[None], x_ref=x_ref[None])


def same_theta(rec_a, rec_b) -> bool:
    """Whether two policy records carry the same parameters (ids and tokens aside)."""
    from ..core.validation import PARAM_SHAPES, STRUCTURE_KEYS

    (ka, fa), (kb, fb) = rec_a, rec_b
    if ka != kb or ka not in PARAM_SHAPES:
        return False
    keys = (*STRUCTURE_KEYS[ka], *PARAM_SHAPES[ka])
    return all(
        k in fa and k in fb and fa[k].shape == fb[k].shape and np.array_equal(fa[k], fb[k])
        for k in keys
    )
