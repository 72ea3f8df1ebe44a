"""One nested settings schema shared by the YAML config, the CLI and ``results.json``.

The defaults below are the paper's values, and our choices where it leaves them open
(``docs/science.md``); they reproduce the paper's ordering.  A config file names only the keys it
changes; an unknown key, a wrong type or a value out of range raises :class:`SettingsError` naming
the key and the value.  Over 500 lines: the whole schema (every key, its type, range and
meaning) in one place, next to the checks that read it.
"""

from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Any, Mapping

import yaml

TASKS = ("via-points", "via-gains", "via-points-boolean", "coupling")
ALGORITHMS = ("cpi2", "pi2", "power")

DEFAULTS: dict[str, Any] = {
    "plant": {
        "mass": 1.0,  # m
        "damping": 1.0,  # d
        "dt": 0.002,
        "duration": 0.5,  # T; N = T / dt steps
        "x0": [0.0, 0.0],
        "v0": [0.0, 0.0],
        # An unmodelled force field F(x) on a stretch of a straight axis (dynamics.ForceField): a
        # divergent ridge across the axis and a constant push.  No force by default (the paper's
        # plant).
        "field": {
            "start": [0.0, 0.0],  # the axis runs from start towards end [m]
            "end": [1.0, 1.0],
            "divergence": 0.0,  # beta: outward force per metre off the axis, at the axis [N/m]
            "width": 0.05,  # w: the ridge force beta*y/(1+(y/w)^2) peaks at |y| = w [m]
            "push": [0.0, 0.0],  # constant force [along, across] the axis [N]
            "stretch": [0.0, 0.0],  # along-distance from start where the field acts, [on, off) [m]
        },
    },
    "demo": {
        "start": [0.0, 0.0],
        "goal": [1.0, 1.0],
        "n_demos": 5,  # jittered demonstrations, used when policy.fit_stiffness is true
        "jitter": [0.05, 0.02],  # std of the mid-course offset per axis [m]
        "seed": 0,
        # the demonstration's movement time; null: plant.duration (it rests at the goal after)
        "duration": None,
    },
    "policy": {
        "n_basis": 10,  # P
        "width": 0.5,  # Gaussian std as a fraction of the centre spacing
        "kappa_v": 10.0,  # scalar damping kappa^V
        "stiffness_init": 150.0,  # K_j = k * I when not fitted
        "fit_stiffness": False,  # K_j from demonstration variability (inverse covariance)
        "stiffness_range": [100.0, 200.0],  # eigenvalue range of the fitted K_j
        "min_eigenvalue": 1.0,  # SPD floor used when projecting perturbed K_j [N/m]
        "max_stiffness": 5000.0,  # largest accepted eigenvalue / gain [N/m]
        # which stiffness entries of each C-DMP K_j are explored and learned: "full" (k11, k12,
        # k22), "diagonal" (k11, k22; k12 keeps its initial value) or "fixed" (none; only mu_j
        # learns)
        "stiffness_structure": "full",
        # The PI2 baseline (per-DoF DMP with diagonal gains): what the paper leaves open
        "dmp_alpha_z": 25.0,
        "dmp_beta_z": 6.25,
        "dmp_nu_end": 0.01,  # phase value at t = T
        "dmp_feedforward": False,  # add the reference acceleration to the tracking law
        # "fixed": kappa_v; "critical": 2 sqrt(K0) (critically damped at the initial gain)
        "dmp_damping": "fixed",
        "dmp_stiffness_init": None,  # K0 of the gains; null: policy.stiffness_init
        "dmp_width": None,  # basis width of the DMP; null: policy.width
    },
    "exploration": {
        "mu": 0.03,  # xi^X on the C-DMP attractors [m]
        "stiffness": 10.0,  # xi^P on the three free entries of each K_j [N/m]
        "dmp_weights": 20.0,  # xi^X on the per-DoF DMP forcing weights
        "dmp_gains": 10.0,  # xi^P on the per-DoF gains [N/m]
        "decay": 0.99,  # gamma
    },
    "learner": {
        "n_rollouts": 10,  # K
        "n_reuse": 5,  # sigma, the best rollouts kept (PI2) / used (PoWER)
        "h_lambda": 10.0,
        "power_lambda": 1.0e9,
        "power_decay": "fractional",  # "fractional": gamma^(v/(K-s-1)); "literal": gamma^v/(K-s-1)
    },
    "task": {
        "via_points": [[0.4, 0.2], [0.6, 0.8]],
        "via_times": [0.2, 0.4],
        "weight": 1.0e10,  # w_1 = w_2 on the via-point errors
        "control_weight": 1.0e-3,  # R = r * I
        "tolerance": 0.01,  # via-point success radius [m]
        "via_gains": [[[250.0, 20.0], [20.0, 150.0]], [[150.0, -20.0], [-20.0, 250.0]]],
        "gain_weight": 1.0e5,
        "gain_tolerance": 5.0,  # ||K_t - K_i||_F success bound [N/m]
        # terminal cost phi = goal_weight * ||x_N - demo.goal||^2 on the final state (0: none, as
        # in the paper)
        "goal_weight": 0.0,
        "goal_tolerance": 0.02,  # goal success radius of the coupling task [m]
        # coupling: a straight corridor through corridor[0] and corridor[1]; cost on the distances
        # across it of the mass and of its virtual equilibrium point x_d
        "corridor": [[0.0, 0.0], [1.0, 1.0]],
        "corridor_weight": 1.0e7,  # w_c on y^2 + y_d^2 at every step
        "corridor_tolerance": 0.01,  # success: |y| within this at every step [m]
        # w_K on tr(K_t) at every step (the effort of holding a stiffness)
        "stiffness_weight": 1.0,
        # radii of the boolean success tests of via-points-boolean: 1 cm to 50 cm in 1 cm steps
        "boolean_levels": [round(0.01 * i, 2) for i in range(1, 51)],
    },
    "experiment": {
        "seeds": 10,
        "seed_offset": 0,
        "rollouts": 2005,
        "algorithms": ["cpi2", "pi2", "power"],
        "engine": "auto",  # "auto" (compiled when numba is present), "numba" or "numpy"
    },
}

