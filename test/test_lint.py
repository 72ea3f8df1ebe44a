"""The repository passes ``ruff check`` with the settings of ruff.toml (ament's style rules)."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _ruff() -> list[str] | None:
    """Return the command that runs ruff: the interpreter's module, else one on the PATH."""
    probe = subprocess.run(
        [sys.executable, "-m", "ruff", "--version"], capture_output=True, text=True
    )
    if probe.returncode == 0:
        return [sys.executable, "-m", "ruff"]
    found = shutil.which(
        "ruff",
        path=os.pathsep.join(
            [str(Path(sys.executable).parent), os.environ.get("PATH", os.defpath)]
        ),
    )
    return [found] if found else None


def test_ruff_check_passes():
    """Run ``ruff check`` over the repository; every finding fails the test and is printed."""
    ruff = _ruff()
    if ruff is None:
        pytest.skip("ruff is not installed (pip install -e '.[test]' installs it)")
    r = subprocess.run(
        [*ruff, "check", "--output-format", "concise", "--no-cache", "."],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    print(r.stdout, r.stderr)
    assert r.returncode == 0, f"ruff check found:\n{r.stdout}{r.stderr}"
