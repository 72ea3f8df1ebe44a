r"""Small fused loops of the learners' updates and the tasks' costs, compiled when numba is there.

A learning loop's batches are small (a PI² update of 10 seeds works on (10, 10, 250) arrays, a
PoWER one on a handful of rollouts): each numpy call costs about as much in overhead as in
arithmetic, so a chain of them is run as one compiled loop.  Every loop here does exactly the
operations, in exactly the order, of the numpy code it replaces (the ``*_numpy`` functions, which
run when numba is missing): elementwise arithmetic, sums in the order numpy adds them (an
accumulation runs strictly in sequence; a reduction over a non-contiguous axis adds the slices
one after the other), and minima and maxima, which are exact.  Transcendental functions
(``exp``, ``hypot``) and contractions (``matmul``, ``einsum``) stay numpy's: their results depend
on the build.
"""

from __future__ import annotations

import functools
import math
from types import SimpleNamespace

import numpy as np

from .kernels import numba


def cost_to_go_numpy(reused: np.ndarray, costs: np.ndarray, out: np.ndarray) -> None:
    r"""``out`` (S, r + n, N): the reused rollouts' :math:`S(\tau_i)`, then those of ``costs``.

    :math:`S(\tau_i) = \sum_{j \ge i} r_{t_j}` accumulated from the last step.
    """
    r = reused.shape[1]
    out[:, :r] = reused
    np.add.accumulate(costs[..., ::-1], axis=-1, out=out[:, r:, ::-1])


def exponents_numpy(S: np.ndarray, h_lambda: float, out: np.ndarray) -> np.ndarray:
    r""":math:`-h_\lambda (S_i^k - \min_k S_i) / (\max_k S_i - \min_k S_i)` into ``out``.

    0 (times :math:`-h_\lambda`) where every rollout has the same :math:`S_i`.  Returns the
    array written (``out``, or a fresh one where some span is zero).
    """
    lo = np.minimum.reduce(S, axis=1, keepdims=True)
    span = np.maximum.reduce(S, axis=1, keepdims=True) - lo
    x = np.subtract(S, lo, out=out)
    if (span > 0).all():
        np.divide(x, span, out=x)
    else:
        x = np.divide(x, span, out=np.zeros_like(S), where=span > 0)
    return np.multiply(x, -h_lambda, out=x)


def cost_to_go_loop(reused, costs, out):  # pragma: no cover - compiled
    S, r, N = reused.shape
    for s in range(S):
        for k in range(r):
            for i in range(N):
                out[s, k, i] = reused[s, k, i]
        for k in range(costs.shape[1]):
            acc = costs[s, k, N - 1]
            out[s, r + k, N - 1] = acc
            for i in range(N - 2, -1, -1):
                acc = acc + costs[s, k, i]
                out[s, r + k, i] = acc


def exponents_loop(S, h_lambda, out):  # pragma: no cover - compiled
    """:func:`exponents_numpy` into ``out``; 0 times ``-h_lambda`` where a span is not > 0."""
    n_s, K, N = S.shape
    lo, span = np.empty(N), np.empty(N)
    for s in range(n_s):
        lo[:] = S[s, 0]
        span[:] = S[s, 0]
        for k in range(1, K):
            row = S[s, k]
            for i in range(N):
                lo[i] = min(lo[i], row[i])
                span[i] = max(span[i], row[i])
        for i in range(N):
            span[i] = span[i] - lo[i]
        for k in range(K):
            row, o = S[s, k], out[s, k]
            for i in range(N):
                x = (row[i] - lo[i]) / span[i] if span[i] > 0 else 0.0
                o[i] = x * -h_lambda
    return out


