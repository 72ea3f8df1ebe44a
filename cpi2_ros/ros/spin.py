"""Running nodes in a process.

The executor, the spin loop, a clean shutdown (and a watchdog on it).
"""

from __future__ import annotations

import gc
import os
import sys
import threading
from contextlib import contextmanager
from typing import Callable, Iterator, Sequence

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.task import Future

from .params import StartupError


def make_executor(kind: str = "events"):
    """Return the EventsExecutor unless ``kind`` or ``CPI2_EXECUTOR`` is "single".

    The EventsExecutor gives about twice the round trips of the SingleThreadedExecutor here.
    """
    if kind != "single" and os.environ.get("CPI2_EXECUTOR", "events") != "single":
        try:
            from rclpy.experimental import EventsExecutor

            return EventsExecutor()
        except ImportError:  # pragma: no cover - older rclpy
            pass
    return SingleThreadedExecutor()


def executor_name() -> str:
    return (
        type(make_executor()).__name__ if rclpy.ok() else os.environ.get("CPI2_EXECUTOR", "events")
    )


SPIN_SLICE_S = (
    0.05  # how long one executor call spins: the longest a node's exit_code waits to be seen
)
SHUTDOWN_TIMEOUT_S = (
    5.0  # a node process's ROS 2 shutdown takes 0.1 to 2 s here; see exit_if_stuck
)


@contextmanager
def exit_if_stuck(seconds: float | None, code: int, done: str) -> Iterator[None]:
    """End the process with ``code`` (``os._exit``) if the block takes longer than ``seconds``.

    For the ROS 2 shutdown of a process whose work is over: Fast DDS 3.2 can deadlock a
    participant's destruction against a discovery callback for a peer that leaves at that
    moment (seen here once in about 40 replays: ``rmw_fastrtps_shared_cpp::destroy_participant``
    polling in ``DomainParticipant::set_listener`` while a receive thread waits for a mutex in
    ``on_reader_discovery``).  ``done`` says in the warning what had been done.  None: wait.
    """
    if seconds is None:
        yield
        return

    def give_up() -> None:
        print(
            f"[WARN] the ROS 2 shutdown did not finish within {seconds:g} s (a Fast DDS "
            "participant can "
            f"deadlock while a peer leaves); {done}; exiting with status {code}",
            file=sys.stderr,
            flush=True,
        )
        sys.stdout.flush()
        os._exit(code)

    timer = threading.Timer(seconds, give_up)
    timer.daemon = True
    timer.start()
    try:
        yield
    finally:
        timer.cancel()


def run_node(factory: Callable[[], Node], args: Sequence[str] | None = None) -> int:
    """Init rclpy, spin the node from ``factory`` and shut down cleanly on Ctrl-C or SIGTERM.

    A node that cannot start (for example a parameter out of its range) logs one line and
    exits with status 2 instead of a traceback.
    """
    return run_nodes((factory,), args)


def run_nodes(
    factories: Sequence[Callable[[], Node]],
    args: Sequence[str] | None = None,
    shutdown_timeout_s: float | None = SHUTDOWN_TIMEOUT_S,
) -> int:
    """:func:`run_node` for several nodes in one process: one context, one executor.

    This is manual composition (ros2/demos' ``manual_composition``): the nodes share a DDS
    participant, and Fast DDS hands a message from one to another inside the process.  The
    process ends when any node sets ``exit_code``, or on Ctrl-C / SIGTERM; a node that cannot
    start stops them all (status 2).  A shutdown that takes longer than ``shutdown_timeout_s``
    ends the process with the same status (:func:`exit_if_stuck`): it is meant for a node's
    own process (its ``main``), never one that has other work to do.
    """
    rclpy.init(args=args)
    nodes: list[Node] = []
    code = 0
    try:
        for factory in factories:
            nodes.append(factory())
        # What start-up made (modules, rclpy, the loaded kernels: some 10^5 objects) lives as
        # long as the process: kept out of the collector's reach, a full collection no longer
        # scans it (each one cost tens of ms in the learner, a few times per hundred reports).
        gc.collect()
        gc.freeze()
        kinds = {
            k() if callable(k) else k
            for k in (getattr(n, "executor_kind", "events") for n in nodes)
        }
        executor = make_executor("single" if "single" in kinds else "events")
        for node in nodes:
            executor.add_node(node)
        # One call handles every event for up to SPIN_SLICE_S; between calls the nodes' exit codes
        # are read.  A spin_once per event cost the bare ping-pong about 10 us of CPU per side and
        # message (5 paired rounds: 10,204 against 13,399 round trips/s).
        # (EventsExecutor.spin() busy-waits at 100% CPU and ignores signals here.)
        never = Future()
        while rclpy.ok() and all(getattr(n, "exit_code", None) is None for n in nodes):
            executor.spin_until_future_complete(never, timeout_sec=SPIN_SLICE_S)
        code = next((n.exit_code for n in nodes if getattr(n, "exit_code", None)), 0)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except StartupError as exc:
        print(f"[FATAL] {exc}", file=sys.stderr)
        code = 2
    except rclpy.exceptions.InvalidParameterValueException as exc:
        print(f"[FATAL] invalid parameter: {exc}", file=sys.stderr)
        code = 2
    finally:
        for node in nodes:  # files still being written finish first, however slow the disk: the
            # watchdog below is for the ROS 2 shutdown only
            try:
                getattr(node, "close_files", lambda: None)()
            except Exception as exc:  # noqa: BLE001 - reported with the status, the shutdown goes on
                print(
                    f"[ERROR] {node.get_name()}: writing its files failed: {exc!r}",
                    file=sys.stderr,
                )
                code = code or 1
        with exit_if_stuck(
            shutdown_timeout_s,
            code,
            f"{', '.join(n.get_name() for n in nodes) or 'no node'} had stopped",
        ):
            for node in reversed(nodes):
                node.destroy_node()
            rclpy.try_shutdown()
    return code
