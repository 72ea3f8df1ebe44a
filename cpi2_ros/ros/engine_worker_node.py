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

from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64MultiArray, UInt64MultiArray

from msg_helpers.raw import DoneDecoder, RecordDecoder, clock_decoder, start_decoder

from ..core.validation import Bounds
from ..graph.engine_worker import EngineWorker, Report
from ..graph.protocol import POLICY, ROLLOUT_DONE, ROLLOUT_START
from .diagnostics import Diagnostics
from .impedance_controller_node import BOUND_PARAMETERS
from .params import declare_n_dof, declare_run_token, declare_table
from .plant_params import declare_plant
from .qos import CLOCK_QOS, EVENT_QOS, POLICY_READER_QOS
from .spin import run_nodes
from .watch import watched_publisher


class EngineSimulatorNode(Node):
    """The ``simulator`` of an engine worker: the plant's parameters, starts in, reports out."""

    def __init__(self, **kwargs):
        super().__init__("simulator", **kwargs)
        self.D = D = declare_n_dof(self)
        p = declare_plant(self, D, read_only=True)  # it applies no change
        token = declare_run_token(self, "starts and policies")
        self.diag = Diagnostics(self)
        self.engine = EngineWorker(p.plant(), p.x0, p.v0, p.bounds, token, self.diag.reject)
        t0 = time.monotonic()
        self.engine.warm_up()  # before the learner can see this worker
        warm_s = time.monotonic() - t0
        self._start_decoder, self._clock_pack = start_decoder(), clock_decoder().pack
        self._done: DoneDecoder | None = None
        self.pub_done = self.create_publisher(Float64MultiArray, ROLLOUT_DONE, EVENT_QOS)
        self.pub_clock, self._clock_watch = watched_publisher(
            self, Clock, p.clock_topic, CLOCK_QOS
        )
        self.create_subscription(
            UInt64MultiArray, ROLLOUT_START, self.on_start, EVENT_QOS, raw=True
        )
        self.get_logger().info(
            f"engine worker: point mass m={p.mass} d={p.damping} dt={p.dt}, kernels ready in "
            f"{warm_s:.2f} s; waiting for "
            f"{self.resolve_topic_name(ROLLOUT_START)}"
        )

    def on_start(self, data: bytes) -> None:
        start = self.diag.decoded("start_layout", self._start_decoder.decode, data)
        if start is not None:
            self.publish(self.engine.on_start(start[1].tolist(), time.monotonic()))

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
        simulator.engine.policy_bounds = Bounds(**declare_table(self, BOUND_PARAMETERS))
        declare_run_token(self, "starts and policies")
        self.diag = Diagnostics(self)
        self._decoder = RecordDecoder()
        self.create_subscription(
            Float64MultiArray, POLICY, self.on_policy, POLICY_READER_QOS, raw=True
        )

    def on_policy(self, data: bytes) -> None:
        record = self.diag.decoded("policy_layout", self._decoder.decode, data)
        if record is None:
            return
        kind, fields = record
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
