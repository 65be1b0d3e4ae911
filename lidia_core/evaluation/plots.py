"""Figures of the evaluation, like the paper's Fig. 5–6: distributions of predicted − actual information for
LIDIA and FIF against Q(P_det), Q(P_match), Q(P_inlier), and predicted against actual quality."""

from __future__ import annotations

from pathlib import Path

import numpy as np

COLORS = {"lidia": "#d95f02", "fif": "#1b9e77", "graded": "#7570b3"}
PREDICTORS = ("lidia", "fif", "graded")


def fidelity_plots(results: dict, out: Path) -> list[Path]:
    """One PNG per range: ``fidelity_database.png`` and ``fidelity_closer.png``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    for range_name in ("database", "closer"):
        rows = [f for f in results["fidelity"] if f["range"] == range_name]
        fig, axes = plt.subplots(1, 4, figsize=(16, 3.8), constrained_layout=True)
        for ax, ref in zip(axes[:3], ("det", "match", "inlier")):
            present = [p for p in PREDICTORS if rows and p in rows[0]]
            data = [np.array([f[p] - f[f"q_{ref}"] for f in rows]) for p in present]
            if rows:
                parts = ax.violinplot(data, showmedians=True)
                for body, p in zip(parts["bodies"], present):
                    body.set_facecolor(COLORS[p])
                    body.set_alpha(0.6)
            ax.axhline(0.0, color="k", lw=0.8)
            ax.set_xticks(range(1, len(present) + 1), [p.upper() for p in present])
            ax.set_title(f"predicted − Q(P_{ref})")
        ax = axes[3]
        actual = np.array([f["q_inlier"] for f in rows])
        for p in [p for p in PREDICTORS if rows and p in rows[0]]:
            ax.scatter(actual, [f[p] for f in rows], s=14, alpha=0.75, color=COLORS[p], label=p.upper())
        top = max([1.0] + [max(f["lidia"], f["fif"], f["q_inlier"]) for f in rows])
        ax.plot([0, top], [0, top], "k--", lw=0.8)
        ax.set_xlabel("actual Q(P*)")
        ax.set_ylabel("predicted")
        ax.legend()
        ax.set_title("predicted vs actual")
        fig.suptitle(f"{results['scene']}: {range_name} range ({len(rows)} poses)")
        path = Path(out) / f"fidelity_{range_name}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    return written


def plan_figure(panels: list[dict], out: Path, title: str = "") -> Path:
    """Paths on the map, one panel per case (like the paper's Fig. 7).

    panels : dicts with ``title``, ``landmarks`` (L, 3), ``lit`` (L,) bool, ``paths`` {label: (K, 3) positions},
             ``center`` (3,)
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(panels)
    fig = plt.figure(figsize=(4.2 * n, 4.4))
    for k, panel in enumerate(panels):
        ax = fig.add_subplot(1, n, k + 1, projection="3d")
        pts, lit = panel["landmarks"], panel["lit"]
        ax.scatter(*pts[~lit].T, s=1, c="#555555", alpha=0.35)
        ax.scatter(*pts[lit].T, s=1.5, c="#f2c200", alpha=0.8)
        for label, path in panel["paths"].items():
            color = COLORS.get(label.lower(), None)
            if len(path):
                ax.plot(*np.asarray(path).T, color=color, lw=2.2, label=label)
                ax.scatter(*np.asarray(path)[[0, -1]].T, color=color, s=25)
        c = np.asarray(panel["center"])
        span = max(
            float(
                np.max(np.abs(np.concatenate([np.asarray(p) for p in panel["paths"].values() if len(p)] or [pts]) - c))
            ),
            1.0,
        )
        for setter, i in ((ax.set_xlim, 0), (ax.set_ylim, 1), (ax.set_zlim, 2)):
            setter(c[i] - span, c[i] + span)
        ax.set_title(panel["title"], fontsize=10)
        ax.legend(loc="upper left", fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return Path(out)
