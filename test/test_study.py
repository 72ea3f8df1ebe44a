"""`cpi2 study`: a tiny grid end to end, the table's numbers, and study files that are refused."""

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cpi2_ros.core.experiment import Session
from cpi2_ros.core.settings import load_settings
from cpi2_ros.study import load_study, rollouts_to_bound

pytestmark = pytest.mark.slow  # studies and figures

ROOT = Path(__file__).resolve().parents[1]
CPI2 = Path(sys.executable).parent / "cpi2"

TINY = """\
name: tiny
description: two variants, three cells each
task: via-points
seeds: 2
seed_offset: 4
rollouts: 25
algorithms: {cpi2: [full, fixed], pi2: [diagonal]}
thresholds: [0.2]
variants:
  - name: defaults
    preset: defaults
  - name: stiff
    settings: {policy: {stiffness_init: 300.0}}
  - name: coupling
    task: coupling
    algorithms: {power: [diagonal]}
"""


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    d = tmp_path_factory.mktemp("study")
    (d / "tiny.yaml").write_text(TINY)
    p = subprocess.run(
        [str(CPI2), "study", str(d / "tiny.yaml"), "--out", str(d / "out"), "--quiet"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert p.returncode == 0, p.stdout + p.stderr
    return d / "out", p.stdout


def test_tiny_study_writes_json_table_and_figures(tiny):
    out, stdout = tiny
    doc = json.loads((out / "study.json").read_text())
    cells = [(c["variant"], c["algorithm"], c["structure"]) for c in doc["cells"]]
    assert cells == [
        ("defaults", "cpi2", "full"),
        ("defaults", "cpi2", "fixed"),
        ("defaults", "pi2", "diagonal"),
        ("stiff", "cpi2", "full"),
        ("stiff", "cpi2", "fixed"),
        ("stiff", "pi2", "diagonal"),
        ("coupling", "power", "diagonal"),
    ]
    table = (out / "study.md").read_text()
    rows = [line for line in table.splitlines() if line.startswith("| ") and "variant" not in line]
    assert len(rows) == 7 and "produced by: cpi2 study" in table
    for name in ("study.png", "ellipses.png"):
        assert (out / name).stat().st_size > 10_000  # a real figure, not an empty canvas
    assert table in stdout


def test_tiny_study_cells_are_the_sessions_they_name(tiny):
    """A cell's numbers are those of a Session with its settings; the table prints its medians."""
    out, _ = tiny
    doc = json.loads((out / "study.json").read_text())
    cell = doc["cells"][4]  # stiff, cpi2, fixed
    s = load_settings(
        "via-points",
        overrides={
            "policy": {"stiffness_init": 300.0, "stiffness_structure": "fixed"},
            "experiment": {"rollouts": 25},
        },
    )
    assert cell["settings"]["policy"] == s["policy"]
    ref = Session(s, "cpi2", [4, 5]).run_all().result()
    assert cell["final_noiseless_cost"] == ref["final_noiseless_cost"]
    assert cell["final_cost_stats"]["median"] == float(np.median(ref["final_noiseless_cost"]))
    row = [
        r
        for r in (out / "study.md").read_text().splitlines()
        if r.startswith("| stiff | C-PI² | fixed")
    ][0]
    assert f"{np.median(ref['final_noiseless_cost']):.3g}" in row
    assert doc["cells"][6]["task"] == "coupling" and doc["cells"][6]["settings"]["plant"]["field"][
        "push"
    ] == [0.0, 4.0]


def test_rollouts_to_bound_needs_lasting_success():
    errors = np.array([[[0.3]], [[0.1]], [[0.3]], [[0.1]], [[0.05]]])  # (E, S=1, V=1)
    assert rollouts_to_bound([10, 15, 20, 25, 30], errors, 0.2) == [25]
    assert rollouts_to_bound([10, 15, 20, 25, 30], errors, 0.01) == [None]


@pytest.mark.parametrize(
    "text, key",
    [
        ("task: via-points\nseed: 3\n", "seed"),
        ("variants:\n  - name: a\n    setings: {}\n", "variants[0].setings"),
        (
            "variants:\n  - name: a\n    settings: {policy: {stifness_init: 3.0}}\n",
            "policy.stifness_init",
        ),
        ("algorithms: {cpi2: [upper]}\n", "upper"),
        ("algorithms: [sgd]\n", "sgd"),
        ("task: nowhere\n", "task"),
        ("variants:\n  - preset: no-such-preset\n", "no-such-preset"),
        ("variants:\n  - name: a\n    settings: {experiment: {seeds: 3}}\n", "experiment"),
        ("seeds: 0\n", "seeds"),
        ("thresholds: [-1]\n", "thresholds"),
    ],
)
def test_bad_study_files_name_the_key(tmp_path, text, key):
    f = tmp_path / "bad.yaml"
    f.write_text(text)
    with pytest.raises(ValueError, match=re.escape(key)):
        load_study(f)
    p = subprocess.run(
        [str(CPI2), "study", str(f), "--out", str(tmp_path / "o")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert p.returncode == 2 and key in p.stderr and "Traceback" not in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("name", sorted(p.name for p in (ROOT / "studies").glob("*.yaml")))
def test_shipped_studies_load(name):
    """Every shipped study file parses and resolves to valid settings for each of its cells."""
    study = load_study(ROOT / "studies" / name)
    assert study["cells"] and study["seeds"] == 10 and study["rollouts"] == 2005
