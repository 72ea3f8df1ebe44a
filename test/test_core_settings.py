"""Settings: defaults, presets, YAML config, overrides and SettingsError naming the key."""

import copy
import math

import numpy as np
import pytest

from cpi2_ros.core import settings as S
from cpi2_ros.core.settings import DEFAULTS, SettingsError, load_settings, n_steps


def test_defaults_are_the_papers():
    """Check the paper's defaults: N = 250, via steps 100 and 200, K = 10, sigma = 5, ..."""
    s = load_settings("via-points")
    assert n_steps(s) == 250 and s["task"]["name"] == "via-points"
    assert [round(t / s["plant"]["dt"]) for t in s["task"]["via_times"]] == [100, 200]
    assert (s["policy"]["n_basis"], s["policy"]["width"], s["policy"]["kappa_v"]) == (
        10,
        0.5,
        10.0,
    )
    assert (s["learner"]["n_rollouts"], s["learner"]["n_reuse"], s["learner"]["h_lambda"]) == (
        10,
        5,
        10.0,
    )
    assert (s["exploration"]["mu"], s["exploration"]["stiffness"], s["exploration"]["decay"]) == (
        0.03,
        10.0,
        0.99,
    )
    assert s["learner"]["power_lambda"] == 1e9 and s["learner"]["power_decay"] == "fractional"


def test_task_presets():
    """via-gains fits the stiffness with kappa 25; the boolean task drops the control cost."""
    g = load_settings("via-gains")
    assert g["policy"]["fit_stiffness"] is True and g["policy"]["kappa_v"] == 25.0
    assert g["experiment"]["algorithms"] == ["cpi2", "power"]
    b = load_settings("via-points-boolean")
    assert b["task"]["control_weight"] == 0.0 and b["experiment"]["algorithms"] == ["cpi2"]


def test_load_does_not_mutate_defaults():
    """Overrides change the returned settings only, never DEFAULTS."""
    before = copy.deepcopy(DEFAULTS)
    s = load_settings("via-points", overrides={"task": {"via_points": [[0.1, 0.1], [0.2, 0.2]]}})
    s["plant"]["x0"][0] = 5.0
    assert DEFAULTS == before


def test_yaml_file_and_overrides_order(tmp_path):
    """A YAML config changes its keys (ints become floats where floats are expected).

    Overrides win.
    """
    cfg = tmp_path / "c.yaml"
    cfg.write_text(
        "task:\n  via_points: [[0.3, 0.5], [0.7, 0.9]]\n  via_times: [0.1, 0.3]\n"
        "learner:\n  h_lambda: 5\n"
    )
    s = load_settings("via-points", config=cfg)
    assert s["task"]["via_points"] == [[0.3, 0.5], [0.7, 0.9]] and s["task"]["via_times"] == [
        0.1,
        0.3,
    ]
    assert s["learner"]["h_lambda"] == 5.0 and isinstance(s["learner"]["h_lambda"], float)
    s2 = load_settings("via-points", config=cfg, overrides={"learner": {"h_lambda": 20.0}})
    assert s2["learner"]["h_lambda"] == 20.0 and s2["task"]["via_times"] == [0.1, 0.3]
    empty = tmp_path / "e.yaml"
    empty.write_text("")
    assert load_settings("via-points", config=empty) == load_settings("via-points")


BAD = [
    ({"plant": {"masss": 1.0}}, "plant.masss"),
    ({"bogus": {"x": 1}}, "bogus"),
    ({"plant": 3}, "plant"),
    ({"plant": {"mass": "heavy"}}, "plant.mass"),
    ({"learner": {"n_rollouts": 10.5}}, "learner.n_rollouts"),
    ({"learner": {"n_rollouts": True}}, "learner.n_rollouts"),
    ({"policy": {"fit_stiffness": 1}}, "policy.fit_stiffness"),
    ({"learner": {"power_decay": 3}}, "learner.power_decay"),
    ({"learner": {"power_decay": "exponential"}}, "learner.power_decay"),
    ({"task": {"via_points": "0.4 0.2"}}, "task.via_points"),
    ({"plant": {"dt": float("nan")}}, "plant.dt"),
    ({"task": {"weight": float("inf")}}, "task.weight"),
    ({"task": {"via_points": [[0.4, float("nan")], [0.6, 0.8]]}}, "task.via_points"),
    ({"plant": {"mass": -1.0}}, "plant.mass"),
    ({"task": {"via_times": [0.201, 0.4]}}, "task.via_times"),
    ({"task": {"via_times": [0.2, 0.5]}}, "task.via_times"),
    ({"task": {"via_times": [0.0, 0.4]}}, "task.via_times"),
    ({"task": {"via_times": [-0.2, 0.4]}}, "task.via_times"),
    ({"task": {"via_times": [0.2]}}, "task.via_times"),
    ({"learner": {"n_reuse": 10}}, "learner.n_reuse"),
    ({"learner": {"n_reuse": 15}}, "learner.n_reuse"),
    ({"learner": {"n_reuse": -1}}, "learner.n_reuse"),
    ({"exploration": {"decay": 1.5}}, "exploration.decay"),
    ({"experiment": {"algorithms": ["cpi2", "sgd"]}}, "experiment.algorithms"),
    ({"experiment": {"rollouts": 0}}, "experiment.rollouts"),
    ({"plant": {"x0": [0.0, 0.0, 0.0]}}, "plant.x0"),
    ({"policy": {"stiffness_range": [200.0, 100.0]}}, "policy.stiffness_range"),
]


