r"""The engine's numba kernels: the rollout loop around the per-step laws, and whole rollouts.

For each dimension :math:`D` one kernel module is generated (:func:`module_source`): the laws of
:mod:`~cpi2_ros.core.laws`, the loops of :mod:`~cpi2_ros.core.loops` around them, and the static
functions below (the schedules' basis sums, the drivers).  It is compiled by numba, so the kernels
run numba-compiled versions of the very same laws the ROS nodes run.  The module is written to a
cache folder (``$CPI2_KERNEL_CACHE``, else ``$XDG_CACHE_HOME/cpi2_ros/kernels``, else
``~/.cache/cpi2_ros/kernels``) under a name that hashes its text, so that numba can keep the
compiled code on disk and later processes load it instead of compiling; without a writable folder
it is compiled in memory.  The whole-rollout kernels compute a block of rollouts' schedules first,
with the basis sums :math:`\sum_j h_{t,j} a_j` accumulated in the order of :func:`basis_sum` (the
numpy path's), so that they give the same bits as ``policy.schedules`` followed by the loop; the
loop writes them out as it goes.

:func:`report_checks` compiles two checks of a report against the core's rollout of the policy
sent (its stamps if it is that rollout bit for bit, and whether a rollout's values pass the
report checks), which the graph's verifier calls once per report.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import inspect
import os
import sys
import tempfile
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from .laws import field_layout, law_source
from .loops import block_size, loop_source

try:  # numba is optional (the `fast` extra)
    import numba
except ImportError:  # pragma: no cover - depends on the environment
    numba = None


def basis_sum(h: np.ndarray, a: np.ndarray) -> np.ndarray:
    r""":math:`\sum_j h_{n,j}\,a_{b,j,c}` for ``h`` (N, P) and ``a`` (B, P, C), shape (B, N, C).

    Accumulated in :math:`j` order from the first product, the order of every engine (and of
    ``np.einsum("np,bpc->bnc", ...)`` for C >= 2, which this replaces bit for bit).  The sums
    run over rows of N contiguous numbers, one per (b, c), and are transposed at the end: the
    same products and additions as in (B, N, C) order, in far fewer numpy passes.
    """
    B, P, C = a.shape
    hT = np.ascontiguousarray(h.T)  # (P, N)
    aT = np.ascontiguousarray(np.swapaxes(a, 1, 2)).reshape(B * C, P)
    out = np.multiply.outer(aT[:, 0], hT[0])
    tmp = np.empty_like(out)
    for j in range(1, P):
        np.multiply.outer(aT[:, j], hT[j], out=tmp)
        out += tmp
    return np.ascontiguousarray(out.reshape(B, C, hT.shape[1]).transpose(0, 2, 1))


@functools.lru_cache(maxsize=None)
def no_field(D: int) -> tuple:
    """Return a placeholder of the right type for the kernels' ``field`` argument.

    It is skipped (``has_field`` False).
    """
    return (0.0,) * len(field_layout(D))


def numba_available() -> bool:
    return numba is not None


# ---- Checks of a report against the core's rollout of the policy sent (numba-compiled).


def report_stamps(rows, final, x, v, a, dt_ns, ns, exact_ns):  # pragma: no cover - compiled
    """Return report ``rows``, ``final``'s stamps [ns] if it is the rollout ``x, v, a``.

    ``x, v, a`` are a batch of one; ``ns`` is the stamps' unit per second.  The report's times
    must be those of its first stamp ``s`` (its first time's ``rint(t * ns)``), ``s + i dt_ns``,
    the last below ``exact_ns``; its numbers must equal the rollout's.  Below ``exact_ns`` a
    stamp's time gives the stamp back, so such times are well spaced with exactly these stamps
    (the report check of :mod:`cpi2_ros.graph.verifier`).  An empty array for any other report.
    """
    N, D = a.shape[1], a.shape[2]
    none = np.empty(0, np.int64)
    if N == 0 or rows.shape[0] != N or rows.shape[1] != 1 + 3 * D or final.shape[0] != 2 * D:
        return none
    first = rows[0, 0] * ns
    if not (first >= 0.0 and first + (N - 1) * dt_ns < exact_ns - 1):  # NaN fails too
        return none
    s = np.int64(np.rint(first))
    for c in range(D):
        if final[c] != x[0, N, c] or final[D + c] != v[0, N, c]:
            return none
    stamps = np.empty(N, np.int64)
    for i in range(N):
        if rows[i, 0] != (s + i * dt_ns) / ns:
            return none
        for c in range(D):
            if rows[i, 1 + c] != x[0, i, c] or rows[i, 1 + D + c] != v[0, i, c]:
                return none
            if rows[i, 1 + 2 * D + c] != a[0, i, c]:
                return none
        stamps[i] = s + i * dt_ns
    return stamps


def admissible(x, v, a, max_acceleration):  # pragma: no cover - compiled
    """Return per rollout of a batch whether its states are finite, its commands in bounds.

    ``p - p`` is 0 exactly for a finite ``p`` and NaN otherwise: no branch per number, so the
    passes over the flat rows are vectorised.
    """
    B = a.shape[0]
    n, m = x.shape[1] * x.shape[2], a.shape[1] * a.shape[2]
    xf, vf, af = x.reshape((B, n)), v.reshape((B, n)), a.reshape((B, m))
    out = np.empty(B, np.bool_)
    for b in range(B):
        bad = False
        for i in range(n):
            p, q = xf[b, i], vf[b, i]
            bad |= (p - p != 0.0) | (q - q != 0.0)
        for i in range(m):
            c = af[b, i]
            bad |= (c - c != 0.0) | (abs(c) > max_acceleration)
        out[b] = not bad
    return out


@functools.lru_cache(maxsize=None)
def report_checks() -> SimpleNamespace:
    """Return :func:`report_stamps` (as ``core_stamps``) and :func:`admissible`, compiled.

    Compiled for C-contiguous float64 arrays only, when first asked (a verifier asks when it is
    built): other arguments raise TypeError instead of compiling while a report waits.
    """
    jit = functools.partial(numba.njit, cache=True, nogil=True)
    f8, f8_2, f8_3 = "float64[::1]", "float64[:, ::1]", "float64[:, :, ::1]"
    return SimpleNamespace(
        core_stamps=jit(f"int64[::1]({f8_2}, {f8}, {f8_3}, {f8_3}, {f8_3}, int64, int64, int64)")(
            report_stamps
        ),
        admissible=jit(f"boolean[::1]({f8_3}, {f8_3}, {f8_3}, float64)")(admissible),
    )


# ---- The static part of every kernel module (module_source pastes these in; numba compiles them).
# They call the generated blocks by name: block_arrays, block_cdmp, block_dmp.


def basis_sum_into(hT, a, out):  # pragma: no cover - compiled
    """Compute ``out[c, n] = sum_j hT[j, n] a[j, c]`` in :func:`basis_sum`'s order, over n."""
    P, N = hT.shape
    for c in range(a.shape[1]):
        w = a[0, c]
        for n in range(N):
            out[c, n] = hT[0, n] * w
        for j in range(1, P):
            w = a[j, c]
            for n in range(N):
                out[c, n] = out[c, n] + hT[j, n] * w


def copy_rows(src, dst, b0, n):  # pragma: no cover - compiled
    """``dst[b0 + r] = src[r]`` for ``r < n``, arrays (.., M, C)."""
    for r in range(n):
        for i in range(src.shape[1]):
            for c in range(src.shape[2]):
                dst[b0 + r, i, c] = src[r, i, c]


def cdmp_fill(args, b, S):  # pragma: no cover - compiled
    """Rollout ``b``'s C-DMP references into ``S``.

    :math:`x_{t,d}`, then the free entries of :math:`K_t`.
    """
    hT, mu, k = args
    D = mu.shape[2]
    basis_sum_into(hT, mu[b], S[:D])
    basis_sum_into(hT, k[b], S[D:])


def dmp_fill(args, b, S):  # pragma: no cover - compiled
    r"""Rollout ``b``'s per-DoF DMP references into ``S`` (3D, N).

    :math:`x_{t,d}`, :math:`\dot x_{t,d}`, :math:`k_t`.
    """
    MT, MdT, MddT, hT, y, yd, ydd, w, k, feedforward, tmp = args
    D, N = w.shape[2], hT.shape[1]
    basis_sum_into(MT, w[b], tmp[:D])
    basis_sum_into(MdT, w[b], tmp[D : 2 * D])
    basis_sum_into(hT, k[b], S[2 * D :])
    if feedforward:
        basis_sum_into(MddT, w[b], tmp[2 * D : 3 * D])
    for c in range(D):
        for n in range(N):
            ref = y[n, c] + tmp[c, n]
            if feedforward:
                ref = ref + (ydd[n, c] + tmp[2 * D + c, n]) / S[2 * D + c, n]
            S[c, n] = ref
            S[D + c, n] = yd[n, c] + tmp[D + c, n]


def schedules(
    xr, vr, K, kappa, m, d, dt, x0, v0, x, v, a, field, has_field, keep_v
):  # pragma: no cover
    """Rollouts of given schedules ``xr``, ``vr`` (B, N, D), ``K`` (B, N, D, D).

    Blocks of ``R`` side by side, the rest one at a time.
    """
    S = np.zeros((1, 1, 1))  # read by no block of given schedules
    B = xr.shape[0]
    for b in range(0, B - B % R, R):  # noqa: F821 - R and the blocks are the generated module's
        block_arrays(  # noqa: F821
            S, xr, vr, b, K, kappa, m, d, dt, x0, v0, x, v, a, field, has_field, b, keep_v, False
        )
    for b in range(B - B % R, B):  # noqa: F821
        block_arrays_1(  # noqa: F821
            S, xr, vr, b, K, kappa, m, d, dt, x0, v0, x, v, a, field, has_field, b, keep_v, False
        )


def drive_source(kind: str, R: int, C: int) -> str:
    """Return the driver of whole rollouts of ``kind``.

    ``drive_{kind}(args, kappa, m, d, dt, x0, v0, x, v, a, K, xr, field, has_field, keep_v,
    keep_refs)`` fills ``R`` rollouts' references (``{kind}_fill``, ``C`` rows over time) and steps
    them side by side (``block_{kind}``); of a last, partial block one rollout runs alone
    (``block_{kind}_1``, which costs about half a block), two side by side straight into the
    outputs (``block_{kind}_2``, as long as one), more run as a block in scratch arrays (its
    empty places repeat its last rollout) and are copied out.
    """
    pair = ""
    if R > 2:
        pair = f'''
        if n == 2:
            {kind}_fill(args, b0, S[0])
            {kind}_fill(args, b0 + 1, S[1])
            block_{kind}_2(S, xr, S, zero, K, kappa, m, d, dt, x0, v0, x, v, a, field, has_field,
                           b0, keep_v, keep_refs)
            continue'''
    return f'''
def drive_{kind}(args, kappa, m, d, dt, x0, v0, x, v, a, K, xr, field, has_field, keep_v,
                 keep_refs):
    B, N, D = a.shape
    zero = B - B  # not a literal 0: one compiled specialisation of the block
    S = np.empty(({R}, {C}, N))
    Rs = {R} if B % {R} > 2 else 0  # scratch rollouts: for a last block of 3 or more only
    sx, sv, sa = np.empty((Rs, N + 1, D)), np.empty((Rs, N + 1, D)), np.empty((Rs, N, D))
    sK, sxr = np.zeros((Rs, N, D, D)), np.empty((Rs, N, D))
    for b0 in range(0, B, {R}):
        n = min({R}, B - b0){pair}
        if n < {R} and n <= 2:  # one left: alone, straight into the outputs
            for r in range(n):
                {kind}_fill(args, b0 + r, S[0])
                block_{kind}_1(S, xr, S, zero, K, kappa, m, d, dt, x0, v0, x, v, a, field,
                               has_field, b0 + r, keep_v, keep_refs)
            continue
        for r in range({R}):
            {kind}_fill(args, b0 + min(r, n - 1), S[r])
        if n == {R}:  # one call site: the block is large
            tx, tv, ta, tK, txr, first = x, v, a, K, xr, b0
        else:
            tx, tv, ta, tK, txr, first = sx, sv, sa, sK, sxr, zero
        block_{kind}(S, txr, S, zero, tK, kappa, m, d, dt, x0, v0, tx, tv, ta, field, has_field,
                     first, keep_v, keep_refs)
        if n < {R}:
            copy_rows(sx, x, b0, n)
            copy_rows(sa, a, b0, n)
            if keep_v:
                copy_rows(sv, v, b0, n)
            if keep_refs:
                copy_rows(sxr, xr, b0, n)
                copy_rows(sK.reshape({R}, N, D * D), K.reshape(K.shape[0], N, D * D), b0, n)
'''


def module_source(D: int) -> str:
    """Return the whole kernel module for :math:`D`.

    Laws, loops, basis sums and drivers, each jitted.
    """
    R, E = block_size(D), D * (D + 1) // 2

    def jitted(source: str, *names: str) -> list[str]:
        return [source, *(f"{n} = jit({n})" for n in names)]

    parts = [
        "import numpy as np",
        "import numba",
        "jit = numba.njit(cache=CACHE, nogil=True)",
        f"R = {R}",
    ]
    parts += jitted(law_source(D), "command", "step", "force")
    parts += jitted(loop_source(D, R, "arrays", "block_arrays"), "block_arrays")
    parts += jitted(loop_source(D, 1, "arrays", "block_arrays_1"), "block_arrays_1")
    parts += jitted(loop_source(D, R, "cdmp", "block_cdmp"), "block_cdmp")
    parts += jitted(loop_source(D, R, "dmp", "block_dmp"), "block_dmp")
    parts += jitted(loop_source(D, 1, "cdmp", "block_cdmp_1"), "block_cdmp_1")
    parts += jitted(loop_source(D, 1, "dmp", "block_dmp_1"), "block_dmp_1")
    if R > 2:  # a last block of two (drive_source)
        parts += jitted(loop_source(D, 2, "cdmp", "block_cdmp_2"), "block_cdmp_2")
        parts += jitted(loop_source(D, 2, "dmp", "block_dmp_2"), "block_dmp_2")
    for fn in (basis_sum_into, copy_rows, cdmp_fill, dmp_fill, schedules):
        parts += jitted(inspect.getsource(fn), fn.__name__)
    parts += jitted(drive_source("cdmp", R, D + E), "drive_cdmp") + jitted(
        drive_source("dmp", R, 3 * D), "drive_dmp"
    )
    return "\n\n".join(parts) + "\n"


def cache_folder() -> Path:
    """Where the generated kernel modules (and numba's compiled code beside them) are kept."""
    if os.environ.get("CPI2_KERNEL_CACHE"):
        return Path(os.environ["CPI2_KERNEL_CACHE"])
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "cpi2_ros" / "kernels"


def _module_file(D: int, source: str) -> Path | None:
    """Return the module's file (written once, atomically), or None where no folder is writable."""
    digest = hashlib.sha256(f"{numba.__version__}\n{source}".encode()).hexdigest()[:16]
    try:
        folder = cache_folder()
        path = folder / f"kernels_d{D}_{digest}.py"
        if not path.exists():
            folder.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=folder, suffix=".tmp")
            with os.fdopen(fd, "w") as f:
                f.write(source)
            os.replace(tmp, path)
        return path
    except OSError:
        return None


@functools.lru_cache(maxsize=None)
def kernels(D: int) -> SimpleNamespace:
    """Return the compiled kernels for :math:`D`.

    ``schedules``, ``drive_cdmp`` and ``drive_dmp`` (compiled on first use; loaded from numba's
    cache when an earlier process compiled them).
    """
    source = module_source(D)
    path = _module_file(D, source)
    if path is not None:  # a real module: numba's cache finds it again by name (sys.modules)
        spec = importlib.util.spec_from_file_location(f"cpi2_ros_kernels_{path.stem}", path)
        module = importlib.util.module_from_spec(spec)
        module.CACHE = True
        sys.modules[spec.name] = module
        spec.loader.exec_module(module)
        namespace = vars(module)
    else:
        namespace = {"CACHE": False, "__name__": f"cpi2_ros_kernels_d{D}"}
        exec(compile(source, f"<cpi2_ros.core.kernels D={D}>", "exec"), namespace)  # noqa: S102 - our own template
    return SimpleNamespace(
        schedules=namespace["schedules"], cdmp=namespace["drive_cdmp"], dmp=namespace["drive_dmp"]
    )
