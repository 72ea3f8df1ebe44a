"""The engine's rollout loop as source code, generated per dimension D like the laws it calls.

:func:`loop_source` writes the loop around the per-step laws of :mod:`~cpi2_ros.core.laws`
(``command``, ``step``, ``force``) for one :math:`D`, a block of ``R`` rollouts stepped side by
side, and one way of reading the references; :mod:`~cpi2_ros.core.kernels` compiles it with numba.
"""

from __future__ import annotations

SOURCES = ("arrays", "cdmp", "dmp")


def free_position(D: int, i: int, j: int) -> int:
    """Where :math:`K_{ij}` sits among the free entries (row-major upper triangle)."""
    i, j = min(i, j), max(i, j)
    return i * D - i * (i - 1) // 2 + (j - i)


def _references(D: int, r: int, source: str) -> tuple[list[str], list[str]]:
    """Return the lines that load and store rollout ``r``'s references at step ``i``.

    They load into ``xr{c}_{r}``, ``vr{c}_{r}``, ``K{a}_{b}_{r}``, and store what a buffered source
    computed into ``xr`` and ``K``.
    """
    dims = range(D)
    if source == "arrays":  # given schedules: xr, K of the batch, vr[vb + r]
        x = {c: f"xr[b_{r}, i, {c}]" for c in dims}
        v = {c: f"vr[vb + {r}, i, {c}]" for c in dims}
        k = {(a, b): f"K[b_{r}, i, {a}, {b}]" for a in dims for b in dims}
    elif source == "cdmp":  # S[r] = (x_ref, free entries of K_t) over time; v_ref = 0
        x = {c: f"S[{r}, {c}, i]" for c in dims}
        v = {c: "0.0" for c in dims}
        k = {(a, b): f"S[{r}, {D + free_position(D, a, b)}, i]" for a in dims for b in dims}
    elif source == "dmp":  # S[r] = (x_ref, v_ref, the diagonal of K_t) over time
        x = {c: f"S[{r}, {c}, i]" for c in dims}
        v = {c: f"S[{r}, {D + c}, i]" for c in dims}
        k = {(a, b): f"S[{r}, {2 * D + a}, i]" if a == b else "0.0" for a in dims for b in dims}
    else:
        raise ValueError(f"unknown loop source {source!r}; one of {SOURCES}")
    load = [f"xr{c}_{r} = {x[c]}" for c in dims] + [f"vr{c}_{r} = {v[c]}" for c in dims]
    load += [f"K{a}_{b}_{r} = {k[a, b]}" for a in dims for b in dims if source != "cdmp" or a <= b]
    if source == "cdmp":
        load += [f"K{a}_{b}_{r} = K{b}_{a}_{r}" for a in dims for b in dims if a > b]
    store = []
    if source != "arrays":
        store = [f"xr[b_{r}, i, {c}] = xr{c}_{r}" for c in dims]
        store += [
            f"K[b_{r}, i, {a}, {b}] = K{a}_{b}_{r}"
            for a in dims
            for b in dims
            if source == "cdmp" or a == b
        ]
    return load, store


def loop_source(D: int, R: int = 1, source: str = "arrays", name: str = "block") -> str:
    r"""Return the rollout loop for :math:`D` over a block of ``R`` rollouts stepped side by side.

    ``block(S, xr, vr, vb, K, kappa, m, d, dt, x0, v0, x, v, a, field, has_field, b0, keep_v,
    keep_refs)`` (named ``name``) runs rollouts ``b0 .. b0+R-1`` of the batch arrays ``x, v`` (B,
    N+1, D) and ``a`` (B, N, D), each from ``x0, v0``: command :math:`i` answers state :math:`i`
    (eq. 1, ``command``) and the plant (``step``, with ``force`` when ``has_field``) gives state
    :math:`i+1`.  The references come from ``source``:

    * ``"arrays"``: given schedules ``xr`` (B, N, D), ``K`` (B, N, D, D), and rollout ``b0 + r``'s
      reference velocity ``vr[vb + r]``;
    * ``"cdmp"``: ``S[r]`` holds :math:`x_{t,d}` and the free entries of :math:`K_t` over time
      (:math:`\dot x_{t,d} = 0`); they are written to ``xr`` and ``K`` as the loop goes;
    * ``"dmp"``: ``S[r]`` holds :math:`x_{t,d}`, :math:`\dot x_{t,d}` and the diagonal of
      :math:`K_t`; written to ``xr`` and the diagonal of ``K``.

    ``keep_v`` False leaves ``v`` unwritten, ``keep_refs`` False ``xr`` and ``K`` (a buffered
    source): the learning loop keeps only what its task reads.  The R rollouts' arithmetic is
    independent and each one's is exactly that of a single rollout: stepping them side by side only
    lets the processor overlap their chains of dependent operations (each step waits on the
    previous one).
    """
    dims, tup = range(D), "," if D == 1 else ""

    def names(prefix: str, r: int) -> str:
        return ", ".join(f"{prefix}{c}_{r}" for c in dims)

    lines = [
        f"def {name}(S, xr, vr, vb, K, kappa, m, d, dt, x0, v0, x, v, a, field, has_field, b0, "
        "keep_v, keep_refs):"
    ]
    for r in range(R):
        lines += [
            f"    b_{r} = b0 + {r}",
            "    " + "; ".join(f"p{c}_{r} = x0[{c}]; q{c}_{r} = v0[{c}]" for c in dims),
            "    " + "; ".join(f"x[b_{r}, 0, {c}] = p{c}_{r}" for c in dims),
            "    if keep_v:",
            "        " + "; ".join(f"v[b_{r}, 0, {c}] = q{c}_{r}" for c in dims),
        ]
    lines.append("    for i in range(x.shape[1] - 1):")
    stores = []
    for r in range(R):
        load, store = _references(D, r, source)
        stores += store
        K = ", ".join(f"K{a}_{b}_{r}" for a in dims for b in dims)
        lines += ["        " + line for line in load]
        lines.append(
            f"        {names('a', r)}{tup} = command({K}, {names('xr', r)}, {names('vr', r)}, "
            f"kappa, {names('p', r)}, {names('q', r)})"
        )
    lines.append("        if has_field:")
    for r in range(R):
        pq, f = f"{names('p', r)}, {names('q', r)}", names("f", r)
        lines += [
            f"            {f}{tup} = force(field, {names('p', r)})",
            f"            {pq} = step(m, d, dt, {pq}, {names('a', r)}, {f})",
        ]
    lines.append("        else:")
    for r in range(R):
        pq = f"{names('p', r)}, {names('q', r)}"
        lines.append(f"            {pq} = step(m, d, dt, {pq}, {names('a', r)})")
    for r in range(R):
        lines.append(
            "        "
            + "; ".join(
                f"a[b_{r}, i, {c}] = a{c}_{r}; x[b_{r}, i + 1, {c}] = p{c}_{r}" for c in dims
            )
        )
    lines += ["        if keep_v:"] + [
        "            " + "; ".join(f"v[b_{r}, i + 1, {c}] = q{c}_{r}" for c in dims)
        for r in range(R)
    ]
    if stores:
        lines += ["        if keep_refs:"] + ["            " + line for line in stores]
    return "\n".join(lines) + "\n"


def block_size(D: int) -> int:
    """Rollouts stepped side by side: 4 while the unrolled block stays small, fewer for large D."""
    return 4 if D <= 3 else 2 if D <= 6 else 1
