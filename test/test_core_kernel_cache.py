"""The generated kernel modules.

Kept on disk so that numba's cache serves later processes, and an in-memory fallback where no
folder is writable; the same numbers either way.
"""

import json
import os
import subprocess
import sys

import pytest

from cpi2_ros.core import engine

pytestmark = pytest.mark.slow  # numba compiles into a fresh cache

ROLLOUT = """
import json, numpy as np
from cpi2_ros.core.dynamics import PointMass
from cpi2_ros.core.engine import rollout
from cpi2_ros.core.policies import Schedules
rng = np.random.default_rng(0)
sch = Schedules(
    rng.normal(size=(3, 40, 2)), rng.normal(size=(3, 40, 2)), 100 + rng.normal(size=(3, 40, 2, 2))
)
print(json.dumps(rollout(sch, 10.0, PointMass(), [0.0, 0.0], [0.0, 0.0], "numba").x.tolist()))
"""


def _run(cache):
    env = dict(os.environ, CPI2_KERNEL_CACHE=str(cache))
    out = subprocess.run(
        [sys.executable, "-c", ROLLOUT], capture_output=True, text=True, env=env, timeout=300
    )
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


@pytest.mark.skipif(not engine.numba_available(), reason="numba not installed")
def test_kernels_are_cached_on_disk_and_give_the_same_numbers(tmp_path):
    first = _run(tmp_path / "cache")
    files = sorted(p.name for p in (tmp_path / "cache").rglob("*"))
    assert any(f.startswith("kernels_d2_") and f.endswith(".py") for f in files)
    assert any(f.endswith(".nbi") for f in files) and any(f.endswith(".nbc") for f in files)
    assert _run(tmp_path / "cache") == first  # loaded from the cache
    blocked = tmp_path / "file"
    blocked.write_text("not a folder")
    assert _run(blocked / "cache") == first  # no writable folder: compiled in memory
