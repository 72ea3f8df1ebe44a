"""The paper's figures from a results dict (and, for Figs. 2 and 3, the policies), and a study's.

Fig. 1: noiseless cost over rollouts, semilog, median and quartiles over seeds.
Fig. 2: point-mass trajectories with the via-points (the coupling task: with stiffness ellipses);
in three dimensions 3-D paths with stiffness ellipsoids along them, in one the path over time.
Fig. 3: the free entries of :math:`K_t` (:math:`K_{11}, K_{12}, K_{22}` in the plane) over time
with the via-gain set points, per algorithm.
Studies: the cost curves of every cell, and the stiffness ellipses of coupling cells.
Over 500 lines: one function per figure and dimension, sharing the module's styling.
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

LABELS = {"cpi2": "C-PI²", "pi2": "PI²", "power": "PoWER"}
COLOURS = {"cpi2": "tab:red", "pi2": "tab:blue", "power": "tab:green"}


def fig_cost(results: Mapping, path: Path) -> Path:
    """Fig. 1.

    Median noiseless cost with the inter-quartile band, and a zoom on the last 20 rollouts.
    """
    fig, (ax, zoom) = plt.subplots(1, 2, figsize=(10, 4), gridspec_kw={"width_ratios": [3, 1]})
    for name, r in results["algorithms"].items():
        x = np.asarray(r["eval_rollouts"])
        c = np.asarray(r["noiseless_cost"])
        if c.size == 0:
            continue
        q25, q50, q75 = np.percentile(c, [25, 50, 75], axis=0)
        for a in (ax, zoom):
            a.semilogy(x, q50, color=COLOURS[name], label=LABELS[name])
            a.fill_between(x, q25, q75, color=COLOURS[name], alpha=0.2, linewidth=0)
        rt = [v for v in r["rollouts_to_task"] if v is not None]
        if rt:
            ax.axvline(np.median(rt), color=COLOURS[name], linestyle=":", linewidth=1)
    n = max(max(r["eval_rollouts"], default=0) for r in results["algorithms"].values())
    zoom.set_xlim(max(n - 20, 0), n)
    ax.set_xlabel("rollouts")
    ax.set_ylabel("noiseless cost")
    zoom.set_xlabel("rollouts (last 20)")
    seeds = len(next(iter(results["algorithms"].values()))["noiseless_cost"])
    ax.set_title(
        f"{results['task']}: median and quartiles over {seeds} seeds (dotted: median rollouts to "
        "task)"
    )
    ax.legend()
    for a in (ax, zoom):
        a.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _paths(results: Mapping, name: str, sess) -> list[tuple[str, dict, object]]:
    """Return seed 0's noiseless rollouts to draw: initial, first achieving the task, final."""
    r = results["algorithms"][name]
    out = [
        (
            "initial (demonstration fit)",
            {"color": "0.6", "linestyle": "--"},
            sess.run(sess.theta0[None]),
        )
    ]
    if sess.mean_history:
        first = r["rollouts_to_task"][0]
        if first is not None:
            e = r["eval_rollouts"].index(first)
            out.append(
                (
                    f"after {first} rollouts",
                    {"color": COLOURS[name], "alpha": 0.5},
                    sess.run(sess.mean_history[e][0][None]),
                )
            )
        out.append(
            (
                f"after {r['eval_rollouts'][-1]} rollouts",
                {"color": COLOURS[name]},
                sess.run(sess.mean_history[-1][0][None]),
            )
        )
    return out


