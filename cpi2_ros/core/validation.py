"""The one validator for everything that crosses a node boundary.

Every function raises :class:`ValidationError` with a short reason; its ``category`` names the
kind of fault for the diagnostics counters.  Nothing here imports ROS.
"""

from __future__ import annotations

import ast
import functools
import math
from dataclasses import dataclass
from typing import Callable, Mapping

import numpy as np

from . import laws as laws_module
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
    """Return the per-basis shapes of a policy's fields in :math:`D` dimensions.

    :data:`PARAM_SHAPES` is the plane's.
    """
    if kind == "cdmp":
        return {"mu": (n_dof,), "K": (n_dof, n_dof)}
    return {"w": (n_dof,), "k": (n_dof,)}


MAX_DOF = 64  # a sanity bound on D in a policy message (the graph carries far fewer)


def _policy_dof(kind: str, fields: Mapping[str, np.ndarray], n_dof: int | None) -> int:
    """Return :math:`D` of a policy: a C-DMP's from its attractors, a DMP's from its start."""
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
    """Return the checked structure numbers of a policy message."""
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


def _check_stiffness(kind: str, params: Mapping[str, np.ndarray], P: int, bounds: Bounds) -> float:
    """Check every :math:`K_j`: symmetric positive semi-definite, within the bound.

    A DMP's gains must be >= 0.

    Returns the largest eigenvalue (gain).
    """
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
    return float(np.max(lam_max))


def validate_policy(
    kind: str, fields: Mapping[str, np.ndarray], bounds: Bounds = Bounds(), n_dof: int | None = 2
) -> dict:
    """Check a decoded policy message; return its rollout id, structure, params, D and stiffness.

    The result is ``{"rollout_id", "structure", "params", "n_dof", "stiffness"}``, ``stiffness``
    being the largest stiffness eigenvalue or gain [N/m].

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
    stiffness = _check_stiffness(kind, params, P, bounds)
    return {
        "rollout_id": int(rid[0]),
        "structure": st,
        "params": params,
        "n_dof": D,
        "stiffness": stiffness,
    }


def validate_state(x, v, bounds: Bounds = Bounds()) -> None:
    r"""Check a plant state :math:`x, \dot x`: finite and within the position / velocity bounds.

    ``x`` and ``v`` are sequences of :math:`D` numbers.
    """
    p, w = bounds.max_position, bounds.max_velocity
    # The per-step path: chained comparisons, which NaN fails, and inf below a finite bound.
    if p < math.inf and w < math.inf:
        for c in x:
            if not -p <= c <= p:
                break
        else:
            for c in v:
                if not -w <= c <= w:
                    break
            else:
                return
    xs, vs = [float(c) for c in x], [float(c) for c in v]
    if not all(math.isfinite(c) for c in xs + vs):
        raise ValidationError("state_nonfinite", f"state holds NaN or Inf (x {xs}, v {vs})")
    if max(map(abs, xs)) > p or max(map(abs, vs)) > w:
        raise ValidationError("state_range", f"state out of range (x {xs}, v {vs})")


def validate_command(a, bounds: Bounds = Bounds()) -> None:
    r"""Check a commanded acceleration :math:`\ddot x_{t,d}`: finite, within ``max_acceleration``.

    ``a`` is a sequence of :math:`D` numbers.
    """
    m = bounds.max_acceleration
    if m < math.inf:
        for c in a:
            if not -m <= c <= m:
                break
        else:
            return
    got = [float(c) for c in a]
    if not all(math.isfinite(c) for c in got):
        raise ValidationError("command_nonfinite", f"command {got} holds NaN or Inf")
    if max(map(abs, got)) > m:
        raise ValidationError("command_range", f"command {got} exceeds {m:.4g}")


# ------------------------------------------------------------------ the nodes' per-step paths
# A worker's step is a law of core.laws between two validators.  For the lockstep loop (one
# Python call per step and node) they are fused into one function per D, generated from the
# law's own source (its statements and result expressions, not a copy): the validators' fast
# path becomes one chained comparison inline, and any value outside it still goes through
# validate_state / validate_command, which raise.


def _chain(names: list[str], bound: str) -> str:
    return " and ".join([f"-{bound} <= {n} <= {bound}" for n in names] + [f"{bound} < _inf"])


def _law_parts(source: str) -> tuple[ast.FunctionDef, list[ast.stmt], list[ast.expr]]:
    fn = ast.parse(source).body[0]
    assert isinstance(fn, ast.FunctionDef) and isinstance(fn.body[-1], ast.Return)
    return fn, fn.body[:-1], fn.body[-1].value.elts


def _fused(name: str, law: str, args: list[str], head: list[str], out: list[str], tail: list[str]):
    """Write ``name``: ``head``, the law's statements, ``out = <its results>``, ``tail``."""
    _, body, results = _law_parts(law)
    lines = [f"def {name}({', '.join(args)}):", *(f"    {s}" for s in head)]
    lines += [f"    {ast.unparse(s)}" for s in body]
    lines += [f"    {o} = {ast.unparse(e)}" for o, e in zip(out, results)]
    lines += [f"    {s}" for s in tail]
    return "\n".join(lines) + "\n"