# Presets applied on top of DEFAULTS for a task, before the user's config.
TASK_PRESETS: dict[str, dict[str, Any]] = {
    "via-points": {},
    "via-gains": {
        "policy": {"kappa_v": 25.0, "fit_stiffness": True},
        "experiment": {"algorithms": ["cpi2", "power"]},
    },
    # No control cost: it would break every tie of the piecewise-constant cost (docs/science.md).
    "via-points-boolean": {
        "task": {"control_weight": 0.0},
        "experiment": {"algorithms": ["cpi2"]},
    },
    # The mass crosses the last 0.21 m of a 45-degree corridor in a sideways push of 4 N and holds
    # the
    # goal in it for 0.25 s (see docs/science.md); the basis keeps the paper's density (10 per 0.5
    # s).
    "coupling": {
        "plant": {"duration": 0.75, "field": {"push": [0.0, 4.0], "stretch": [1.2, 3.0]}},
        "demo": {"duration": 0.5},
        "policy": {"n_basis": 15},
        "exploration": {"mu": 0.005},
        "task": {"goal_weight": 1.0e6},
        "learner": {"power_lambda": 1.0e5},
        "experiment": {"algorithms": ["cpi2", "power", "pi2"]},
    },
}

_POSITIVE = (
    "plant.mass",
    "plant.dt",
    "plant.duration",
    "policy.width",
    "policy.kappa_v",
    "policy.stiffness_init",
    "policy.min_eigenvalue",
    "policy.max_stiffness",
    "policy.dmp_alpha_z",
    "policy.dmp_beta_z",
    "learner.h_lambda",
    "learner.power_lambda",
    "task.tolerance",
    "task.gain_tolerance",
    "task.goal_tolerance",
    "task.corridor_tolerance",
    "plant.field.width",
)
_NON_NEGATIVE = (
    "plant.damping",
    "exploration.mu",
    "exploration.stiffness",
    "exploration.dmp_weights",
    "exploration.dmp_gains",
    "task.weight",
    "task.control_weight",
    "task.gain_weight",
    "experiment.seed_offset",
    "demo.seed",
    "task.goal_weight",
    "task.corridor_weight",
    "task.stiffness_weight",
    "plant.field.divergence",
)
_OPTIONAL_NUMBERS = {
    "demo.duration": "plant.duration",
    "policy.dmp_stiffness_init": "policy.stiffness_init",
    "policy.dmp_width": "policy.width",
}
_CHOICES = {
    "policy.stiffness_structure": ("full", "diagonal", "fixed"),
    "policy.dmp_damping": ("fixed", "critical"),
    "learner.power_decay": ("fractional", "literal"),
    "experiment.engine": ("auto", "numba", "numpy"),
}


