"""Helpers for tests that start ROS 2 processes: private domains, reaping, graph snapshots."""

from __future__ import annotations

import itertools
import os
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

_ids = itertools.count()
BIN = Path(sys.executable).parent


def fresh_domain_id() -> int:
    """A ROS_DOMAIN_ID no other test of this session uses (120..219, offset by the pid)."""
    return 120 + (os.getpid() * 7 + next(_ids)) % 100


def ros_env(domain_id: int, **extra) -> dict:
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               PYTHONUNBUFFERED="1")
    env.update({k: str(v) for k, v in extra.items()})
    return env


def reap(*procs: subprocess.Popen, timeout: float = 10.0) -> None:
    """Stop processes (SIGINT, then SIGKILL) and wait for them."""
    for p in procs:
        if p.poll() is None:
            p.send_signal(2)
    end = time.monotonic() + timeout
    for p in procs:
        try:
            p.wait(max(end - time.monotonic(), 0.1))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def cpi2(*args: str, domain_id: int, **kw) -> subprocess.Popen:
    return subprocess.Popen([str(BIN / "cpi2"), *args], env=ros_env(domain_id), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, **kw)


@contextmanager
def rclpy_context(domain_id: int):
    """An rclpy context (and a node) in ``domain_id``, shut down afterwards."""
    import rclpy
    from rclpy.context import Context

    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    ctx = Context()
    rclpy.init(context=ctx, domain_id=domain_id)
    node = rclpy.create_node(f"probe_{os.getpid()}", context=ctx)
    try:
        yield node
    finally:
        node.destroy_node()
        rclpy.shutdown(context=ctx)
