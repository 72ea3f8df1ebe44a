"""``worker``: a simulator and an impedance controller composed in one process.

Manual composition, as in ros2/demos' ``manual_composition``: both nodes live in one rclpy
context and spin on one executor (:func:`~cpi2_ros.ros.spin.run_nodes`).  They stay two nodes
with their own names, topics, parameters and diagnostics, so the learner, ``ros2 topic`` and a
recorder see the same graph as with ``simulator_node`` and ``impedance_controller_node``.  What
changes is the transport between them: they share one DDS participant, and Fast DDS hands each
state and command from one node to the other inside the process, with no context switch per
step.  A graph run then takes about 3 times as many steps per second as the two-process
graph (``docs/benchmarks.md``).

A crash takes both nodes down together; ``cpi2 run`` restarts the process, and the learner
re-runs the rollout, as for either node alone.

Parameters are both nodes': ``-p name:=value`` applies to each node that declares ``name``; a
parameters file (``--params-file``) with a ``/**/simulator:`` or ``/**/impedance_controller:``
section sets one node's.  ``cpi2 run --compose`` starts its workers this way.
"""

from __future__ import annotations

import sys

from .spin import run_nodes
from .impedance_controller_node import ImpedanceControllerNode
from .simulator_node import SimulatorNode


def main(args=None) -> int:
    return run_nodes(
        (SimulatorNode, ImpedanceControllerNode), args if args is not None else sys.argv
    )


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