class SettingsError(ValueError):
    """A config key or value that cannot be used; the message names both."""


def _deep_update(base: dict, update: Mapping, prefix: str = "") -> None:
    for key, value in update.items():
        name = f"{prefix}{key}"
        if key not in base:
            raise SettingsError(f"unknown setting '{name}'")
        if isinstance(base[key], dict):
            if not isinstance(value, Mapping):
                raise SettingsError(f"setting '{name}' must be a mapping, got {value!r}")
            _deep_update(base[key], value, f"{name}.")
        else:
            base[key] = _coerce(name, base[key], value)


def _coerce(name: str, default: Any, value: Any) -> Any:
    if name in _OPTIONAL_NUMBERS and value is None:  # null: "the value of the key it defaults to"
        return None
    if default is None:
        default = 0.0
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise SettingsError(f"setting '{name}' must be true or false, got {value!r}")
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise SettingsError(f"setting '{name}' must be an integer, got {value!r}")
        return value
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise SettingsError(
                f"setting '{name}' must be a number, got {value!r}{_yaml_hint(value)}"
            )
        return float(value)
    if isinstance(default, str):
        if not isinstance(value, str):
            raise SettingsError(f"setting '{name}' must be a string, got {value!r}")
        return value
    if isinstance(default, list):
        if not isinstance(value, (list, tuple)):
            raise SettingsError(f"setting '{name}' must be a list, got {value!r}")
        return _coerce_list(name, value, _depth(default), _leaf_is_str(default), value)
    raise SettingsError(f"setting '{name}' has an unsupported type")  # pragma: no cover


def _yaml_hint(value: Any) -> str:
    """YAML 1.1 reads ``1.0e6`` (no sign in the exponent) as text: say so."""
    try:
        float(value)
    except (TypeError, ValueError):
        return ""
    return (
        " (YAML reads an exponent without a sign as text: write 1.0e+6, not 1.0e6)"
        if isinstance(value, str)
        else ""
    )


def _depth(v: Any) -> int:
    return 1 + _depth(v[0]) if isinstance(v, list) and v else int(isinstance(v, list))


def _leaf_is_str(v: Any) -> bool:
    while isinstance(v, list) and v:
        v = v[0]
    return isinstance(v, str)


def _coerce_list(name: str, value: Any, depth: int, strings: bool, whole: Any) -> Any:
    """Check a list against its default's nesting depth and element type."""
    if depth > 0:
        if not isinstance(value, (list, tuple)):
            raise SettingsError(
                f"setting '{name}' must be a list nested like its default, got {whole!r}"
            )
        return [_coerce_list(name, v, depth - 1, strings, whole) for v in value]
    if strings:
        if not isinstance(value, str):
            raise SettingsError(f"setting '{name}' must hold strings, got {whole!r}")
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise SettingsError(
            f"setting '{name}' must hold numbers nested like its default, got {whole!r}"
        )
    return float(value)


def get(settings: Mapping, dotted: str) -> Any:
    """Return ``settings['a']['b']`` for ``dotted == 'a.b'``."""
    node: Any = settings
    for part in dotted.split("."):
        node = node[part]
    return node


def _finite(name: str, value: Any) -> None:
    if isinstance(value, Mapping):
        for key, v in value.items():
            _finite(f"{name}.{key}", v)
    elif isinstance(value, list):
        for v in value:
            _finite(name, v)
    elif isinstance(value, float) and not math.isfinite(value):
        raise SettingsError(f"setting '{name}' must be finite, got {value!r}")