def checked_step_source(D: int) -> str:
    r"""Return the source of the fused per-step functions for :math:`D` (see :func:`checked_laws`).

    ``checked_command(K.., xr.., vr.., kappa, x.., v.., bounds)``: ``validate_state``, eq. (1)
    (:func:`~cpi2_ros.core.laws.command_source`), ``validate_command``; returns the command.
    ``checked_step(m, d, dt, x.., v.., a.., bounds, field)``: ``validate_command``, the force field
    (``field`` its params, or None) and the Euler step (:func:`~cpi2_ros.core.laws.step_source`),
    ``validate_state`` of the result; returns :math:`x', \dot x'`.
    """
    X, V, A = (laws_module._names(p, D) for p in ("x", "v", "a"))
    fn = _law_parts(laws_module.command_source(D))[0]
    command = _fused(
        "checked_command",
        laws_module.command_source(D),
        [a.arg for a in fn.args.args] + ["bounds"],
        [
            "_p, _w, _m = bounds.max_position, bounds.max_velocity, bounds.max_acceleration",
            f"if not ({_chain(X, '_p')} and {_chain(V, '_w')}):",
            f"    _state(({', '.join(X)},), ({', '.join(V)},), bounds)",
        ],
        A,
        [f"if not ({_chain(A, '_m')}):", f"    _command(({', '.join(A)},), bounds)"]
        + [f"return {', '.join(A)},"],
    )
    Y, W = [f"_x{i}" for i in range(D)], [f"_v{i}" for i in range(D)]
    F = [f"f{i}" for i in range(D)]
    step = _fused(
        "checked_step",
        laws_module.step_source(D),
        ["m", "d", "dt", *X, *V, *A, "bounds", "field"],
        [
            "_p, _w, _m = bounds.max_position, bounds.max_velocity, bounds.max_acceleration",
            f"if not ({_chain(A, '_m')}):",
            f"    _command(({', '.join(A)},), bounds)",
            "if field is None:",
            f"    {' = '.join(F)} = 0.0",
            "else:",
            f"    {', '.join(F)}, = _force(field, {', '.join(X)})",
        ],
        Y + W,
        [
            f"if not ({_chain(Y, '_p')} and {_chain(W, '_w')}):",
            f"    _state(({', '.join(Y)},), ({', '.join(W)},), bounds)",
            f"return {', '.join(Y + W)},",
        ],
    )
    return command + "\n" + step


@functools.lru_cache(maxsize=None)
def checked_laws(D: int) -> tuple[Callable, Callable]:
    """Return ``(checked_command, checked_step)`` for :math:`D`, built once per process.

    See :func:`checked_step_source`; they raise :class:`ValidationError` as the validators do.
    """
    namespace = {
        "_inf": math.inf,
        "_state": validate_state,
        "_command": validate_command,
        "_force": laws_module.laws(D).force,
    }
    code = compile(checked_step_source(D), f"<cpi2_ros.core.validation D={D}>", "exec")
    exec(code, namespace)  # noqa: S102 - our own template
    return namespace["checked_command"], namespace["checked_step"]
