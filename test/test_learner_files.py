"""The learner node's run-folder helpers that need no DDS participant: its per-epoch log line."""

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