def validate(s: Mapping) -> None:
    """Check ranges and cross-key consistency; raise :class:`SettingsError` on a problem."""
    _check_ranges(s)
    _check_plant_and_policy(s)
    _check_learner(s)
    _check_task(s["task"], s["plant"])
    _check_experiment(s)


def _check_ranges(s: Mapping) -> None:
    """Every number finite, and each key of the range tables within its range or choices."""
    for section, values in s.items():
        for key, value in values.items():
            _finite(f"{section}.{key}", value)
    for name in _OPTIONAL_NUMBERS:
        if get(s, name) is not None and not get(s, name) > 0:
            raise SettingsError(f"setting '{name}' must be > 0 or null, got {get(s, name)!r}")
    for name in _POSITIVE:
        if not get(s, name) > 0:
            raise SettingsError(f"setting '{name}' must be > 0, got {get(s, name)!r}")
    for name in _NON_NEGATIVE:
        if get(s, name) < 0:
            raise SettingsError(f"setting '{name}' must be >= 0, got {get(s, name)!r}")
    for name, choices in _CHOICES.items():
        if get(s, name) not in choices:
            raise SettingsError(
                f"setting '{name}' must be one of {', '.join(choices)}, got {get(s, name)!r}"
            )


def _check_plant_and_policy(s: Mapping) -> None:
    """Check the whole number of steps, D, the demonstration and the stiffness limits' order."""
    plant, pol = s["plant"], s["policy"]
    n_steps = plant["duration"] / plant["dt"]
    if abs(n_steps - round(n_steps)) > 1e-9 * n_steps or round(n_steps) < 2:
        raise SettingsError(f"plant.duration / plant.dt must be an integer >= 2, got {n_steps!r}")
    _check_dimensions(s)
    if s["demo"]["duration"] is not None and s["demo"]["duration"] > plant["duration"] + 1e-12:
        raise SettingsError(
            "setting 'demo.duration' must not exceed plant.duration, got "
            f"{s['demo']['duration']!r}"
        )
    if pol["n_basis"] < 2:
        raise SettingsError(f"setting 'policy.n_basis' must be >= 2, got {pol['n_basis']!r}")
    lo, hi = (pol["stiffness_range"] + [None, None])[:2]
    if len(pol["stiffness_range"]) != 2 or not 0 < lo <= hi:
        raise SettingsError(
            "setting 'policy.stiffness_range' must be [low, high] with 0 < low <= high, got "
            f"{pol['stiffness_range']!r}"
        )
    inits = [pol["stiffness_init"]] + (
        [] if pol["dmp_stiffness_init"] is None else [pol["dmp_stiffness_init"]]
    )
    if pol["min_eigenvalue"] > min(*inits, lo) or pol["max_stiffness"] < max(*inits, hi):
        raise SettingsError(
            "settings 'policy.min_eigenvalue' <= initial stiffness <= 'policy.max_stiffness' must "
            "hold"
        )
    if s["demo"]["n_demos"] < 2:
        raise SettingsError(f"setting 'demo.n_demos' must be >= 2, got {s['demo']['n_demos']!r}")


def _check_learner(s: Mapping) -> None:
    """Check the exploration decay, and the rollouts per update the reuse and PoWER need."""
    learner = s["learner"]
    if not 0 < s["exploration"]["decay"] <= 1:
        raise SettingsError(
            f"setting 'exploration.decay' must be in (0, 1], got {s['exploration']['decay']!r}"
        )
    if learner["n_rollouts"] < 2:
        raise SettingsError(
            f"setting 'learner.n_rollouts' must be >= 2, got {learner['n_rollouts']!r}"
        )
    if not 0 <= learner["n_reuse"] < learner["n_rollouts"]:
        raise SettingsError(
            "setting 'learner.n_reuse' must satisfy 0 <= n_reuse < learner.n_rollouts, "
            f"got {learner['n_reuse']!r}"
        )
    if learner["power_decay"] == "literal" and learner["n_rollouts"] - learner["n_reuse"] - 1 < 1:
        raise SettingsError(
            "the literal PoWER decay needs learner.n_rollouts - learner.n_reuse - 1 >= 1"
        )