@functools.lru_cache(maxsize=None)
def _compiled() -> SimpleNamespace | None:
    """Return the loops compiled for C-contiguous float64 arrays (or from numba's cache), or None.

    Compiled all at once, when first asked (a learner asks when it is built): other arguments are
    refused by the callers instead of compiling while a learner waits.
    """
    if numba is None:
        return None
    jit = functools.partial(numba.njit, cache=True, nogil=True)
    f8, f8_2, f8_3 = "float64", "float64[:, ::1]", "float64[:, :, ::1]"
    return SimpleNamespace(
        cost_to_go=jit(f"void({f8_3}, {f8_3}, {f8_3})")(cost_to_go_loop),
        exponents=jit(f"{f8_3}({f8_3}, {f8}, {f8_3})")(exponents_loop),
        via_costs=jit(f"void({f8_3}, {f8_3}, int64[::1], {f8_2}, {f8}, {f8}, {f8_2}, {f8_2})")(
            via_costs_loop
        ),
        power_update=jit(
            f"Tuple(({f8_3}, {f8_2}))({f8_3}, {f8_2}, {f8_3}, {f8_2}, {f8_2}, int64)"
        )(power_update_loop),
        any_below_plane=jit(f"boolean({f8_2}, int64, {f8})")(any_below_plane_loop),
        normalize=jit(f"void({f8_3})")(normalize_loop),
        explore=jit(f"void({f8_2}, {f8_3}, float64[::1])")(explore_loop),
        pi2_finish=jit(
            f"Tuple(({f8_2}, {f8_3}, {f8_3}, {f8_3}))({f8_3}, {f8_3}, {f8_2}, {f8_3}, "
            f"{f8_3}, {f8_3}, {f8_3}, int64[::1], int64)"
        )(pi2_finish_loop),
    )


def prepare() -> None:
    """Compile the loops now (or load them from numba's cache), not at a learner's first update."""
    _compiled()


def _contiguous(*arrays: np.ndarray) -> bool:
    for a in arrays:  # a loop, not all(...): this runs a few times per update
        if not a.flags.c_contiguous or a.dtype != np.float64:
            return False
    return True


def cost_to_go(reused: np.ndarray, costs: np.ndarray, out: np.ndarray) -> None:
    """:func:`cost_to_go_numpy`, compiled for C-contiguous float64 arrays."""
    c = _compiled()
    if c is not None and _contiguous(reused, costs, out):
        c.cost_to_go(reused, costs, out)
    else:
        cost_to_go_numpy(reused, costs, out)


def exponents(S: np.ndarray, h_lambda: float, out: np.ndarray) -> np.ndarray:
    """:func:`exponents_numpy`, compiled for C-contiguous float64 arrays."""
    c = _compiled()
    if c is not None and _contiguous(S, out):
        return c.exponents(S, float(h_lambda), out)
    return exponents_numpy(S, h_lambda, out)


def explore_loop(mean, eps, std):  # pragma: no cover - compiled
    """``eps`` (S, n, D) in place: ``mean[s] + eps * std``, the products rounded first."""
    n_s, n, D = eps.shape
    for s in range(n_s):
        for k in range(n):
            for d in range(D):
                eps[s, k, d] = mean[s, d] + eps[s, k, d] * std[d]


def explore(mean: np.ndarray, eps: np.ndarray, std: np.ndarray) -> np.ndarray:
    """Return ``eps`` (S, n, D) made ``mean[:, None] + eps * std`` in place (one compiled pass)."""
    c = _compiled()
    fits = std.shape == eps.shape[2:] and mean.shape == eps.shape[:1] + eps.shape[2:]
    if c is not None and fits and _contiguous(mean, eps, std):
        c.explore(mean, eps, std)
        return eps
    eps *= std
    return np.add(mean[:, None, :], eps, out=eps)


def normalize_loop(e):  # pragma: no cover - compiled
    r""":math:`P(\tau_i^k) = e_i^k / \sum_l e_i^l` in place, the sum over the rollouts in order.

    ``np.divide(e, np.add.reduce(e, axis=1, keepdims=True), out=e)``: numpy adds the rollouts'
    slices one after the other, from 0.
    """
    n_s, K, N = e.shape
    total = np.empty(N)
    for s in range(n_s):
        total[:] = 0.0
        for k in range(K):
            for i in range(N):
                total[i] = total[i] + e[s, k, i]
        for k in range(K):
            for i in range(N):
                e[s, k, i] = e[s, k, i] / total[i]


