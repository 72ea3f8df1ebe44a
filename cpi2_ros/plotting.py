"""The paper's figures from a results dict (and, for Figs. 2 and 3, the policies).

Fig. 1: noiseless cost over rollouts, semilog, median and quartiles over seeds.
Fig. 2: point-mass trajectories with the via-points.
Fig. 3: :math:`K_{11}, K_{12}, K_{22}` over time with the via-gain set points.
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
    """Fig. 1: median noiseless cost with the inter-quartile band, and a zoom on the last 20 rollouts."""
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
    ax.set_title(f"{results['task']}: median and quartiles over {seeds} seeds (dotted: median rollouts to task)")
    ax.legend()
    for a in (ax, zoom):
        a.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def fig_trajectories(results: Mapping, sessions: Mapping, path: Path) -> Path:
    """Fig. 2: seed 0's noiseless trajectory when the task was first achieved, and at the end."""
    settings = results["settings"]
    pts = np.asarray(settings["task"]["via_points"])
    fig, axes = plt.subplots(1, len(sessions), figsize=(4.2 * len(sessions), 4.2), squeeze=False)
    for ax, (name, sess) in zip(axes[0], sessions.items()):
        r = results["algorithms"][name]
        init = sess.run(sess.theta0[None]).x[0]
        ax.plot(init[:, 0], init[:, 1], color="0.6", linestyle="--", label="initial (demonstration fit)")
        if sess.mean_history:
            first = r["rollouts_to_task"][0]
            if first is not None:
                e = r["eval_rollouts"].index(first)
                tr = sess.run(sess.mean_history[e][0][None]).x[0]
                ax.plot(tr[:, 0], tr[:, 1], color=COLOURS[name], alpha=0.5, label=f"after {first} rollouts")
            tr = sess.run(sess.mean_history[-1][0][None]).x[0]
            ax.plot(tr[:, 0], tr[:, 1], color=COLOURS[name], label=f"after {r['eval_rollouts'][-1]} rollouts")
        ax.plot(pts[:, 0], pts[:, 1], "ko", mfc="none", ms=9, label="via-points")
        ax.set_title(f"{LABELS[name]} (seed {sess.seeds[0]})")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def fig_stiffness(results: Mapping, sessions: Mapping, path: Path) -> Path:
    """Fig. 3: the learned :math:`K_t` entries over time for every seed, with the set points."""
    settings = results["settings"]
    gains = np.asarray(settings["task"]["via_gains"])
    times = np.asarray(settings["task"]["via_times"])
    name = "cpi2" if "cpi2" in sessions else next(iter(sessions))
    sess = sessions[name]
    t = sess.policy.basis.t
    K_final = sess.policy.schedules(sess.learner.mean).K  # (S, N, 2, 2)
    K_init = sess.policy.schedules(sess.theta0[None]).K[0]
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6))
    for ax, (i, j, label) in zip(axes, [(0, 0, "K11"), (0, 1, "K12 = K21"), (1, 1, "K22")]):
        ax.plot(t, K_init[:, i, j], color="0.6", linestyle="--", label="initial")
        for s in range(K_final.shape[0]):
            ax.plot(t, K_final[s, :, i, j], color=COLOURS[name], alpha=0.35 if s else 1.0,
                    label=f"{LABELS[name]}, {K_final.shape[0]} seeds" if s == 0 else None)
        ax.plot(times, gains[:, i, j], "o", color="tab:green", ms=9, mfc="none", mew=2, label="set points")
        ax.set_title(label)
        ax.set_xlabel("t [s]")
        ax.set_ylabel("N/m")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(f"via-gains: stiffness after {results['algorithms'][name]['eval_rollouts'][-1]} rollouts")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_figures(results: Mapping, sessions: Mapping, out: Path) -> list[Path]:
    """Write the figures that fit the task into ``out``; return their paths."""
    out = Path(out)
    paths = [fig_cost(results, out / "fig1_cost.png")]
    if results["task"] == "via-gains":
        paths.append(fig_stiffness(results, sessions, out / "fig3_stiffness.png"))
    else:
        paths.append(fig_trajectories(results, sessions, out / "fig2_trajectories.png"))
    return paths
