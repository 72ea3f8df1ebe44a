"""The core stays pure numpy: no module under cpi2_ros/core imports ROS or the ROS layer."""

import ast
from pathlib import Path

import pytest

CORE = Path(__file__).resolve().parents[1] / "cpi2_ros" / "core"
FORBIDDEN = (
    "rclpy",
    "std_msgs",
    "geometry_msgs",
    "rosgraph_msgs",
    "builtin_interfaces",
    "rcl_interfaces",
    "msg_helpers",
    "mcap",
    "mcap_ros2",
    "cpi2_ros.ros",
)


@pytest.mark.parametrize("path", sorted(CORE.glob("*.py")), ids=lambda p: p.name)
def test_core_module_imports_no_ros(path):
    """Every import in the core module names a non-ROS package (relative ones stay inside)."""
    tree = ast.parse(path.read_text())
    names = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level >= 2:  # from ..ros import x: leaves the core
                names.append("cpi2_ros." + (node.module or ""))
            elif node.level == 0:
                names.append(node.module or "")
    bad = [n for n in names if n.split(".")[0] in FORBIDDEN or n.startswith("cpi2_ros.ros")]
    assert not bad, f"{path.name} imports {bad}"
    if path.name != "__init__.py":
        assert names, f"{path.name}: no imports found (parser broken?)"