def pi2_finish_loop(
    reuse_theta, thetas, mean, pw, S, reuse_cost, costs, param_basis, sigma
):  # pragma: no cover - compiled
    r"""Finish a PI² update from ``pw`` (S, K, P), :math:`P(\tau_i^k)` weighted per basis function.

    Returns the new mean :math:`\theta + \sum_k \epsilon^k_d\,pw^k_{b(d)}` (the sum over the
    rollouts in order, from 0, as numpy's einsum adds them), and the ``sigma`` rollouts of lowest
    :math:`S(\tau_0)` (a stable sort, NaN last, as numpy's): their parameters, costs and
    cost-to-go.  The rollouts are the reused ones (``reuse_theta``, ``reuse_cost``) followed by
    the new ones (``thetas``, ``costs``).
    """
    n_s, r, dim = reuse_theta.shape
    n, N = thetas.shape[1], costs.shape[2]
    K = r + n
    keep = min(sigma, K)
    new_mean = np.empty((n_s, dim))
    out_theta, out_cost, out_to_go = (
        np.empty((n_s, keep, dim)),
        np.empty((n_s, keep, N)),
        np.empty((n_s, keep, N)),
    )
    order = np.empty(K, np.int64)
    for s in range(n_s):
        for c in range(dim):
            m, b = mean[s, c], param_basis[c]
            step = 0.0
            for k in range(K):
                th = reuse_theta[s, k, c] if k < r else thetas[s, k - r, c]
                step = step + (th - m) * pw[s, k, b]
            new_mean[s, c] = m + step
        for j in range(K):
            key = S[s, j, 0]
            i = j
            while i > 0:
                prev = S[s, order[i - 1], 0]
                if not (key < prev or (prev != prev and key == key)):
                    break
                order[i] = order[i - 1]
                i -= 1
            order[i] = j
        for k in range(keep):
            j = order[k]
            for c in range(dim):
                out_theta[s, k, c] = reuse_theta[s, j, c] if j < r else thetas[s, j - r, c]
            for i in range(N):
                out_cost[s, k, i] = reuse_cost[s, j, i] if j < r else costs[s, j - r, i]
                out_to_go[s, k, i] = S[s, j, i]
    return new_mean, out_theta, out_cost, out_to_go


def pi2_update(reuse_theta, thetas, mean, S, x, weights, reuse_cost, costs, index, sigma, h):
    r"""PI²'s update once :math:`S(\tau_i)` is in (``S``), in compiled passes, or None.

    The exponents into ``x``, their ``exp`` and the product with the basis ``weights`` (N, P)
    stay numpy's; between them :func:`normalize_loop`, and :func:`pi2_finish_loop` after them
    (``index``: each parameter's basis function).  Returns that loop's new mean and reused
    rollouts; None without numba or with arrays that are not C-contiguous float64.
    """
    c = _compiled()
    if c is None or not _contiguous(reuse_theta, thetas, mean, S, x, reuse_cost, costs):
        return None
    e = np.exp(c.exponents(S, float(h), x), out=x)
    c.normalize(e)
    pw = np.matmul(e, weights)
    return c.pi2_finish(reuse_theta, thetas, mean, pw, S, reuse_cost, costs, index, sigma)


def via_costs_loop(x, a, steps, points, weight, half_control, r, sq):  # pragma: no cover
    r"""Plane via-points: ``sq`` (B, V) the squared distances, ``r`` (B, N) the step costs.

    :math:`r_t = (\frac12 r)(a_0^2 + a_1^2)` plus :math:`w\,sq_v` at the via steps (distinct).
    """
    B, N = a.shape[0], a.shape[1]
    for b in range(B):
        for v in range(steps.shape[0]):
            d0 = x[b, steps[v], 0] - points[v, 0]
            d1 = x[b, steps[v], 1] - points[v, 1]
            sq[b, v] = d0 * d0 + d1 * d1
        if N:
            for i in range(N):
                a0, a1 = a[b, i, 0], a[b, i, 1]
                r[b, i] = half_control * (a0 * a0 + a1 * a1)
            for v in range(steps.shape[0]):
                r[b, steps[v]] = r[b, steps[v]] + weight * sq[b, v]


def via_costs(task, x: np.ndarray, a: np.ndarray | None):
    """(r, sq) of :func:`via_costs_loop` for a plane via-points ``task``, or None.

    None where it does not apply (no numba, not the plane, coinciding via steps, arrays that are
    not C-contiguous float64); ``a`` None gives ``sq`` alone (``r`` empty).
    """
    c = _compiled()
    if c is None or x.shape[-1] != 2 or not task._distinct_via:
        return None
    if not _contiguous(x) or (a is not None and not _contiguous(a)):
        return None
    B = x.shape[0]
    a = np.empty((B, 0, 2)) if a is None else a
    r, sq = np.empty(a.shape[:2]), np.empty((B, task.via_steps.size))
    c.via_costs(x, a, task.via_steps, task.points, task.weight, 0.5 * task.control_weight, r, sq)
    return r, sq


