"""The graph's QoS profiles.

They serve the per-step topics, the per-rollout events, the policy, the clock and recording.
"""

from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from ..graph.run_files import STEP_RELIABILITY_CHOICES

# Per-step topics (state, command, stiffness, desired).  Lockstep keeps one message in flight and
# is its own acknowledgement: the simulator sends a state again when its command does not come
# (resend_s), and the controller answers a repeated state again.  So their publishers offer
# best effort by default; Fast DDS's reliable writer cost about 30 us of CPU per round trip
# here (a bare ping-pong: 8,200 against 14,100 round trips/s).  A learner that records
# per-step topics needs every step: `cpi2 run --record ...` then starts the workers with
# step_reliability:=reliable.  Subscriptions always take best effort, which matches either
# offer.  A keep-last history longer than a rollout lets a lagging reader lose no step.
STEP_RELIABILITIES = dict(
    zip(STEP_RELIABILITY_CHOICES, (ReliabilityPolicy.BEST_EFFORT, ReliabilityPolicy.RELIABLE))
)


_DURABILITIES = {
    "volatile": DurabilityPolicy.VOLATILE,
    "transient_local": DurabilityPolicy.TRANSIENT_LOCAL,
}


def profile(depth: int, reliability: str, durability: str = "volatile") -> QoSProfile:
    """Return a keep-last QoS profile.

    ``reliability`` is ``best_effort`` or ``reliable``, ``durability`` ``volatile`` or
    ``transient_local``: every profile of the graph keeps the last ``depth`` messages.
    """
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=STEP_RELIABILITIES[reliability],
        durability=_DURABILITIES[durability],
    )


def step_qos(reliability: str = "best_effort") -> QoSProfile:
    """Return the per-step topics' QoS with ``reliability``.

    ``reliability`` is a key of :data:`STEP_RELIABILITIES`.
    """
    return profile(1000, reliability)


STEP_QOS = step_qos("best_effort")  # what per-step subscriptions ask for
RELIABLE_STEP_QOS = step_qos("reliable")
# Per-rollout events (start, done, diagnostics): rare, and each one matters.
EVENT_QOS = profile(50, "reliable")
# A late-joining controller still gets the current rollout's policy.
LATCHED_QOS = profile(1, "reliable", "transient_local")
# The policy topic: a worker's current rollout and the next one, handed over while it runs.
POLICY_QOS = profile(2, "reliable", "transient_local")
# The controller's end of it: a reader's history is shared by every writer on the topic, and two
# deep, other publishers' messages (refused, but queued first) could push the learner's out.
POLICY_READER_QOS = profile(64, "reliable", "transient_local")
CLOCK_QOS = profile(1000, "reliable")
# The learner's recording subscriptions' reader queue: several rollouts' worth of steps.
RECORD_QOS = profile(20000, "reliable")