def _check_task(task: Mapping, plant: Mapping) -> None:
    """One via time per target, each inside the rollout and on the step grid; boolean radii."""
    targets = task["via_gains"] if task.get("name") == "via-gains" else task["via_points"]
    if len(task["via_times"]) != len(targets):
        kind = "via-gain" if task.get("name") == "via-gains" else "via-point"
        raise SettingsError(
            f"setting 'task.via_times' needs one time per {kind}, "
            f"got {len(task['via_times'])} times for {len(targets)}"
        )
    for t in task["via_times"]:
        k = t / plant["dt"]
        if not 0 < t < plant["duration"] or abs(k - round(k)) > 1e-6:
            raise SettingsError(
                f"setting 'task.via_times' holds {t!r}: each time must lie in (0, duration) "
                "on a multiple of plant.dt"
            )
    if not task["boolean_levels"] or any(
        not isinstance(v, float) or v <= 0 for v in task["boolean_levels"]
    ):
        raise SettingsError(
            f"setting 'task.boolean_levels' must be positive radii, got {task['boolean_levels']!r}"
        )


def _check_experiment(s: Mapping) -> None:
    """Distinct known algorithms, at least one seed and one rollout."""
    algos = s["experiment"]["algorithms"]
    if not algos or any(a not in ALGORITHMS for a in algos) or len(set(algos)) != len(algos):
        raise SettingsError(
            "setting 'experiment.algorithms' must be distinct names from "
            f"{', '.join(ALGORITHMS)}, got {algos!r}"
        )
    for name in ("experiment.seeds", "experiment.rollouts"):
        if get(s, name) < 1:
            raise SettingsError(f"setting '{name}' must be >= 1, got {get(s, name)!r}")


def read_yaml_mapping(path: str | Path, what: str) -> dict:
    """Return the mapping in the YAML file ``path`` (empty file: ``{}``).

    :class:`SettingsError` names ``what``.
    """
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except OSError as exc:
        raise SettingsError(f"cannot read {what} '{path}': {exc.strerror or exc}") from None
    except yaml.YAMLError as exc:
        raise SettingsError(
            f"{what} '{path}' is not valid YAML: {' '.join(str(exc).split())}"
        ) from None
    data = {} if data is None else data
    if not isinstance(data, Mapping):
        raise SettingsError(f"{what} '{path}' must hold a mapping of settings")
    return dict(data)


def load_settings(
    task: str = "via-points",
    config: str | Path | Mapping | None = None,
    overrides: Mapping | None = None,
) -> dict[str, Any]:
    """Build validated settings: defaults, then the task preset, the config file, the overrides.

    Parameters
    ----------
    task : str
        One of :data:`TASKS`.
    config : path or mapping, optional
        A YAML file (or an already parsed mapping) with the nested keys it changes.
    overrides : mapping, optional
        Nested keys from the command line; applied last.
    """
    if task not in TASKS:
        raise SettingsError(f"unknown task {task!r}; choose one of {', '.join(TASKS)}")
    s = copy.deepcopy(DEFAULTS)
    _deep_update(s, TASK_PRESETS[task])
    if config is not None:
        if isinstance(config, Mapping):
            data = config
        else:
            data = read_yaml_mapping(config, "config file")
        data = dict(data)
        if "task" in data and isinstance(data["task"], Mapping) and "name" in data["task"]:
            raise SettingsError("the task is chosen with --task, not with 'task.name'")
        _deep_update(s, data)
    if overrides:
        _deep_update(s, overrides)
    s["task"]["name"] = task
    validate(s)
    return s


def n_dof(settings: Mapping) -> int:
    """:math:`D`, the number of Cartesian degrees of freedom: the length of ``demo.start``.

    It is the one source of :math:`D`; every other setting of :math:`D` numbers is checked
    against it (:func:`validate`).
    """
    return len(settings["demo"]["start"])


def field_active(field: Mapping) -> bool:
    """Tell whether ``plant.field`` exerts a force (a ridge or a push, on a non-empty stretch)."""
    return (field["divergence"] > 0 or any(p != 0 for p in field["push"])) and field["stretch"][
        1
    ] > field["stretch"][0]