# the rollouts PoWER weighs at most for the compiled update: numpy adds fewer than 8 numbers in
# sequence, more pairwise; its einsum over the rollouts adds in sequence (checked up to 7 of them)
# for 2 parameters or more, and not for one (it then sums the contiguous rollouts in lanes)
POWER_BEST_MAX = 7


def power_update_loop(best_theta, best_q, thetas, q, mean, sigma):  # pragma: no cover
    r"""PoWER's update for each seed; ``mean`` in place, the new best rollouts returned.

    The best ``sigma`` of the carried and the new rollouts by return (a stable sort, as numpy's
    ``argsort(-q, kind="stable")``), then :math:`\theta \leftarrow \theta + \sum_k Q_k
    \epsilon_k / \sum_k Q_k` where the sum is positive, both sums in rollout order.
    """
    S, m, D = best_theta.shape
    n = thetas.shape[1]
    keep = min(sigma, m + n)
    out_theta, out_q = np.empty((S, keep, D)), np.empty((S, keep))
    order = np.empty(m + n, np.int64)
    key = np.empty(m + n)
    step = np.empty(D)
    for s in range(S):
        for j in range(m + n):
            key[j] = -(best_q[s, j] if j < m else q[s, j - m])
            i = j
            while i > 0 and key[order[i - 1]] > key[j]:
                order[i] = order[i - 1]
                i -= 1
            order[i] = j
        for k in range(keep):
            j = order[k]
            out_q[s, k] = best_q[s, j] if j < m else q[s, j - m]
            for c in range(D):
                out_theta[s, k, c] = best_theta[s, j, c] if j < m else thetas[s, j - m, c]
        total = out_q[s, 0]
        for k in range(1, keep):
            total = total + out_q[s, k]
        for c in range(D):
            step[c] = out_q[s, 0] * (out_theta[s, 0, c] - mean[s, c])
            for k in range(1, keep):
                step[c] = step[c] + out_q[s, k] * (out_theta[s, k, c] - mean[s, c])
        if total > 0:
            for c in range(D):
                mean[s, c] = mean[s, c] + step[c] / total
    return out_theta, out_q


def power_update(best_theta, best_q, thetas, q, mean, sigma):
    """:func:`power_update_loop` compiled, or None (no numba, too many rollouts, other arrays)."""
    c = _compiled()
    if c is None or not 0 < sigma <= POWER_BEST_MAX or best_theta.shape[1] + thetas.shape[1] < 1:
        return None
    if thetas.shape[-1] < 2:
        return None
    if not _contiguous(best_theta, best_q, thetas, q, mean):
        return None
    return c.power_update(best_theta, best_q, thetas, q, mean, sigma)


def any_below_plane_loop(theta, start, floor):  # pragma: no cover - compiled
    """Whether a plane stiffness of ``theta`` (M, dim) has its smallest eigenvalue below ``floor``.

    The stiffnesses :math:`(k_{11}, k_{12}, k_{22})` fill the columns from ``start`` on; the
    eigenvalue is :func:`~cpi2_ros.core.spd.min_eigenvalue_free`'s, the same operations.
    """
    for m in range(theta.shape[0]):
        for j in range(start, theta.shape[1], 3):
            a, b, c = theta[m, j], theta[m, j + 1], theta[m, j + 2]
            if 0.5 * (a + c) - math.hypot(0.5 * (a - c), b) < floor:
                return True
    return False


def any_below_plane(theta: np.ndarray, start: int, floor: float) -> bool | None:
    """:func:`any_below_plane_loop` of parameters (..., dim), or None without numba.

    ``hypot`` is the C library's in numba as in numpy.
    """
    c = _compiled()
    if c is None or not _contiguous(theta) or theta.size == 0:
        return None
    return c.any_below_plane(theta.reshape(-1, theta.shape[-1]), start, float(floor))
