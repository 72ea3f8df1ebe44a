"""``engine_worker``: a worker whose rollouts the core's engine computes whole, no lockstep loop.

It speaks the protocol of a simulator + impedance controller pair, with the same node names,
topics and messages: a node ``simulator`` takes ``rollout/start`` and publishes ``rollout/done``
(and ``/clock`` at each rollout's end while anyone subscribes), a node ``impedance_controller``
takes ``policy``.  Both live in one process on one executor; the protocol logic, and the rollout
through the numba kernel, is :class:`~cpi2_ros.graph.engine_worker.EngineWorker`.  The learner,
the bags and the learner's checks of each report stay what they are with any worker, and the
results are the same numbers.  No per-step topic is published: a learner recording ``state``,
``command``, ``stiffness``, ``desired`` or ``clock`` needs lockstep workers.  It is the worker
that is never the bottleneck: with it a graph run measures its learner (``cpi2 bench``).
"""

from __future__ import annotations

import sys
import time

import numpy as np
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64MultiArray, UInt64MultiArray

from msg_helpers import MessageError
from msg_helpers.raw import DoneDecoder, RecordDecoder, clock_decoder, start_decoder

from ..core.dynamics import ForceField, PointMass
from ..core.validation import Bounds
from ..graph.engine_worker import EngineWorker, Report
from ..graph.protocol import CLOCK, POLICY, ROLLOUT_DONE, ROLLOUT_START
from .diagnostics import Diagnostics
from .params import StartupError, declare, declare_n_dof
from .qos import CLOCK_QOS, EVENT_QOS, POLICY_READER_QOS
from .simulator_node import FIELD_PARAMETERS
from .spin import run_nodes
from .watch import watched_publisher

TOKEN_DOC = "accept only starts and policies carrying this token (0: any); cpi2 run sets one"


def _bounds(node: Node, what: str) -> dict:
    """Declare the state and command bounds that a simulator and a controller both have."""
    return {
        "max_position": declare(
            node, "max_position", 100.0, f"{what} beyond |x| [m]", low=0.0, high=1e9
        ),
        "max_velocity": declare(
            node, "max_velocity", 1000.0, f"{what} beyond |v| [m/s]", low=0.0, high=1e9
        ),
        "max_acceleration": declare(
            node,
            "max_acceleration",
            1.0e5,
            "refuse commands beyond |a| [m/s^2]",
            low=0.0,
            high=1e12,
        ),
    }


class EngineSimulatorNode(Node):
    """The ``simulator`` of an engine worker: the plant's parameters, starts in, reports out."""

    def __init__(self, **kwargs):
        super().__init__("simulator", **kwargs)
        self.D = D = declare_n_dof(self)
        mass = declare(self, "mass", 1.0, "point mass m [kg]", low=1e-6, high=1e6)
        damping = declare(self, "damping", 1.0, "viscous damping d [N s/m]", low=0.0, high=1e6)
        dt = declare(self, "dt", 0.002, "integration step [s]", low=1e-6, high=1.0, read_only=True)
        x0 = declare(self, "x0", [0.0, 0.0], "start position [m] of every rollout", read_only=True)
        v0 = declare(self, "v0", [0.0, 0.0], "start velocity [m/s]", read_only=True)
        bounds = Bounds(
            **_bounds(self, "abort"),
            max_steps=declare(
                self, "max_steps", 1_000_000, "longest accepted rollout", low=1, high=10**9
            ),
        )
        clock_topic = declare(
            self, "clock_topic", CLOCK, "where sim time is published ('/clock')", read_only=True
        )
        field = {
            key: declare(self, f"field_{key}", default, f"force field: {doc}", read_only=True)
            for key, default, doc in FIELD_PARAMETERS
        }
        token = declare(self, "run_token", 0, TOKEN_DOC, low=0, high=2**48, read_only=True)
        for name, value in (("x0", x0), ("v0", v0)):
            if len(value) != D or not np.all(np.isfinite(value)):
                raise StartupError(f"parameter '{name}' must hold D = {D} finite numbers: {value}")
        try:
            plant = PointMass(mass, damping, dt, ForceField.from_settings(field))
        except ValueError as exc:
            raise StartupError(f"parameters 'field_*': {exc}") from None
        self.diag = Diagnostics(self)
        self.engine = EngineWorker(plant, x0, v0, bounds, token, self.diag.reject)
        t0 = time.monotonic()
        self.engine.warm_up()  # before the learner can see this worker
        warm_s = time.monotonic() - t0
        self._start_decoder, self._clock_pack = start_decoder(), clock_decoder().pack
        self._done: DoneDecoder | None = None
        self.pub_done = self.create_publisher(Float64MultiArray, ROLLOUT_DONE, EVENT_QOS)
        self.pub_clock, self._clock_watch = watched_publisher(self, Clock, clock_topic, CLOCK_QOS)
        self.create_subscription(
            UInt64MultiArray, ROLLOUT_START, self.on_start, EVENT_QOS, raw=True
        )
        self.get_logger().info(
            f"engine worker: point mass m={mass} d={damping} dt={dt}, kernels ready in "
            f"{warm_s:.2f} s; waiting for "
            f"{self.resolve_topic_name(ROLLOUT_START)}"
        )

    def on_start(self, data: bytes) -> None:
        try:
            d = self._start_decoder.decode(data)[1].tolist()
        except MessageError as exc:
            self.diag.reject("start_layout", str(exc))
            return
        self.publish(self.engine.on_start(d, time.monotonic()))

    def publish(self, reports: list[Report]) -> None:
        for r in reports:
            n = len(r.rows) // (1 + 3 * self.D)  # rows of (t, x, v, a)
            if self._done is None or self._done.steps != n:
                self._done = DoneDecoder(n, self.D)
            if self._clock_watch.on:
                self.pub_clock.publish(self._clock_pack(r.t_end_ns))
            self.pub_done.publish(self._done.encode(r.rollout_id, r.status, r.final, r.rows))


class EngineControllerNode(Node):
    """The ``impedance_controller`` of an engine worker: policies in, checked and kept."""

    def __init__(self, simulator: EngineSimulatorNode, **kwargs):
        super().__init__("impedance_controller", **kwargs)
        self.simulator = simulator
        simulator.engine.policy_bounds = Bounds(
            max_stiffness=declare(
                self,
                "max_stiffness",
                5000.0,
                "refuse policies with a stiffness eigenvalue above [N/m]",
                low=0.0,
                high=1e9,
            ),
            **_bounds(self, "refuse states"),
        )
        declare(self, "run_token", 0, TOKEN_DOC, low=0, high=2**48, read_only=True)
        self.diag = Diagnostics(self)
        self._decoder = RecordDecoder()
        self.create_subscription(
            Float64MultiArray, POLICY, self.on_policy, POLICY_READER_QOS, raw=True
        )

    def on_policy(self, data: bytes) -> None:
        try:
            kind, fields = self._decoder.decode(data)
        except MessageError as exc:
            self.diag.reject("policy_layout", str(exc))
            return
        engine = self.simulator.engine
        engine.reject = self.diag.reject  # a policy's faults are this node's
        try:
            reports = engine.on_policy(kind, fields, time.monotonic())
        finally:
            engine.reject = self.simulator.diag.reject
        self.simulator.publish(reports)


def main(args=None) -> int:
    nodes: list = []

    def simulator():
        nodes.append(EngineSimulatorNode())
        return nodes[-1]

    return run_nodes(
        (simulator, lambda: EngineControllerNode(nodes[0])),
        args if args is not None else sys.argv,
    )


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
