"""``worker``: a simulator and an impedance controller composed in one process.

Manual composition, as in ros2/demos' ``manual_composition``: both nodes live in one rclpy
context and spin on one executor (:func:`~cpi2_ros.ros.spin.run_nodes`).  They stay two nodes
with their own names, topics, parameters and diagnostics, so the learner, ``ros2 topic`` and a
recorder see the graph of ``simulator_node`` and ``impedance_controller_node``, less the pair's
readers of each other's per-step topic.  What changes is the hand-over between them, as with
rclcpp's intra-process communication (:mod:`~cpi2_ros.ros.local_link`): the simulator's state
bytes go straight to the controller's ``on_state`` and its command bytes straight back to the
simulator's ``on_command``, with no DDS subscription between them, and a rollout runs in the
callback that sets it going (its start, its policy, a resend).  Each state and command still
goes out on ``state`` and ``command`` while anything outside the process subscribes (``ros2
topic echo``, a learner recording them); the pair itself takes neither topic from outside.
Policies, starts and reports go through DDS as from two processes.

A crash takes both nodes down together; ``cpi2 run`` restarts the process, and the learner
re-runs the rollout, as for either node alone.

Parameters are both nodes': ``-p name:=value`` applies to each node that declares ``name``; a
parameters file (``--params-file``) with a ``/**/simulator:`` or ``/**/impedance_controller:``
section sets one node's.  ``cpi2 run --compose`` starts its workers this way.
"""

from __future__ import annotations

import sys

from .impedance_controller_node import ImpedanceControllerNode
from .local_link import link
from .simulator_node import SimulatorNode
from .spin import run_nodes


def composed_nodes() -> tuple:
    """Return the node factories of a composed worker: the controller's links the pair."""
    made: list[SimulatorNode] = []

    def simulator() -> SimulatorNode:
        made.append(SimulatorNode())
        return made[-1]

    def controller() -> ImpedanceControllerNode:
        ctl = ImpedanceControllerNode()
        link(made[-1], ctl)  # before the executor takes the nodes' callbacks
        return ctl

    return simulator, controller


def main(args=None) -> int:
    return run_nodes(composed_nodes(), args if args is not None else sys.argv)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
