"""The package's layers import in one direction: core <- graph <- ros <- cli, with bags as a leaf.

Every import counts, also those inside functions (a lazy import still ties two modules
together): a module of a layer may import its own layer and the layers below it, never one
above.  ``cpi2_ros.graph.protocol`` (constants only) may be imported from anywhere.

The size limits are checked here too: no function over 80 lines (package, message helpers,
scripts, tests), no node file over 250 lines, and no module over 500 lines whose docstring does
not say why.
"""

import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "cpi2_ros"
# What each part of the package may import from the rest of it (besides itself and the protocol).
ALLOWED = {
    "core": set(),
    "bags": set(),
    "graph": {"core", "bags"},
    "environment": {"core"},
    "plotting": {"core"},
    "study": {"core", "plotting", "environment"},
    "ros": {"core", "bags", "graph", "environment", "plotting"},
    "bench": {"core", "bags", "graph", "ros"},
    "export": {"core", "bags", "graph", "ros"},
    "cli": {"core", "bags", "graph", "ros", "bench", "environment", "plotting", "study", "export"},
}
PROTOCOL = "cpi2_ros.graph.protocol"


def _part(module: str) -> str:
    """``cpi2_ros.ros.replay`` -> ``ros``; ``cpi2_ros.cli`` -> ``cli``."""
    return module.split(".")[1]


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports(path: Path) -> list[str]:
    """Absolute names of the cpi2_ros modules ``path`` imports, anywhere in it."""
    name = _module_name(path)
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if node.module is None or target == "cpi2_ros":  # from . import x: x may be a module
                out += [f"{target}.{a.name}" for a in node.names]
            else:
                out.append(target)
    return [m for m in out if m.startswith("cpi2_ros.")]


MODULES = sorted(p for p in PKG.rglob("*.py") if p.parent != PKG or p.name != "__init__.py")


@pytest.mark.parametrize("path", MODULES, ids=lambda p: str(p.relative_to(PKG)))
def test_module_imports_only_lower_layers(path):
    part = _part(_module_name(path))
    assert part in ALLOWED, (
        f"{path.relative_to(ROOT)}: a part of the package the layer test does not know"
    )
    bad = [
        m
        for m in _imports(path)
        if not m.startswith(PROTOCOL) and _part(m) != part and _part(m) not in ALLOWED[part]
    ]
    assert not bad, f"{path.relative_to(ROOT)} ({part}) imports {bad}"


def test_the_layer_test_sees_relative_imports():
    """The parser resolves ``from ..bags import x`` and ``from .spin import y``.

    Else the test above would pass vacuously.
    """
    got = _imports(PKG / "ros" / "replay.py")
    assert (
        "cpi2_ros.bags" in got and "cpi2_ros.graph.protocol" in got and "cpi2_ros.ros.spin" in got
    )


@pytest.mark.slow
def test_cli_parser_and_bags_import_no_rclpy():
    """``cpi2 reproduce`` (the parser, the in-process commands) and the bag tools need no rclpy."""
    code = (
        "import sys\n"
        "sys.modules['rclpy'] = None  # any import of rclpy now fails\n"
        "import cpi2_ros.bags, cpi2_ros.cli, cpi2_ros.environment, cpi2_ros.graph.protocol\n"
        "cpi2_ros.cli.build_parser().parse_args(['reproduce', '--seeds', '1'])\n"
        "print(sorted(cpi2_ros.environment.environment()))\n"
    )
    r = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT
    )
    assert r.returncode == 0, r.stderr
    assert "'numpy'" in r.stdout and "'python'" in r.stdout


FORBIDDEN_IN_GRAPH = ("rclpy", "rosidl_runtime_py", "msg_helpers", "cpi2_ros.ros")


def _all_imports(path: Path) -> list[str]:
    """Every module name ``path`` imports (absolute or relative), anywhere in it."""
    out = list(_imports(path))
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and not node.level and node.module:
            out.append(node.module)
    return out


