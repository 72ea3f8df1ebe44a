"""The test tiers.

Markers (registered in setup.cfg): ``graph`` for tests that start DDS participants (ROS 2
nodes, in this process or as processes of their own), ``slow`` for tests that start other
processes (a learner to kill, pip, colcon, network namespaces) or take over about half a second
(whole sessions, figures, the bench).  ``make test`` runs every test; ``make test-core`` runs
``-m "not graph"``; ``make test-fast`` runs ``-m "not graph and not slow"``.

Without the ROS 2 Python packages (a core-only install, ``pip install -e .`` and the test
tools) only the test files that need none of them are collected.
"""

import importlib.util
from pathlib import Path

NEEDS_NO_ROS = ("test_core_*.py", "test_run_files.py", "test_worker_machines.py")

if importlib.util.find_spec("rclpy") is None:
    _here = Path(__file__).parent
    _no_ros = {p.name for pattern in NEEDS_NO_ROS for p in _here.glob(pattern)}
    collect_ignore = sorted(p.name for p in _here.glob("test_*.py") if p.name not in _no_ros)
