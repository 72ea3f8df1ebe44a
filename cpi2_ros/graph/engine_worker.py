r"""The engine worker's protocol: a simulator + controller pair's answers, each rollout whole.

A worker of the graph answers each policy and ``rollout/start`` with the ``rollout/done`` report
of that rollout.  A simulator and a controller compute it step by step in lockstep;
:class:`EngineWorker` computes the same rollout in one call of the core's engine
(:func:`~cpi2_ros.core.engine.run_policy`, the numba kernel when numba is installed), from the
same messages: a policy obeys the controller's rules (the run's token, its check value
:func:`~cpi2_ros.graph.rollout_guard.policy_check`,
:func:`~cpi2_ros.core.validation.validate_policy`, rollout ids that increase), a start the
simulator's (:class:`~cpi2_ros.graph.rollout_guard.StartGate`, ``queue``, sim time that runs
on from rollout to rollout, one ``dt`` per step and one more at each start).  The report holds
the same numbers: state :math:`i` of the plant under eq. (1),
:math:`\ddot x_{t_i,d} = K_{t_i}(x_{t_i,d} - x_{t_i}) + \kappa^V(\dot x_{t_i,d} - \dot x_{t_i})`,
and the command applied at it, at the stamps the simulator would have given them.

A rollout whose command leaves ``max_acceleration`` ends with ``DONE_INVALID_COMMAND``, one whose
state leaves ``max_position`` / ``max_velocity`` with ``DONE_INVALID_STATE``, reporting the steps
before it (as the simulator does); nothing past it reaches anyone.  The learner re-runs both.
A start waits for its policy (they travel on different topics) and runs when it arrives.
Nothing here imports ROS: :mod:`cpi2_ros.ros.engine_worker_node` converts the messages.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Mapping

import numpy as np

from ..core.dynamics import PointMass
from ..core.engine import Trajectory, run_policy
from ..core.policies import PolicyCache
from ..core.validation import Bounds, ValidationError
from .protocol import DONE_ABORTED, DONE_INVALID_COMMAND, DONE_INVALID_STATE, DONE_OK, NS
from .rollout_guard import StartGate, admit_policy

#: Policies kept for rollouts not started yet (a learner hands a worker its next one early).
MAX_POLICIES = 8


@dataclass
class Report:
    """One ``rollout/done``: id, status, final state (x0, x1, v0, v1), flat rows, sim time.

    ``rows`` is a flat float64 array, the steps' ``(t, x, v, a)`` one after the other.
    """

    rollout_id: int
    status: int
    final: tuple
    rows: np.ndarray = field(default_factory=lambda: np.empty(0))
    t_end_ns: int = 0


def tighter(a: Bounds, b: Bounds) -> Bounds:
    """Return the bounds that both ``a`` and ``b`` allow (a simulator's and a controller's)."""
    return Bounds(*(min(x, y) for x, y in zip(vars(a).values(), vars(b).values())))


class EngineWorker:
    """A worker's answers to policies and starts, each rollout computed by the core's engine.

    Parameters
    ----------
    plant : PointMass
        The simulator's plant (mass, damping, dt, force field).
    x0, v0 : array_like
        The start state of every rollout.
    bounds : Bounds
        The simulator's limits; ``policy_bounds`` (the controller's) check policies, and the
        tighter of the two every state and command.
    token : int
        The run token a start and a policy must carry (0: any).
    reject : callable
        ``reject(category, reason)`` for each refused input (the node's diagnostics).
    stall_s : float
        A start waiting this long for its policy counts as stalled (``StartGate``): any newer start
        may then replace it.
    """

    def __init__(
        self,
        plant: PointMass,
        x0,
        v0,
        bounds: Bounds,
        token: int,
        reject: Callable[[str, str], None],
        stall_s: float = 0.2,
        engine: str = "auto",
    ):
        self.plant, self.bounds, self.token, self.reject = plant, bounds, int(token), reject
        self.x0, self.v0 = np.asarray(x0, float), np.asarray(v0, float)
        self.policy_bounds = Bounds()  # the controller's (the node sets them)
        self.stall_s, self.engine = float(stall_s), engine
        self.dt_ns = int(round(plant.dt * NS))
        self.t_ns = 0  # sim time: the stamp of the last state
        self.rollout_id = -1  # the last rollout begun
        self.gate = StartGate(token)
        self.waiting: tuple | None = None  # (rollout_id, n_steps, since) begun, policy to come
        self.queued: tuple | None = None  # (rollout_id, n_steps, t_floor) behind the waiting one
        self.policies: dict[int, tuple] = {}  # rollout_id -> (policy, theta)
        self._policies = PolicyCache(len(self.x0))
        self._out: dict[int, Trajectory] = {}  # the kernel's output arrays, per policy

    def warm_up(self) -> None:
        """Load (or compile) the engine's kernels for this plant now, not in the first rollout.

        A worker that takes a second over its first rollout, while the others answer in
        milliseconds, would be judged stalled by the learner (it measures the median).
        """
        from ..core.policies import make_policy
        from ..core.settings import load_settings

        settings = load_settings("via-points")
        for kind in ("cdmp", "dmp"):
            policy, theta = make_policy(settings, kind)
            run_policy(policy, theta[None], self.plant, self.x0, self.v0, self.engine)

    @property
    def policy_bounds(self) -> Bounds:
        """Return the controller's bounds (for policies; with ``bounds`` for every step)."""
        return self._policy_bounds

    @policy_bounds.setter
    def policy_bounds(self, value: Bounds) -> None:
        self._policy_bounds, self._limits = value, tighter(self.bounds, value)

    # ------------------------------------------------------------------ policies

    def on_policy(self, kind: str, fields: Mapping[str, np.ndarray], now: float) -> list[Report]:
        """Take a decoded policy record; return the reports of the rollouts it lets run."""
        try:
            checked = admit_policy(self.token, kind, fields, self.policy_bounds, len(self.x0))
        except ValidationError as exc:
            self.reject(exc.category, str(exc))
            return []
        rid = checked["rollout_id"]
        # the waiting start's own policy, or a later one's (rollout_id is the waiting start's)
        if rid < self.rollout_id or (rid == self.rollout_id and self.waiting is None):
            self.reject(
                "policy_stale",
                f"policy for rollout {rid} is not newer than rollout {self.rollout_id}",
            )
            return []
        policy = self._policies.get(kind, checked["structure"])
        self.policies[rid] = (policy, policy.join(checked["params"]))
        while len(self.policies) > MAX_POLICIES:  # a learner restarted under us: keep the newest
            del self.policies[min(self.policies)]
        return self._run_ready(now)

    # ------------------------------------------------------------------ starts

    def on_start(self, d: list[int], now: float) -> list[Report]:
        """Take a decoded start ``[rollout_id, n_steps, t_floor_ns, token, queue, check]``.

        Returns the reports it lets out (an aborted rollout's, the rollout's own).
        """
        w = self.waiting
        held = ((w[0],) if w else ()) + ((self.queued[0],) if self.queued else ())
        refused = self.gate.judge(d, held, stalled=bool(w) and now - w[2] > self.stall_s)
        if refused is not None:
            self.reject(*refused)
            return []
        rid, n = int(d[0]), int(d[1])
        if not 1 <= n <= self.bounds.max_steps:
            self.reject(
                "start_range", f"rollout/start n_steps {n} outside [1, {self.bounds.max_steps}]"
            )
            return []
        if d[2] >= 2**62:
            self.reject("start_range", f"rollout/start time floor {d[2]} ns out of range")
            return []
        if d[4] == 1 and w:
            self.queued = (rid, n, int(d[2]))  # begun the moment the waiting one has run
            return []
        self.queued = None
        out = []
        if w:  # replaced before its policy came: the simulator aborts a rollout it holds
            out.append(Report(w[0], DONE_ABORTED, self._start_state(), t_end_ns=self.t_ns))
        self._begin(rid, n, int(d[2]), now)
        return out + self._run_ready(now)

    def _start_state(self) -> tuple:
        return (*self.x0.tolist(), *self.v0.tolist())

    def _begin(self, rid: int, n: int, floor: int, now: float) -> None:
        self.t_ns = max(self.t_ns, floor) + self.dt_ns  # the stamp of state 0
        self.rollout_id, self.waiting = rid, (rid, n, now)
        for old in [r for r in self.policies if r < rid]:  # never to run
            del self.policies[old]

    def _run_ready(self, now: float) -> list[Report]:
        out = []
        while self.waiting is not None and self.waiting[0] in self.policies:
            rid, n, _ = self.waiting
            self.waiting = None
            report = self._rollout(rid, n, *self.policies.pop(rid))
            out.append(report)
            queued, self.queued = self.queued, None
            if queued is not None:
                self._begin(*queued, now)
        return out

    # ------------------------------------------------------------------ the rollout

    def _rollout(self, rid: int, n: int, policy, theta: np.ndarray) -> Report:
        """Run rollout ``rid`` of ``n`` steps from sim time ``t_ns`` whole; sim time moves on."""
        t0, dt = self.t_ns, self.dt_ns
        N, policy_dt = policy.basis.n_steps, policy.structure["dt"]
        if n > N or round(policy_dt * NS) != dt:
            self.reject(
                "state_order",
                f"rollout {rid}: the policy covers {N} steps of {policy_dt} s, the start "
                f"asks for {n} of {self.plant.dt} s",
            )
            return Report(rid, DONE_INVALID_COMMAND, self._start_state(), t_end_ns=t0)
        traj = self._out.get(id(policy))
        traj = self._out[id(policy)] = run_policy(
            policy, theta[None], self.plant, self.x0, self.v0, self.engine, out=traj
        )
        x, v, a = traj.x[0], traj.v[0], traj.a[0]
        b = self._limits
        # NaN fails every comparison: a non-finite command or state is refused too
        ok_cmd = np.all(np.abs(a[:n]) <= b.max_acceleration, axis=1)
        ok_state = np.all(np.abs(x[1 : n + 1]) <= b.max_position, axis=1) & np.all(
            np.abs(v[1 : n + 1]) <= b.max_velocity, axis=1
        )
        status, steps = DONE_OK, n
        if not np.all(ok_cmd & ok_state):
            steps = int(np.argmin(ok_cmd & ok_state))
            status = DONE_INVALID_COMMAND if not ok_cmd[steps] else DONE_INVALID_STATE
            what = "command" if status == DONE_INVALID_COMMAND else "state"
            self.reject(
                f"{what}_range",
                f"rollout {rid} step {steps}: {what} beyond the bounds "
                f"(command {a[steps].tolist()}, next state {x[steps + 1].tolist()}, "
                f"{v[steps + 1].tolist()})",
            )
        stamps = t0 + dt * np.arange(steps, dtype=np.int64)
        rows = np.column_stack((stamps / NS, x[:steps], v[:steps], a[:steps]))
        self.t_ns = t0 + steps * dt
        final = (*x[steps].tolist(), *v[steps].tolist())
        return Report(rid, status, final, rows.ravel(), self.t_ns)
