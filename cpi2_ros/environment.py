"""What ``results.json`` records about the software a run used (the CLI's and the learner's)."""

from __future__ import annotations

import platform

import numpy as np

from .core.engine import numba_available


def environment() -> dict:
    """Return the versions that shaped a run: Python, numpy, the machine, numba if used."""
    env = {
        "python": platform.python_version(),
        "numpy": np.__version__,
        "machine": platform.machine(),
    }
    if numba_available():
        import numba

        env["numba"] = numba.__version__
    return env
