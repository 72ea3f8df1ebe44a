"""The engine's numba kernels: the rollout loop around the per-step laws, and whole rollouts.

The loop (:func:`loop_source`) is generated per dimension :math:`D` like the laws it calls
(:mod:`~cpi2_ros.core.laws`), and compiled with numba-compiled versions of the very same laws
the ROS nodes run.  The whole-rollout kernels compute each rollout's schedules first, with the
basis sums :math:`\\sum_j h_{t,j} a_j` accumulated in the order of :func:`basis_sum` (the numpy
path's), so that they give the same bits as ``policy.schedules`` followed by the loop.
"""

from __future__ import annotations

import functools

import numpy as np

from .laws import field_layout, laws

try:  # numba is optional (the `fast` extra)
    import numba
except ImportError:  # pragma: no cover - depends on the environment
    numba = None


def basis_sum(h: np.ndarray, a: np.ndarray) -> np.ndarray:
    """:math:`\\sum_j h_{n,j}\\,a_{b,j,c}` for ``h`` (N, P) and ``a`` (B, P, C), shape (B, N, C).

    Accumulated in :math:`j` order from the first product, the order of every engine (and of
    ``np.einsum("np,bpc->bnc", ...)`` for C >= 2, which this replaces bit for bit).
    """
    out = h[None, :, 0, None] * a[:, None, 0, :]
    for j in range(1, h.shape[1]):
        out += h[None, :, j, None] * a[:, None, j, :]
    return out


def loop_source(D: int) -> str:
    """The rollout loop for :math:`D`: ``integrate(xr, vr, K, kappa, m, d, dt, x0, v0, x, v, a, field, has_field)``.

    One rollout of ``N = len(xr)`` steps from ``x0, v0``: command :math:`i` answers state :math:`i`
    (eq. 1, ``command``), and the plant (``step``, with ``force`` when ``has_field``) gives state
    :math:`i+1`.  ``xr, vr`` (N, D), ``K`` (N, D, D); writes ``x, v`` (N+1, D) and ``a`` (N, D).
    """
    r = range(D)
    p, q = ", ".join(f"p{i}" for i in r), ", ".join(f"q{i}" for i in r)
    c = ", ".join(f"a{i}" for i in r)
    tup = "," if D == 1 else ""
    K = ", ".join(f"K[i, {i}, {j}]" for i in r for j in r)
    xs, vs = ", ".join(f"xr[i, {i}]" for i in r), ", ".join(f"vr[i, {i}]" for i in r)

    def put(arr: str, row, name: str) -> str:
        return "; ".join(f"{arr}[{row}, {i}] = {name}{i}" for i in r)

    return "\n".join([
        "def integrate(xr, vr, K, kappa, m, d, dt, x0, v0, x, v, a, field, has_field):",
        "    " + "; ".join(f"p{i} = x0[{i}]" for i in r),
        "    " + "; ".join(f"q{i} = v0[{i}]" for i in r),
        f"    {put('x', 0, 'p')}; {put('v', 0, 'q')}",
        "    for i in range(xr.shape[0]):",
        f"        {c}{tup} = command({K}, {xs}, {vs}, kappa, {p}, {q})",
        f"        {put('a', 'i', 'a')}",
        "        if has_field:",
        f"            {', '.join(f'f{i}' for i in r)}{tup} = force(field, {p})",
        f"            {p}, {q} = step(m, d, dt, {p}, {q}, {c}, {', '.join(f'f{i}' for i in r)})",
        "        else:",
        f"            {p}, {q} = step(m, d, dt, {p}, {q}, {c})",
        f"        {put('x', 'i + 1', 'p')}; {put('v', 'i + 1', 'q')}",
        ""])


def no_field(D: int) -> tuple:
    """A placeholder for the kernels' ``field`` argument of the right type (skipped: ``has_field`` False)."""
    return (0.0,) * len(field_layout(D))


def numba_available() -> bool:
    return numba is not None


def _basis_sum_into(hT, a, out):  # pragma: no cover - compiled
    """``out[c, n] = sum_j hT[j, n] a[j, c]``, the order of :func:`basis_sum`; vectorises over n."""
    P, N = hT.shape
    for c in range(a.shape[1]):
        w = a[0, c]
        for n in range(N):
            out[c, n] = hT[0, n] * w
        for j in range(1, P):
            w = a[j, c]
            for n in range(N):
                out[c, n] = out[c, n] + hT[j, n] * w


@functools.lru_cache(maxsize=None)
def _jit():
    return numba.njit(cache=False, nogil=True)