@pytest.mark.parametrize("path", sorted((PKG / "graph").glob("*.py")), ids=lambda p: p.name)
def test_graph_imports_no_ros(path):
    """The graph's logic is plain Python: no rclpy, no message types, nothing of the ROS layer."""
    bad = [
        m
        for m in _all_imports(path)
        if m.split(".")[0].endswith("_msgs")
        or any(m == f or m.startswith(f + ".") for f in FORBIDDEN_IN_GRAPH)
    ]
    assert not bad, f"{path.relative_to(ROOT)} imports {bad}"


# Size limits of the project's guide: a function reads in one screen, a node stays thin, and a
# long module says why it is long.  A module's reason is a sentence of its docstring that says
# "over 500 lines" and goes on to name the reason ("Over 500 lines: the argument parser of ...").
MAX_FUNCTION_LINES = 80
MAX_NODE_LINES = 250
MAX_MODULE_LINES = 500
LONG_MODULE_REASON = re.compile(r"\bover\s+500\s+lines\b\W+\w+", re.IGNORECASE)
SIZED = ("cpi2_ros", "msg_helpers", "scripts")


def _sources(*parts: str) -> list[Path]:
    return sorted(p for part in parts for p in (ROOT / part).rglob("*.py"))


def _long_functions(path: Path, limit: int = MAX_FUNCTION_LINES) -> list[str]:
    """``name (N lines)`` of every function or method of ``path`` longer than ``limit`` lines."""
    return [
        f"{node.name} at line {node.lineno} ({node.end_lineno - node.lineno + 1} lines)"
        for node in ast.walk(ast.parse(path.read_text()))
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))
        and node.end_lineno - node.lineno + 1 > limit
    ]


@pytest.mark.parametrize("path", _sources(*SIZED, "test"), ids=lambda p: str(p.relative_to(ROOT)))
def test_no_function_over_80_lines(path):
    long = _long_functions(path)
    assert not long, f"{path.relative_to(ROOT)}: over {MAX_FUNCTION_LINES} lines: {long}"


@pytest.mark.parametrize("path", sorted((PKG / "ros").glob("*_node.py")), ids=lambda p: p.name)
def test_node_files_stay_thin(path):
    n = len(path.read_text().splitlines())
    assert n <= MAX_NODE_LINES, f"{path.relative_to(ROOT)}: {n} lines (> {MAX_NODE_LINES})"


@pytest.mark.parametrize("path", _sources(*SIZED, "test"), ids=lambda p: str(p.relative_to(ROOT)))
def test_long_modules_state_why(path):
    text = path.read_text()
    n = len(text.splitlines())
    if n <= MAX_MODULE_LINES:
        return
    doc = ast.get_docstring(ast.parse(text)) or ""
    assert LONG_MODULE_REASON.search(doc), (
        f"{path.relative_to(ROOT)}: {n} lines, and its docstring does not say why "
        "('Over 500 lines: <the reason>.')"
    )


def test_the_size_tests_see_what_they_limit(tmp_path):
    """A long function, and a long module's docstring with and without its reason, are told apart.

    Else the tests above could pass vacuously.
    """
    body = "\n".join(f"    x{i} = {i}" for i in range(MAX_FUNCTION_LINES))
    src = tmp_path / "long.py"
    src.write_text(f"def f():\n{body}\n\n\ndef g():\n    return 1\n")
    assert [s.split()[0] for s in _long_functions(src)] == ["f"]
    assert LONG_MODULE_REASON.search("Its parts.  Over 500 lines: the schema in one place.")
    assert LONG_MODULE_REASON.search("The module is over 500 lines because it keeps the triples.")
    assert LONG_MODULE_REASON.search("The module is over 500\nlines because it keeps them.")
    assert not LONG_MODULE_REASON.search("A long module about many things.")
    assert not LONG_MODULE_REASON.search("Keep it under (not over 500 lines).")
    assert any(p.name == "simulator_node.py" for p in (PKG / "ros").glob("*_node.py"))
    assert Path(__file__) in _sources(*SIZED, "test")  # the tests' own functions are limited too
