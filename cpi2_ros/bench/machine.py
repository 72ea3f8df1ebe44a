"""What machine and software a bench ran on: cores, CPU, versions, RMW, executors, load."""

from __future__ import annotations

import os
import platform
import subprocess
from pathlib import Path


def _version(*dists: str) -> str | None:
    from importlib import metadata

    for d in dists:
        try:
            return metadata.version(d)
        except metadata.PackageNotFoundError:
            continue
    return None


def _cpu_model() -> str | None:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or None


def _git_state() -> str | None:
    try:
        r = subprocess.run(
            ["git", "describe", "--always", "--dirty"],
            cwd=Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=5,
        )
        return r.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def loadavg() -> list[float] | None:
    """Return the 1, 5 and 15 minute load averages (None where the OS has none)."""
    return list(os.getloadavg()) if hasattr(os, "getloadavg") else None


def machine_info() -> dict:
    """Cores, CPU, Python, rclpy, numpy and numba versions, the RMW and the load."""
    import numpy

    try:
        import psutil

        physical = psutil.cpu_count(logical=False)
    except ImportError:  # pragma: no cover - psutil is a test dependency
        physical = None
    return {
        "cores": os.cpu_count(),
        "physical_cores": physical,
        "cpu": _cpu_model(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "rclpy": _version("ros-rclpy", "rclpy"),
        "numpy": numpy.__version__,
        "numba": _version("numba"),
        "rmw_implementation": os.environ.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp (default)"),
        "loadavg_at_start": loadavg(),
        "git": _git_state(),
    }


def configured_executor() -> str:
    """Return the executor the graph's nodes will build.

    See :func:`cpi2_ros.ros.spin.make_executor`.
    """
    if os.environ.get("CPI2_EXECUTOR", "events") != "single":
        try:
            from rclpy.experimental import EventsExecutor  # noqa: F401

            return "EventsExecutor"
        except ImportError:  # pragma: no cover
            pass
    return "SingleThreadedExecutor"


def graph_executors() -> dict:
    """Return the executor each graph node builds.

    It follows ``CPI2_EXECUTOR`` and the node class's ``executor_kind``.
    """
    import importlib

    env = configured_executor()
    out = {}
    for role, module, cls in (
        ("simulator", "simulator_node", "SimulatorNode"),
        ("controller", "impedance_controller_node", "ImpedanceControllerNode"),
        ("learner", "learner_node", "LearnerNode"),
    ):
        try:
            kind = getattr(
                getattr(importlib.import_module(f"cpi2_ros.ros.{module}"), cls),
                "executor_kind",
                "events",
            )
        except Exception as exc:  # noqa: BLE001 - report, do not fail the bench
            out[role] = f"unknown ({type(exc).__name__})"
            continue
        if callable(kind):  # decided per instance, from its parameters: say so rather than guess
            out[role] = f"per instance ({cls}.executor_kind); {env} unless it returns 'single'"
        else:
            out[role] = "SingleThreadedExecutor" if kind == "single" else env
    return out