def fig_trajectories(results: Mapping, sessions: Mapping, path: Path) -> Path:
    """Fig. 2: seed 0's noiseless trajectory when the task was first achieved, and at the end.

    In three dimensions: 3-D paths with stiffness ellipsoids along the final one; in one: the path
    over time.
    """
    D = len(results["settings"]["demo"]["start"])
    if D == 3:
        return fig_trajectories_3d(results, sessions, path)
    pts = np.asarray(results["settings"]["task"]["via_points"])
    times = np.asarray(results["settings"]["task"]["via_times"])
    fig, axes = plt.subplots(1, len(sessions), figsize=(4.2 * len(sessions), 4.2), squeeze=False)
    for ax, (name, sess) in zip(axes[0], sessions.items()):
        for label, style, tr in _paths(results, name, sess):
            if D == 1:
                ax.plot(
                    sess.plant.dt * np.arange(tr.x.shape[1]), tr.x[0, :, 0], label=label, **style
                )
            else:
                ax.plot(tr.x[0, :, 0], tr.x[0, :, 1], label=label, **style)
        if results["task"] != "coupling":
            ax.plot(
                *((times, pts[:, 0]) if D == 1 else (pts[:, 0], pts[:, 1])),
                "ko",
                mfc="none",
                ms=9,
                label="via-points",
            )
        ax.set_title(f"{LABELS[name]} (seed {sess.seeds[0]})")
        ax.set_xlabel("t [s]" if D == 1 else "x [m]")
        ax.set_ylabel("x [m]" if D == 1 else "y [m]")
        if D != 1:
            ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def fig_stiffness(results: Mapping, sessions: Mapping, path: Path) -> Path:
    """Fig. 3.

    The learned :math:`K_t` entries over time for every seed and algorithm, with the set points.
    """
    settings = results["settings"]
    gains = np.asarray(settings["task"]["via_gains"])
    times = np.asarray(settings["task"]["via_times"])
    names = [n for n in ("cpi2", "power") if n in sessions] or list(sessions)
    first = sessions[names[0]]
    D = first.policy.n_dof
    entries = [
        (i, j, f"K{i + 1}{j + 1}" + (f" = K{j + 1}{i + 1}" if i != j else ""))
        for i, j in zip(*np.triu_indices(D))
    ]
    cols = min(len(entries), 3)
    fig, axes = plt.subplots(
        -(-len(entries) // cols),
        cols,
        figsize=(4 * cols, 3.6 * -(-len(entries) // cols)),
        squeeze=False,
    )
    axes = axes.ravel()
    t = first.policy.basis.t
    K_init = first.policy.schedules(first.theta0[None]).K[0]
    for ax, (i, j, label) in zip(axes, entries):
        ax.plot(t, K_init[:, i, j], color="0.6", linestyle="--", label="initial")
        for name in names:
            sess = sessions[name]
            K_final = sess.policy.schedules(sess.learner.mean).K  # (S, N, D, D)
            for s in range(K_final.shape[0]):
                ax.plot(
                    t,
                    K_final[s, :, i, j],
                    color=COLOURS[name],
                    alpha=0.3 if s else 0.9,
                    linewidth=1,
                    label=f"{LABELS[name]}, {K_final.shape[0]} seeds" if s == 0 else None,
                )
        ax.plot(
            times, gains[:, i, j], "o", color="black", ms=9, mfc="none", mew=2, label="set points"
        )
        ax.set_title(label)
        ax.set_xlabel("t [s]")
        ax.set_ylabel("N/m")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    for ax in axes[len(entries) :]:
        ax.set_visible(False)
    fig.suptitle(
        f"via-gains: stiffness after {results['algorithms'][names[0]]['eval_rollouts'][-1]} "
        "rollouts"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


ELLIPSE_SCALE = 2e-4  # [m per N/m]: a 250 N/m eigenvalue is drawn as a 5 cm semi-axis


def _ellipses(
    ax,
    x: np.ndarray,
    K: np.ndarray,
    every: int,
    colour: str,
    start: int = 0,
    scale: float = ELLIPSE_SCALE,
) -> None:
    """Draw stiffness ellipses at every ``every``-th state.

    Their semi-axes are the eigenvalues along the eigenvectors.
    """
    u = np.linspace(0, 2 * np.pi, 60)
    circle = np.stack([np.cos(u), np.sin(u)])
    for i in range(start, K.shape[0], every):
        ellipse = scale * K[i] @ circle  # the forces of unit displacements in every direction
        ax.plot(x[i, 0] + ellipse[0], x[i, 1] + ellipse[1], color=colour, linewidth=0.8)


def _corridor(ax, settings: Mapping) -> None:
    """Return the corridor's centre line and the stretch where the force field acts."""
    c, end = np.asarray(settings["task"]["corridor"], float)
    e = (end - c) / np.linalg.norm(end - c)
    tol = settings["task"]["corridor_tolerance"]
    n = np.array([-e[1], e[0]])
    for side in (-tol, tol):
        ax.plot(*np.stack([c + side * n, end + side * n]).T, color="0.6", linewidth=0.6)
    f = settings["plant"]["field"]
    a, b = np.asarray(f["start"], float), np.asarray(f["end"], float)
    fe = (b - a) / np.linalg.norm(b - a)
    on, off = f["stretch"]
    off = min(off, np.linalg.norm(end - a) + 0.1)
    if off > on and (f["push"] != [0.0, 0.0] or f["divergence"] > 0):
        ax.plot(
            *np.stack([a + on * fe, a + off * fe]).T,
            color="tab:orange",
            linewidth=6,
            alpha=0.25,
            label="force field",
        )
    ax.plot(*settings["demo"]["goal"], "k+", ms=12, mew=1.5, label="goal")


def _field_view(ax, settings: Mapping, x: np.ndarray, K: np.ndarray, colour: str) -> None:
    """Draw the path from shortly before the force field on, its ellipses every 10 steps."""
    f = settings["plant"]["field"]
    a, b = np.asarray(f["start"], float), np.asarray(f["end"], float)
    s = (x - a) @ ((b - a) / np.linalg.norm(b - a))
    first = int(np.argmax(s >= f["stretch"][0] - 0.1)) if np.any(s >= f["stretch"][0] - 0.1) else 0
    _corridor(ax, settings)
    ax.plot(x[first:, 0], x[first:, 1], color=colour, linewidth=1)
    _ellipses(ax, x, K, 10, colour, start=first, scale=ELLIPSE_SCALE / 2)
    lo, hi = x[first:].min(0) - 0.08, x[first:].max(0) + 0.08
    mid, half = (lo + hi) / 2, (hi - lo).max() / 2
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_aspect("equal")


def fig_coupling(results: Mapping, sessions: Mapping, path: Path) -> Path:
    """Fig. 2 for the coupling task.

    Seed 0's final path with stiffness ellipses, per algorithm (ellipsoids in three dimensions).
    """
    settings = results["settings"]
    names = [n for n in sessions if n != "pi2"] or list(sessions)
    if len(settings["demo"]["start"]) == 3:
        return _fig_3d(
            [
                (
                    f"{LABELS[n]} (seed {sessions[n].seeds[0]}), "
                    f"{sessions[n].policy.stiffness_structure} K",
                    n,
                    sessions[n],
                )
                for n in names
            ],
            settings,
            path,
            results,
        )
    fig, axes = plt.subplots(2, len(names), figsize=(4.6 * len(names), 9.0), squeeze=False)
    for col, name in enumerate(names):
        sess = sessions[name]
        tr = sess.run(sess.learner.mean[:1])
        ax = axes[0, col]
        _corridor(ax, settings)
        ax.plot(
            tr.x[0, :, 0],
            tr.x[0, :, 1],
            color=COLOURS[name],
            label=f"{LABELS[name]} after "
            f"{results['algorithms'][name]['eval_rollouts'][-1]} rollouts",
        )
        _ellipses(ax, tr.x[0], tr.K[0], 25, COLOURS[name])
        ax.set_title(f"{LABELS[name]} (seed {sess.seeds[0]}), {sess.policy.stiffness_structure} K")
        ax.set_aspect("equal", adjustable="datalim")
        ax.legend(fontsize=7, loc="upper left")
        _field_view(axes[1, col], settings, tr.x[0], tr.K[0], COLOURS[name])
        axes[1, col].set_title(
            f"in the force field: every 10 steps, {ELLIPSE_SCALE * 500:g} mm per N/m", fontsize=9
        )
        for a in axes[:, col]:
            a.grid(alpha=0.3)
            a.set_xlabel("x [m]")
            a.set_ylabel("y [m]")
    fig.suptitle(
        f"stiffness ellipses (semi-axes: eigenvalues, {ELLIPSE_SCALE * 1e3:g} mm per N/m)",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _ellipsoids(
    ax, x: np.ndarray, K: np.ndarray, every: int, colour: str, scale: float = ELLIPSE_SCALE
) -> None:
    """Stiffness ellipsoids at every ``every``-th state of a 3-D path.

    The forces :math:`K u` of unit displacements :math:`u` in every direction (semi-axes: the
    eigenvalues along the eigenvectors).
    """
    u, w = np.meshgrid(np.linspace(0, 2 * np.pi, 17), np.linspace(0, np.pi, 9))
    sphere = np.stack([np.cos(u) * np.sin(w), np.sin(u) * np.sin(w), np.cos(w)])
    for i in range(0, K.shape[0], every):
        e = scale * np.einsum("ij,jab->iab", K[i], sphere)
        ax.plot_wireframe(
            x[i, 0] + e[0], x[i, 1] + e[1], x[i, 2] + e[2], color=colour, linewidth=0.3, alpha=0.5
        )


def _cube(ax, pts: np.ndarray) -> None:
    """Equal scales on the three axes around ``pts``."""
    lo, hi = pts.min(0), pts.max(0)
    mid, half = (lo + hi) / 2, (hi - lo).max() / 2 + 0.05
    for set_lim, m in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), mid):
        set_lim(m - half, m + half)
    ax.set_box_aspect((1, 1, 1))
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")


def _field_stretch_3d(ax, settings: Mapping, zoom: bool) -> np.ndarray:
    """Draw the corridor's centre line and the stretch where the force field acts.

    The line starts just before the field when ``zoom``.  Returns the stretch's ends.
    """
    c, end = np.asarray(settings["task"]["corridor"], float)
    f = settings["plant"]["field"]
    if zoom:
        u = (end - c) / np.linalg.norm(end - c)
        c = c + max(0.0, (np.asarray(f["start"], float) - c) @ u + f["stretch"][0] - 0.1) * u
    ax.plot(*np.stack([c, end]).T, color="0.5", linewidth=0.8, label="corridor")
    a, b = np.asarray(f["start"], float), np.asarray(f["end"], float)
    e = (b - a) / np.linalg.norm(b - a)
    on, off = f["stretch"][0], min(f["stretch"][1], np.linalg.norm(b - a) + 0.1)
    ends = np.stack([a + on * e, a + off * e])
    ax.plot(*ends.T, color="tab:orange", linewidth=6, alpha=0.3, label="force field")
    return ends


def _panel_3d(ax, settings: Mapping, paths: list, colour: str, zoom: bool) -> None:
    """One 3-D panel.

    The paths, ellipsoids along the last one (every 25 steps; every 10 from just before the field
    on, at half the scale, when ``zoom``), via-points or corridor, the goal.
    """
    goal = np.asarray(settings["demo"]["goal"], float)[None]
    x, K = paths[-1][2].x[0], paths[-1][2].K[0]
    first = 0
    if settings["task"]["name"] == "coupling":
        ends = _field_stretch_3d(ax, settings, zoom)
        if zoom:
            e = (ends[1] - ends[0]) / np.linalg.norm(ends[1] - ends[0])
            first = int(np.argmax((x - ends[0]) @ e >= -0.1))
    drawn = [goal, x[first:]]
    for label, style, tr in paths:
        ax.plot(*tr.x[0, first:].T, label=label, **style)
        drawn.append(tr.x[0, first:])
    _ellipsoids(
        ax, x[first:], K[first:], 10 if zoom else 25, colour, ELLIPSE_SCALE / (2 if zoom else 1)
    )
    if settings["task"]["name"] != "coupling":
        pts = np.asarray(settings["task"]["via_points"], float)
        ax.scatter(*pts.T, s=60, facecolors="none", edgecolors="k", label="via-points")
        drawn.append(pts)
    ax.scatter(*goal.T, marker="+", s=80, color="k", label="goal")
    _cube(ax, np.concatenate(drawn))


def _fig_3d(
    panels: list, settings: Mapping, path: Path, results: Mapping | None = None, zoom: bool = False
) -> Path:
    """3-D panels ``(title, algorithm, session)``, three to a row.

    Seed 0's paths (those of :func:`_paths` with ``results``, else the final one) with stiffness
    ellipsoids along the final one (:func:`_panel_3d`).
    """
    cols = min(len(panels), 3)
    rows = -(-len(panels) // cols)
    fig = plt.figure(figsize=(5.2 * cols, 5.2 * rows))
    for k, (title, name, sess) in enumerate(panels):
        ax = fig.add_subplot(rows, cols, k + 1, projection="3d")
        if results is not None:
            paths = _paths(results, name, sess)
        else:
            paths = [
                (
                    f"after {sess.learner.rollouts_used} rollouts",
                    {"color": COLOURS[name]},
                    sess.run(sess.learner.mean[:1]),
                )
            ]
        _panel_3d(ax, settings, paths, COLOURS[name], zoom)
        ax.set_title(title, fontsize=9)
        ax.legend(fontsize=7, loc="upper left")
    every, scale = (10, ELLIPSE_SCALE / 2) if zoom else (25, ELLIPSE_SCALE)
    where = " from just before the force field on" if zoom else ""
    fig.suptitle(
        f"stiffness ellipsoids every {every} "
        f"steps{where}{chr(10) if cols == 1 else ' '}(semi-axes: "
        f"eigenvalues, {scale * 1e3:g} mm per N/m)",
        fontsize=9,
    )
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def fig_trajectories_3d(results: Mapping, sessions: Mapping, path: Path) -> Path:
    """Fig. 2 in three dimensions.

    Seed 0's paths (initial, first success, final) with the via-points, and the stiffness
    ellipsoids along the final path, per algorithm.
    """
    return _fig_3d(
        [(f"{LABELS[n]} (seed {s.seeds[0]})", n, s) for n, s in sessions.items()],
        results["settings"],
        path,
        results,
    )


STRUCTURE_STYLES = {"full": "-", "diagonal": "--", "fixed": ":"}


def fig_study_costs(study: Mapping, rows: list, path: Path) -> Path:
    """Return a study's noiseless cost curves.

    Median and quartiles per cell, one panel per variant (semilog).
    """
    variants = list(dict.fromkeys(r["variant"] for r in rows))
    cols = min(len(variants), 3)
    nrows = -(-len(variants) // cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(5.2 * cols, 3.8 * nrows), squeeze=False)
    for ax, v in zip(axes.ravel(), variants):
        for r in (r for r in rows if r["variant"] == v):
            x = np.asarray(r["eval_rollouts"])
            label = (
                f"{LABELS[r['algorithm']]} {r['structure'] if r['algorithm'] != 'pi2' else ''}"
            ).strip()
            style = STRUCTURE_STYLES[r["structure"]] if r["algorithm"] != "pi2" else "-"
            ax.semilogy(
                x, r["cost_median"], color=COLOURS[r["algorithm"]], linestyle=style, label=label
            )
            ax.fill_between(
                x,
                r["cost_q25"],
                r["cost_q75"],
                color=COLOURS[r["algorithm"]],
                alpha=0.12,
                linewidth=0,
            )
        ax.set_title(f"{v} ({rows[[r['variant'] for r in rows].index(v)]['task']})", fontsize=9)
        ax.set_xlabel("rollouts")
        ax.set_ylabel("noiseless cost")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    for ax in axes.ravel()[len(variants) :]:
        ax.set_visible(False)
    fig.suptitle(f"{study['name']}: median and quartiles over {study['seeds']} seeds", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def fig_study_ellipses(pairs: list, path: Path) -> Path:
    """Coupling cells of a study.

    Seed 0's final path with its stiffness ellipses, one panel per cell.
    """
    cols = min(len(pairs), 3)
    nrows = -(-len(pairs) // cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(4.4 * cols, 4.4 * nrows), squeeze=False)
    if len(pairs[0][0]["settings"]["demo"]["start"]) == 3:
        return _fig_3d(
            [
                (
                    f"{row['variant']}: {LABELS[row['algorithm']]}, {row['structure']} K (seed "
                    f"{sess.seeds[0]})",
                    row["algorithm"],
                    sess,
                )
                for row, sess in pairs
            ],
            pairs[0][0]["settings"],
            path,
            zoom=True,
        )
    for ax, (row, sess) in zip(axes.ravel(), pairs):
        tr = sess.run(sess.learner.mean[:1])
        _field_view(ax, row["settings"], tr.x[0], tr.K[0], COLOURS[row["algorithm"]])
        ax.set_title(
            f"{row['variant']}: {LABELS[row['algorithm']]}, {row['structure']} K (seed "
            f"{sess.seeds[0]})",
            fontsize=8,
        )
        ax.grid(alpha=0.3)
    for ax in axes.ravel()[len(pairs) :]:
        ax.set_visible(False)
    fig.suptitle(
        f"stiffness ellipses in the force field, every 10 steps (semi-axes: eigenvalues, "
        f"{ELLIPSE_SCALE * 500:g} mm per N/m; grey: the corridor's tolerance band; orange: the "
        "field)",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_figures(results: Mapping, sessions: Mapping, out: Path) -> list[Path]:
    """Write the figures that fit the task into ``out``; return their paths."""
    out = Path(out)
    paths = [fig_cost(results, out / "fig1_cost.png")]
    if results["task"] == "via-gains":
        paths.append(fig_stiffness(results, sessions, out / "fig3_stiffness.png"))
    elif results["task"] == "coupling" and len(results["settings"]["demo"]["start"]) > 1:
        paths.append(fig_coupling(results, sessions, out / "fig2_coupling.png"))
    else:
        paths.append(fig_trajectories(results, sessions, out / "fig2_trajectories.png"))
    return paths
