"""The figures in one, two and three dimensions: ``cpi2 reproduce`` writes them for every D."""

import json
from pathlib import Path

import matplotlib.image as mpimg
import pytest

from cpi2_ros.cli import main

pytestmark = pytest.mark.slow  # figures

PRESETS = Path(__file__).resolve().parents[1] / "config" / "presets"
CASES = [
    ("via-points", PRESETS / "via-points-1d.yaml", "fig2_trajectories.png", 1),
    ("via-points", PRESETS / "via-points-3d.yaml", "fig2_trajectories.png", 3),
    ("coupling", PRESETS / "coupling-3d.yaml", "fig2_coupling.png", 3),
    ("via-gains", None, "fig3_stiffness.png", 2),
]


@pytest.mark.parametrize("task, config, figure, D", CASES)
def test_reproduce_writes_the_figures_of_any_dimension(tmp_path, task, config, figure, D):
    args = [
        "reproduce",
        "--task",
        task,
        "--seeds",
        "2",
        "--rollouts",
        "30",
        "--out",
        str(tmp_path),
        "--quiet",
    ]
    assert main(args + (["--config", str(config)] if config else [])) == 0
    results = json.loads((tmp_path / "results.json").read_text())
    assert len(results["settings"]["demo"]["start"]) == D
    for name in ("fig1_cost.png", figure):
        img = mpimg.imread(tmp_path / name)
        assert img.ndim == 3 and img.shape[0] > 300 and img.shape[1] > 300
    if D == 3:  # one 3-D panel (5.2 in at 110 dpi) per algorithm drawn
        panels = len(results["algorithms"]) - (
            task == "coupling" and "pi2" in results["algorithms"]
        )
        assert mpimg.imread(tmp_path / figure).shape[1] == round(5.2 * 110 * panels)


def test_via_gains_figure_draws_every_free_entry(tmp_path):
    """In 3-D, Fig. 3 has a panel for each of the 6 free entries of K_t (two rows of three)."""
    gains = (
        "[[[200.0, 20.0, 0.0], [20.0, 150.0, 10.0], [0.0, 10.0, 180.0]], "
        "[[150.0, 0.0, 0.0], [0.0, 250.0, 0.0], [0.0, 0.0, 150.0]]]"
    )
    cfg = tmp_path / "vg3.yaml"
    cfg.write_text((PRESETS / "via-points-3d.yaml").read_text() + f"  via_gains: {gains}\n")
    out = tmp_path / "out"
    assert (
        main(
            [
                "reproduce",
                "--task",
                "via-gains",
                "--config",
                str(cfg),
                "--seeds",
                "1",
                "--rollouts",
                "20",
                "--out",
                str(out),
                "--quiet",
            ]
        )
        == 0
    )
    assert mpimg.imread(out / "fig3_stiffness.png").shape[:2] == (
        round(2 * 3.6 * 120),
        round(12 * 120),
    )