@functools.lru_cache(maxsize=None)
def _integrate(D: int):
    """The loop for :math:`D`, compiled with the numba versions of the laws (once per process)."""
    jit, law = _jit(), laws(D)
    namespace = {"command": jit(law.command), "step": jit(law.step), "force": jit(law.force)}
    exec(compile(loop_source(D), f"<cpi2_ros.core.kernels loop D={D}>", "exec"), namespace)  # noqa: S102
    return jit(namespace["integrate"])


@functools.lru_cache(maxsize=None)
def schedules_kernel(D: int):
    """Rollouts of given schedules: ``kernel(xr, vr, K, kappa, m, d, dt, x0, v0, x, v, a, field, has_field)``."""
    integrate = _integrate(D)

    def kernel(xr, vr, K, kappa, m, d, dt, x0, v0, x, v, a, field, has_field):  # pragma: no cover - compiled
        for b in range(xr.shape[0]):
            integrate(xr[b], vr[b], K[b], kappa, m, d, dt, x0, v0, x[b], v[b], a[b], field, has_field)

    return _jit()(kernel)


@functools.lru_cache(maxsize=None)
def cdmp_kernel(D: int):
    """Whole C-DMP rollouts: :math:`x_{t,d} = \\sum_j h_{t,j}\\mu_j`, :math:`K_t = \\sum_j h_{t,j}K_j`
    (free entries, then symmetric), :math:`\\dot x_{t,d} = 0`, then the loop.

    ``kernel(hT, mu, k, rows, cols, kappa, m, d, dt, x0, v0, x, v, a, K, xr, field, has_field)``
    with ``hT`` (P, N), ``mu`` (B, P, D), ``k`` (B, P, D(D+1)/2); writes ``K`` and ``xr`` too.
    """
    jit = _jit()
    integrate, bsum = _integrate(D), jit(_basis_sum_into)

    def kernel(hT, mu, k, rows, cols, kappa, m, d, dt, x0, v0, x, v, a, K, xr, field, has_field):  # pragma: no cover
        N, E = hT.shape[1], k.shape[2]
        tmp = np.empty((D + E, N))
        vr = np.zeros((N, D))
        for b in range(mu.shape[0]):
            bsum(hT, mu[b], tmp[:D])
            bsum(hT, k[b], tmp[D:])
            for n in range(N):
                for c in range(D):
                    xr[b, n, c] = tmp[c, n]
                for e in range(E):
                    K[b, n, rows[e], cols[e]] = tmp[D + e, n]
                    K[b, n, cols[e], rows[e]] = tmp[D + e, n]
            integrate(xr[b], vr, K[b], kappa, m, d, dt, x0, v0, x[b], v[b], a[b], field, has_field)

    return jit(kernel)


@functools.lru_cache(maxsize=None)
def dmp_kernel(D: int):
    """Whole per-DoF DMP rollouts: :math:`x_{t,d} = y^{free} + Mw` (plus :math:`(\\ddot y^{free} +
    M_{dd}w)/k_t` with feed-forward), :math:`\\dot x_{t,d} = \\dot y^{free} + M_d w`,
    :math:`K_t = \\mathrm{diag}(\\sum_j h_{t,j}k_j)`, then the loop.

    ``kernel(MT, MdT, MddT, hT, y, yd, ydd, w, k, feedforward, kappa, m, d, dt, x0, v0, x, v, a, K, xr,
    field, has_field)``; ``K`` must come in zeroed.
    """
    jit = _jit()
    integrate, bsum = _integrate(D), jit(_basis_sum_into)

    def kernel(MT, MdT, MddT, hT, y, yd, ydd, w, k, feedforward, kappa, m, d, dt, x0, v0, x, v, a, K, xr,
               field, has_field):  # pragma: no cover - compiled
        N = hT.shape[1]
        tmp = np.empty((4 * D, N))
        vr = np.empty((N, D))
        for b in range(w.shape[0]):
            bsum(MT, w[b], tmp[:D])
            bsum(MdT, w[b], tmp[D:2 * D])
            bsum(hT, k[b], tmp[3 * D:])
            if feedforward:
                bsum(MddT, w[b], tmp[2 * D:3 * D])
            for n in range(N):
                for c in range(D):
                    kd = tmp[3 * D + c, n]
                    ref = y[n, c] + tmp[c, n]
                    if feedforward:
                        ref = ref + (ydd[n, c] + tmp[2 * D + c, n]) / kd
                    xr[b, n, c] = ref
                    vr[n, c] = yd[n, c] + tmp[D + c, n]
                    K[b, n, c, c] = kd
            integrate(xr[b], vr, K[b], kappa, m, d, dt, x0, v0, x[b], v[b], a[b], field, has_field)

    return jit(kernel)