def _dim_error(name: str, what: str, D: int, value: Any) -> SettingsError:
    return SettingsError(
        f"setting '{name}' must hold {what} (D = {D} is the length of demo.start), got {value!r}"
    )


def _check_dimensions(s: Mapping) -> None:
    """Every setting of D numbers against D = len(demo.start).

    The plant's and the demonstration's always, the force field's when it acts, a task's when the
    task uses it.
    """
    D = n_dof(s)
    if D < 1:
        raise SettingsError(
            f"setting 'demo.start' must hold at least one number, got {s['demo']['start']!r}"
        )
    for name in ("plant.x0", "plant.v0", "demo.goal", "demo.jitter"):
        if len(get(s, name)) != D:
            raise _dim_error(name, f"{D} numbers", D, get(s, name))
    field, task = s["plant"]["field"], s["task"]
    if len(field["push"]) not in (2, 1 + D):
        raise _dim_error(
            "plant.field.push",
            f"[along, across] or [along, across as {D} numbers]",
            D,
            field["push"],
        )
    if len(field["stretch"]) != 2:
        raise SettingsError(
            f"setting 'plant.field.stretch' must hold 2 numbers, got {field['stretch']!r}"
        )
    if field["start"] == field["end"]:
        raise SettingsError(
            "settings 'plant.field.start' and 'plant.field.end' must differ (they give the axis)"
        )
    if field["stretch"][0] > field["stretch"][1]:
        raise SettingsError(
            "setting 'plant.field.stretch' must be [on, off] with on <= off, got "
            f"{field['stretch']!r}"
        )
    if field_active(field):
        for name in ("plant.field.start", "plant.field.end"):
            if len(get(s, name)) != D:
                raise _dim_error(name, f"{D} numbers while the field acts", D, get(s, name))
        d = [b - a for a, b in zip(field["start"], field["end"])]
        problem = push_problem(field["push"], [c / math.hypot(*d) for c in d])
        if problem:
            raise SettingsError(f"setting 'plant.field.push': {problem}")
    _check_task_dimensions(task, D)


def _check_task_dimensions(task: Mapping, D: int) -> None:
    """Return the task's points and set points.

    Well formed always, of D numbers where the task uses them.
    """
    name = task.get("name")
    pts, gains, c = task["via_points"], task["via_gains"], task["corridor"]
    d = D if name in ("via-points", "via-points-boolean", None) else len(pts[0]) if pts else 0
    if len(pts) == 0 or any(len(p) != d for p in pts):
        raise _dim_error("task.via_points", f"a list of points of {d} numbers", D, pts)
    d = D if name in ("via-gains", None) else len(gains[0]) if gains else 0
    if any(len(g) != d or any(len(row) != d for row in g) for g in gains):
        raise _dim_error("task.via_gains", f"{d} x {d} matrices", D, gains)
    d = D if name in ("coupling", None) else len(c[0]) if c else 0
    if len(c) != 2 or any(len(p) != d for p in c) or c[0] == c[1]:
        raise _dim_error("task.corridor", f"two different points of {d} numbers", D, c)


def push_problem(push, axis) -> str:
    """Why ``push`` is no push for a field along the unit ``axis``: '' if it is one.

    ``[along, p_1..p_D]`` with the push across as a D-vector perpendicular to the axis, or
    ``[along, across]`` with one number across (the plane; elsewhere it must be 0).
    """
    D = len(axis)
    if len(push) == 2 and (D == 2 or push[1] == 0):
        return ""
    if len(push) != 1 + D:
        return (
            f"the push must be [along, across...] with the push across as a vector of D = {D} "
            "numbers "
            f"(or [along, across] in the plane), got {list(push)}"
        )
    across = push[1:]
    dot = sum(p * a for p, a in zip(across, axis))
    if abs(dot) > 1e-9 * (1.0 + max(abs(p) for p in across)):
        return f"the push across {list(across)} is not perpendicular to the axis {list(axis)}"
    return ""


def n_steps(settings: Mapping) -> int:
    """N, the number of control steps of one rollout."""
    return int(round(settings["plant"]["duration"] / settings["plant"]["dt"]))
