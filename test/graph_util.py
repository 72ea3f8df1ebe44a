"""Helpers for tests that start ROS 2 processes: private domains, reaping, graph snapshots."""

from __future__ import annotations

import itertools
import os
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

from cpi2_ros.bench.processes import ros_env  # noqa: F401 - own domain, localhost discovery

_ids = itertools.count()
BIN = Path(sys.executable).parent
# How long a process the tests wait for may go without printing a line before they give up.
# Deadlines move with progress (each line), not with a wall time guessed on an idle machine:
# a loaded machine makes a run slower, not silent.  CPI2_TEST_STALL_S overrides it.
STALL_S = float(os.environ.get("CPI2_TEST_STALL_S", "180"))


def fresh_domain_id() -> int:
    """Return a ROS_DOMAIN_ID no other test of this session uses (120..219, offset by the pid)."""
    return 120 + (os.getpid() * 7 + next(_ids)) % 100


def reap(*procs: subprocess.Popen, timeout: float = 30.0) -> None:
    """Stop processes (SIGINT, then SIGKILL) and wait for them.

    ``cpi2 run`` itself gives each stage of its shutdown (SIGINT, SIGTERM) 5 s: a shorter wait
    here would kill it before its children, and leave them running.
    """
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


class Output:
    """The lines a process prints, read on a thread, with the time of the last one."""

    def __init__(self, proc: subprocess.Popen):
        self.proc, self.lines, self.last = proc, [], time.monotonic()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line)
            self.last = time.monotonic()

    def wait(self, stall_s: float = STALL_S) -> str:
        """Wait until the process exits.

        AssertionError (and the process killed) if it printed nothing for ``stall_s`` seconds.
        """
        while self.proc.poll() is None:
            if time.monotonic() - self.last > stall_s:
                self.proc.kill()
                self.proc.wait()
                raise AssertionError(
                    f"no output for {stall_s:g} s (killed):\n{''.join(self.lines[-40:])}"
                )
            time.sleep(0.05)
        self._thread.join(10)
        return "".join(self.lines)


def communicate(proc: subprocess.Popen, stall_s: float = STALL_S) -> str:
    """Run ``proc.communicate()`` with a deadline that moves with its output (:class:`Output`).

    For a process with a text stdout pipe.
    """
    return Output(proc).wait(stall_s)


def cpi2(*args: str, domain_id: int, **kw) -> subprocess.Popen:
    return subprocess.Popen(
        [str(BIN / "cpi2"), *args],
        env=ros_env(domain_id),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        **kw,
    )


def run_args(rollouts: int, seed: int, out, domain_id: int, *extra: str) -> list[str]:
    """Return ``run --rollouts R --seed S --out OUT --domain-id N EXTRA``: a ``cpi2 run``.

    Its task and algorithm are ``cpi2 run``'s defaults (via-points, cpi2) unless EXTRA names them.
    """
    return [
        "run",
        *("--rollouts", str(rollouts), "--seed", str(seed)),
        *("--out", str(out), "--domain-id", str(domain_id)),
        *extra,
    ]


def cpi2_run(*args: str, domain_id: int | None = None) -> tuple[int, str]:
    """Run ``cpi2 run ARGS`` to its end in ``domain_id`` (default a fresh one); status, output.

    The process is reaped whatever happens, so that a failing test leaves no graph behind.
    """
    domain = fresh_domain_id() if domain_id is None else domain_id
    proc = cpi2("run", *args, "--domain-id", str(domain), domain_id=domain)
    try:
        stdout = communicate(proc)
    finally:
        reap(proc)
    return proc.returncode, stdout


def inprocess_result(
    rollouts: int, seed: int, algorithm: str = "cpi2", task: str = "via-points", config=None
) -> dict:
    """Return the in-process result of one seed: the numbers a graph run must reproduce."""
    from cpi2_ros.core.experiment import one_seed

    return one_seed(task, algorithm, rollouts, seed, config)


@contextmanager
def rclpy_context(domain_id: int):
    """Return an rclpy context (and a node) in ``domain_id``, shut down afterwards."""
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