@pytest.mark.parametrize("override,key", BAD, ids=[k for _, k in BAD])
def test_bad_values_raise_naming_key(override, key):
    """Bad values raise SettingsError naming the key.

    Unknown keys, wrong types, non-finite, out-of-range or inconsistent values.
    """
    with pytest.raises(SettingsError) as err:
        load_settings("via-points", overrides=override)
    assert key in str(err.value)


def test_bad_values_in_yaml_file(tmp_path):
    """A YAML file with NaN, an unknown key or an off-grid via time raises SettingsError."""
    for text, key in [
        ("plant:\n  dt: .nan\n", "plant.dt"),
        ("task:\n  via_point: [[0, 0]]\n", "task.via_point"),
        ("task:\n  via_times: [0.2001, 0.4]\n", "task.via_times"),
        ("learner:\n  n_reuse: 10\n", "learner.n_reuse"),
    ]:
        p = tmp_path / "bad.yaml"
        p.write_text(text)
        with pytest.raises(SettingsError, match=key.replace(".", r"\.")):
            load_settings("via-points", config=p)


def test_bad_files_and_task_names(tmp_path):
    """Bad config files raise SettingsError.

    Missing files, invalid YAML, non-mapping YAML, task.name in a config and unknown tasks.
    """
    with pytest.raises(SettingsError):
        load_settings("via-points", config=tmp_path / "missing.yaml")
    (tmp_path / "bad.yaml").write_text("task: [unclosed\n")
    with pytest.raises(SettingsError):
        load_settings("via-points", config=tmp_path / "bad.yaml")
    (tmp_path / "list.yaml").write_text("- 1\n- 2\n")
    with pytest.raises(SettingsError):
        load_settings("via-points", config=tmp_path / "list.yaml")
    with pytest.raises(SettingsError, match="task.name"):
        load_settings("via-points", config={"task": {"name": "via-gains"}})
    with pytest.raises(SettingsError):
        load_settings("via-pointz")


def test_via_gains_needs_one_time_per_gain():
    """In via-gains the via_times count must match via_gains, not via_points."""
    with pytest.raises(SettingsError, match="via_times"):
        load_settings("via-gains", overrides={"task": {"via_times": [0.1, 0.2, 0.3]}})
    s = load_settings(
        "via-gains", overrides={"task": {"via_points": [[0.5, 0.5]], "via_times": [0.2, 0.4]}}
    )
    assert len(s["task"]["via_gains"]) == 2


def test_non_integer_step_count_rejected():
    """Duration / dt must be an integer."""
    with pytest.raises(SettingsError, match="duration"):
        load_settings("via-points", overrides={"plant": {"dt": 0.003}})


SHAPE_BUGS = [
    ({"task": {"via_points": [0.4, 0.2]}}, "task.via_points"),
    ({"task": {"via_times": [[0.2], [0.4]]}}, "task.via_times"),
    ({"plant": {"x0": ["a", "b"]}}, "plant.x0"),
    ({"task": {"via_points": [[0.4, "a"], [0.6, 0.8]]}}, "task.via_points"),
    ({"plant": {"x0": [[0.0, 0.0], [0.0, 0.0]]}}, "plant.x0"),
    ({"policy": {"stiffness_range": [[100.0, 200.0], [1.0, 2.0]]}}, "policy.stiffness_range"),
    ({"task": {"via_gains": [[250.0, 20.0], [20.0, 150.0]]}}, "task.via_gains"),
]


@pytest.mark.parametrize(
    "override,key", SHAPE_BUGS, ids=[k + str(i) for i, (_, k) in enumerate(SHAPE_BUGS)]
)
def test_list_shape_and_element_type_raise_naming_key(override, key):
    """A list setting with wrong nesting or non-numeric entries raises SettingsError naming it."""
    with pytest.raises(SettingsError) as err:
        load_settings("via-points", overrides=override)
    assert key in str(err.value)


def test_get_dotted():
    """settings.get reads nested keys with dotted names."""
    s = load_settings("via-points")
    assert S.get(s, "task.tolerance") == 0.01 and math.isclose(S.get(s, "plant.dt"), 0.002)
    assert np.asarray(S.get(s, "task.via_points")).shape == (2, 2)
