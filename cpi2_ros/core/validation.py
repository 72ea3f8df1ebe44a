"""The one validator for everything that crosses a node boundary.

Every function raises :class:`ValidationError` with a short reason; its ``category`` names the
kind of fault for the diagnostics counters.  Nothing here imports ROS.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping

import numpy as np

from .dynamics import field_force_xy
from .spd import eigenvalue_range

STRUCTURE_KEYS = {
    "cdmp": ("n_steps", "dt", "n_basis", "width", "kappa_v", "min_eigenvalue"),
    "dmp": (
        "n_steps",
        "dt",
        "n_basis",
        "width",
        "kappa_v",
        "min_eigenvalue",
        "alpha_z",
        "beta_z",
        "nu_end",
        "start",
        "goal",
        "feedforward",
    ),
}
# the parameter fields of each kind, with their per-basis shapes in the plane (param_shapes: any D)
PARAM_SHAPES = {"cdmp": {"mu": (2,), "K": (2, 2)}, "dmp": {"w": (2,), "k": (2,)}}


class ValidationError(ValueError):
    """A rejected input; ``category`` is one of the diagnostics counters."""

    def __init__(self, category: str, reason: str):
        super().__init__(reason)
        self.category = category


@dataclass(frozen=True)
class Bounds:
    """Limits on what may reach the plant.

    Attributes
    ----------
    max_stiffness : float
        Largest accepted stiffness eigenvalue / gain [N/m].
    max_position, max_velocity, max_acceleration : float
        Largest accepted absolute state / command component.
    max_steps : int
        Longest accepted rollout.
    """

    max_stiffness: float = 5000.0
    max_position: float = 100.0
    max_velocity: float = 1000.0
    max_acceleration: float = 1.0e5
    max_steps: int = 1_000_000


def _finite(category: str, name: str, a: np.ndarray) -> None:
    if not np.all(np.isfinite(a)):
        raise ValidationError(category, f"{name} holds NaN or Inf")


def param_shapes(kind: str, n_dof: int) -> dict[str, tuple[int, ...]]:
    """The per-basis shapes of a policy's parameter fields in :math:`D` dimensions
    (:data:`PARAM_SHAPES` is the plane's).
    """
    if kind == "cdmp":
        return {"mu": (n_dof,), "K": (n_dof, n_dof)}
    return {"w": (n_dof,), "k": (n_dof,)}


MAX_DOF = 64  # a sanity bound on D in a policy message (the graph carries far fewer)


def _policy_dof(kind: str, fields: Mapping[str, np.ndarray], n_dof: int | None) -> int:
    """:math:`D` of a policy message: a C-DMP's from its attractors' shape, a DMP's from its start."""
    if kind == "cdmp":
        mu = np.asarray(fields["mu"])
        D = mu.shape[-1] if mu.ndim == 2 else -1
    else:
        D = np.asarray(fields["start"]).size
    if not 1 <= D <= MAX_DOF:
        what = "attractors 'mu' of shape (P, D)" if kind == "cdmp" else "a 'start' of D numbers"
        raise ValidationError("policy_layout", f"policy needs {what} with 1 <= D <= {MAX_DOF}")
    if n_dof is not None and D != n_dof:
        raise ValidationError("policy_layout", f"policy is {D}-dimensional, expected D = {n_dof}")
    return D


def _structure(kind: str, fields: Mapping[str, np.ndarray], D: int, bounds: Bounds) -> dict:
    """The checked structure numbers of a policy message."""
    st: dict = {}
    for key in STRUCTURE_KEYS[kind]:
        v = np.asarray(fields[key], float).ravel()
        want = D if key in ("start", "goal") else 1
        if v.size != want:
            raise ValidationError(
                "policy_layout", f"policy field '{key}' must hold {want} number(s), got {v.size}"
            )
        st[key] = v.tolist() if key in ("start", "goal") else float(v[0])
    for key in ("n_steps", "n_basis"):
        if st[key] != int(st[key]) or st[key] < 2:
            raise ValidationError(
                "policy_structure", f"policy '{key}' must be an integer >= 2, got {st[key]}"
            )
        st[key] = int(st[key])
    if st["n_steps"] > bounds.max_steps or st["n_basis"] > 10_000:
        raise ValidationError(
            "policy_structure",
            f"policy size out of range (n_steps {st['n_steps']}, n_basis {st['n_basis']})",
        )
    for key in ("dt", "width", "min_eigenvalue") + (
        ("alpha_z", "beta_z") if kind == "dmp" else ()
    ):
        if not st[key] > 0:
            raise ValidationError("policy_structure", f"policy '{key}' must be > 0, got {st[key]}")
    if not st["kappa_v"] >= 0:
        raise ValidationError(
            "policy_damping", f"damping kappa_v must be >= 0, got {st['kappa_v']}"
        )
    if kind == "dmp" and not 0 < st["nu_end"] < 1:
        raise ValidationError(
            "policy_structure", f"policy 'nu_end' must lie in (0, 1), got {st['nu_end']}"
        )
    if kind == "dmp" and st["feedforward"] not in (0.0, 1.0):
        raise ValidationError(
            "policy_structure", f"policy 'feedforward' must be 0 or 1, got {st['feedforward']}"
        )
    return st


def _check_stiffness(kind: str, params: Mapping[str, np.ndarray], P: int, bounds: Bounds) -> None:
    """Every :math:`K_j` symmetric positive semi-definite (a DMP's gains >= 0) and within the bound."""
    if kind == "cdmp":
        K = params["K"]
        asym = (
            np.abs(K - np.swapaxes(K, -1, -2)).max(axis=(1, 2)) if K.shape[-1] > 1 else np.zeros(P)
        )
        if np.any(asym > 1e-9 * np.maximum(1.0, np.abs(K).max(axis=(1, 2)))):
            j = int(np.argmax(asym))
            raise ValidationError("policy_stiffness", f"K_{j} is not symmetric ({K[j].tolist()})")
        lam_min, lam_max = eigenvalue_range(
            0.5 * (K + np.swapaxes(K, -1, -2)) if K.shape[-1] > 2 else K
        )
        gains = np.concatenate([lam_min, lam_max])
    else:
        lam_min = lam_max = params["k"].ravel()
        gains = lam_min
    if np.any(lam_min < -1e-9):
        j = int(np.argmin(lam_min)) % P
        raise ValidationError(
            "policy_stiffness",
            f"stiffness of basis {j} is not positive semi-definite "
            f"(smallest eigenvalue {float(np.min(lam_min)):.4g})",
        )
    if np.any(gains > bounds.max_stiffness):
        raise ValidationError(
            "policy_stiffness",
            f"stiffness {float(np.max(lam_max)):.4g} N/m exceeds the bound "
            f"{bounds.max_stiffness:.4g} N/m",
        )


def validate_policy(
    kind: str, fields: Mapping[str, np.ndarray], bounds: Bounds = Bounds(), n_dof: int | None = 2
) -> dict:
    """Check a decoded policy message; return ``{"rollout_id", "structure", "params", "n_dof"}``.

    Checks the layout (names and shapes, for any :math:`D`: the C-DMP's ``mu`` (P, D) and ``K``
    (P, D, D), the DMP's ``start``, ``goal`` (D), ``w`` and ``k`` (P, D)), finiteness, a positive
    damping and sane structure, and that every :math:`K_j` is symmetric positive semi-definite and
    within ``max_stiffness``.  ``n_dof`` is the :math:`D` the message must have (by default the
    plane's, what the graph's nodes carry); ``None`` accepts any :math:`D` and reports it.
    """
    if kind not in STRUCTURE_KEYS:
        raise ValidationError("policy_layout", f"unknown policy kind {kind!r}")
    expected = {"rollout_id", *STRUCTURE_KEYS[kind], *PARAM_SHAPES[kind]}
    missing, extra = expected - set(fields), set(fields) - expected
    if missing or extra:
        raise ValidationError(
            "policy_layout",
            f"policy fields: missing {sorted(missing)}, unexpected {sorted(extra)}",
        )
    values = [np.asarray(v, float) for v in fields.values()]
    if not np.isfinite(
        np.concatenate([v.ravel() for v in values])
    ).all():  # one pass; then say where
        for name, value in zip(fields, values):
            _finite("policy_nonfinite", f"policy field '{name}'", value)
    rid = np.asarray(fields["rollout_id"], float).ravel()
    if rid.size != 1 or rid[0] < 0 or rid[0] != np.floor(rid[0]) or rid[0] > 2**53:
        raise ValidationError(
            "policy_layout", f"rollout_id must be one non-negative integer, got {rid.tolist()}"
        )
    D = _policy_dof(kind, fields, n_dof)
    st = _structure(kind, fields, D, bounds)
    P = st["n_basis"]
    params = {}
    for name, tail in param_shapes(kind, D).items():
        a = np.asarray(fields[name], float)
        if a.shape != (P,) + tail:
            raise ValidationError(
                "policy_layout",
                f"policy field '{name}' has shape {a.shape}, expected {(P,) + tail}",
            )
        params[name] = a
    _check_stiffness(kind, params, P, bounds)
    return {"rollout_id": int(rid[0]), "structure": st, "params": params, "n_dof": D}


def validate_state(x0: float, x1: float, v0: float, v1: float, bounds: Bounds = Bounds()) -> None:
    """A plant state (by components): finite and within the position / velocity bounds."""
    p, v = bounds.max_position, bounds.max_velocity
    # One chained comparison on the per-step path: NaN fails it, and so does inf below a finite bound.
    if (
        -p <= x0 <= p
        and -p <= x1 <= p
        and -v <= v0 <= v
        and -v <= v1 <= v
        and p < math.inf
        and v < math.inf
    ):
        return
    if not (math.isfinite(x0) and math.isfinite(x1) and math.isfinite(v0) and math.isfinite(v1)):
        raise ValidationError(
            "state_nonfinite", f"state holds NaN or Inf (x {[x0, x1]}, v {[v0, v1]})"
        )
    if max(abs(x0), abs(x1)) > bounds.max_position or max(abs(v0), abs(v1)) > bounds.max_velocity:
        raise ValidationError("state_range", f"state out of range (x {[x0, x1]}, v {[v0, v1]})")


def validate_command(a0: float, a1: float, bounds: Bounds = Bounds()) -> None:
    """A commanded acceleration (by components): finite and within ``max_acceleration``."""
    m = bounds.max_acceleration
    if -m <= a0 <= m and -m <= a1 <= m and m < math.inf:
        return
    if not (math.isfinite(a0) and math.isfinite(a1)):
        raise ValidationError("command_nonfinite", f"command {[a0, a1]} holds NaN or Inf")
    if max(abs(a0), abs(a1)) > bounds.max_acceleration:
        raise ValidationError(
            "command_range", f"command {[a0, a1]} exceeds {bounds.max_acceleration:.4g}"
        )


# ---------------------------------------------------------------- the nodes' per-step paths
# Each is the sequence of calls it names, written out: a node pays one Python call per step
# instead of three.  An input outside the bounds still goes through the validators above, and
# the arithmetic is that of impedance_command_xy / point_mass_step_xy term for term; a test
# checks both (the same outcome, message and floats, bit for bit).  In the running lockstep
# loop, with cold caches at every hand-over, the extra frames cost more than in-process.


def checked_impedance_command(
    row, kappa: float, x0: float, x1: float, v0: float, v1: float, bounds: Bounds = Bounds()
) -> tuple[float, float]:
    """``validate_state``, :func:`~cpi2_ros.core.dynamics.impedance_command_xy` of ``row``
    (:math:`K_t` row-major, :math:`x_{t,d}`, :math:`\\dot x_{t,d}`) and ``validate_command``:
    the controller's step.  Returns the commanded acceleration; raises :class:`ValidationError`.
    """
    p, v, m = bounds.max_position, bounds.max_velocity, bounds.max_acceleration
    if not (
        -p <= x0 <= p
        and -p <= x1 <= p
        and -v <= v0 <= v
        and -v <= v1 <= v
        and p < math.inf
        and v < math.inf
    ):
        validate_state(x0, x1, v0, v1, bounds)
    K00, K01, K10, K11, xr0, xr1, vr0, vr1 = row
    e0 = xr0 - x0  # impedance_command_xy's expressions, written out (see the section comment)
    e1 = xr1 - x1
    a0 = (K00 * e0 + K01 * e1) + kappa * (vr0 - v0)
    a1 = (K10 * e0 + K11 * e1) + kappa * (vr1 - v1)
    if not (-m <= a0 <= m and -m <= a1 <= m and m < math.inf):
        validate_command(a0, a1, bounds)
    return a0, a1


def checked_point_mass_step(
    mdt,
    x0: float,
    x1: float,
    v0: float,
    v1: float,
    a0: float,
    a1: float,
    bounds: Bounds = Bounds(),
) -> tuple[float, float, float, float]:
    """``validate_command``, :func:`~cpi2_ros.core.dynamics.point_mass_step_xy` with
    ``mdt = (mass, damping, dt)`` and ``validate_state`` of the result: the simulator's step.

    ``mdt = (mass, damping, dt, field)`` adds the force of a force field, ``field`` being
    :attr:`~cpi2_ros.core.dynamics.ForceField.params` (:func:`~cpi2_ros.core.dynamics.field_force_xy`
    at the current position).  Returns the next ``x0, x1, v0, v1``; raises :class:`ValidationError`
    (category ``command_*`` for the command, ``state_*`` for the state it leads to).
    """
    p, v, m = bounds.max_position, bounds.max_velocity, bounds.max_acceleration
    if not (-m <= a0 <= m and -m <= a1 <= m and m < math.inf):
        validate_command(a0, a1, bounds)
    if len(mdt) == 3:
        mass, d, dt = mdt
        f0 = f1 = 0.0
    else:
        mass, d, dt, field = mdt
        f0, f1 = field_force_xy(field, x0, x1)
    u0 = (
        mass * a0 + d * v0
    )  # point_mass_step_xy's expressions, written out (see the section comment)
    u1 = mass * a1 + d * v1
    w0 = v0 + dt * ((u0 - d * v0 + f0) / mass)
    w1 = v1 + dt * ((u1 - d * v1 + f1) / mass)
    y0, y1 = x0 + dt * w0, x1 + dt * w1
    if not (
        -p <= y0 <= p
        and -p <= y1 <= p
        and -v <= w0 <= v
        and -v <= w1 <= v
        and p < math.inf
        and v < math.inf
    ):
        validate_state(y0, y1, w0, w1, bounds)
    return y0, y1, w0, w1
