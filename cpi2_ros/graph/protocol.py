"""The graph's protocol constants: the one place for what the nodes, bags and tools share.

Topic names are relative, so that a namespace (``/worker_3``) makes a separate worker; only
``/clock`` is absolute.  QoS profiles are ROS objects and live in :mod:`cpi2_ros.ros.qos`.
"""

#: Nanoseconds per second: stamps and bag log times are integer nanoseconds of sim time.
NS = 1_000_000_000

# A worker's topics (relative names).
STATE, COMMAND, STIFFNESS, DESIRED = "state", "command", "stiffness", "desired"
POLICY, ROLLOUT_START, ROLLOUT_DONE = "policy", "rollout/start", "rollout/done"
DIAGNOSTICS = "diagnostics"
# The simulator's clock, shared by every node with use_sim_time.
CLOCK = "/clock"
# The learner's topics.
NOISELESS_COST, LEARNED_POLICY, ROLLOUT_COSTS = (
    "learning/noiseless_cost",
    "learning/policy",
    "learning/costs",
)

# rollout/done status codes
DONE_OK, DONE_INVALID_COMMAND, DONE_INVALID_STATE, DONE_ABORTED = 0, 1, 2, 3
DONE_STATUS = {
    DONE_OK: "ok",
    DONE_INVALID_COMMAND: "invalid command",
    DONE_INVALID_STATE: "invalid state",
    DONE_ABORTED: "aborted",
}
