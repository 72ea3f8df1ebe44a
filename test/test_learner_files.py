"""The learner node's run-folder helpers that need no DDS participant.

Its per-epoch log line, the epoch results' bytes and a report-only rollout's bag records.
"""

import rclpy.logging

from cpi2_ros.ros.learner_files import epoch_logger


def test_the_epoch_line_is_logged_as_logger_info_logs_it(capfd):
    logger = rclpy.logging.get_logger("cpi2_epoch_log_test")
    log = epoch_logger(logger)
    text = "epoch    3:    20 rollouts, noiseless cost 1.5 (task achieved)"
    log(text)
    logger.info("the same through info")
    err = capfd.readouterr().err.splitlines()
    assert [line.split("] ", 1)[0] for line in err] == ["[INFO", "[INFO"]
    assert err[0].endswith(f"[cpi2_epoch_log_test]: {text}")
    assert err[1].endswith("[cpi2_epoch_log_test]: the same through info")
    logger.set_level(rclpy.logging.LoggingSeverity.WARN)  # a level set during the run holds
    try:
        log("not shown")
        assert "not shown" not in capfd.readouterr().err
    finally:
        logger.set_level(rclpy.logging.LoggingSeverity.INFO)


def test_the_epoch_results_pack_as_the_serializer_writes_them():
    from rclpy.serialization import deserialize_message, serialize_message
    from std_msgs.msg import Float64, Float64MultiArray

    from msg_helpers.codec import float64_array_cdr, float64_cdr

    for value in (0.0, -0.0, 1.5e-300, 231.80204640854174, float("inf")):
        assert float64_cdr(value) == serialize_message(Float64(data=value))
    for n in range(1, 9):
        costs = [1.0 / (k + 3) for k in range(n)]
        packed, ref = float64_array_cdr(costs), serialize_message(Float64MultiArray(data=costs))
        # bytes 16-19 align the doubles: the serializer leaves them as its buffer held them
        assert len(packed) == len(ref) and packed[:16] + packed[20:] == ref[:16] + ref[20:]
        assert packed[16:20] == bytes(4)
        assert list(deserialize_message(packed, Float64MultiArray).data) == costs
    empty = deserialize_message(float64_array_cdr([]), Float64MultiArray)
    assert list(empty.data) == [] and list(empty.layout.dim) == []


def test_a_report_only_rollout_gives_the_records_rollout_records_makes():
    from types import SimpleNamespace

    from cpi2_ros.graph.recorder import rollout_records
    from cpi2_ros.ros.learner_files import rollout_bag_records

    dt = 2_000_000
    topics = {k: f"/worker_1/{k}" for k in ("policy", "start", "done")}
    w = SimpleNamespace(topics=topics, recorded=[], clock_topic="/worker_1/clock")
    job = SimpleNamespace(data={"sent": (b"policy", b"start"), "done": b"done"})
    t = [7 * dt + k * dt for k in range(5)]
    head = [(topics["policy"], b"policy"), (topics["start"], b"start")]
    want = rollout_records(head, t, [], [], w.clock_topic, (topics["done"], b"done"), dt)
    for record in (["rollout"], ["rollout", "state"]):  # no step rebuilt, none recorded here
        node = SimpleNamespace(dt_ns=dt, record=record)
        got = rollout_bag_records(node, w, job, None, {"t": t})
        assert got == want
        assert [r[2] for r in got] == [t[0], t[0], t[-1] + dt]
