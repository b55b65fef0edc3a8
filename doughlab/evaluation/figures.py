"""Figures (matplotlib, Agg): the paper's heatmap and a contact sheet of final dough shapes vs targets.

- :func:`heatmap`: a method's score over dough size (sphere radius) × target distance; training
  configurations as circles, held-out as triangles (the paper's Figure "performance over all
  configurations"); the training range is outlined. Scores of one (radius, distance) cell are averaged
  over seeds (and roller starts). Colour: viridis from min(0, lowest score) to 1.
- :func:`learning_curves`: per method, the training loss and the closed-loop validation score against the
  gradient step (one line per seed).
- :func:`contact_sheet`: one row per method, one column per configuration: the final particles seen from
  above (x, z; colour = height), the target disc outline (red) and the initial sphere's outline (grey,
  dashed), titled with the score.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from doughlab.evaluation.stats import SCORE_FLOOR
from doughlab.io import atomic_path


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def cell_means(records: Sequence[dict]) -> list[dict[str, Any]]:
    """Average score (floored at −1) per (split, radius, distance) cell: ``[{split, radius, distance, score, n}]``."""
    acc: dict[tuple, list[float]] = defaultdict(list)
    for r in records:
        if r.get("score") is None or not math.isfinite(r["score"]):
            continue
        acc[(r["split"], round(r["radius"], 6), round(r["target_distance"], 6))].append(max(float(r["score"]),
                                                                                            SCORE_FLOOR))
    return [{"split": k[0], "radius": k[1], "distance": k[2], "score": float(np.mean(v)), "n": len(v)}
            for k, v in sorted(acc.items())]


def _draw_heatmap(ax, records: Sequence[dict], title: str, vmin: float, vmax: float, size: float = 1.0):
    from matplotlib.patches import Rectangle

    from doughlab.tasks.configs import TRAIN_DISTANCES, TRAIN_RADII

    cells = cell_means(records)
    sc = None
    for split, marker, area in (("train", "o", 140), ("heldout", "^", 150)):
        pts = [c for c in cells if c["split"] == split]
        if not pts:
            continue
        sc = ax.scatter([c["radius"] for c in pts], [c["distance"] for c in pts], c=[c["score"] for c in pts],
                        cmap="viridis", vmin=vmin, vmax=vmax, marker=marker, s=area * size, edgecolors="k",
                        linewidths=0.6,
                        label="training configurations" if split == "train" else "held-out configurations")
    r0, r1, d0, d1 = min(TRAIN_RADII), max(TRAIN_RADII), min(TRAIN_DISTANCES), max(TRAIN_DISTANCES)
    pad_r, pad_d = 0.1 * (r1 - r0), 0.1 * (d1 - d0)
    ax.add_patch(Rectangle((r0 - pad_r, d0 - pad_d), r1 - r0 + 2 * pad_r, d1 - d0 + 2 * pad_d, fill=False,
                           ls="--", lw=0.8, ec="0.5"))
    ax.set_xlabel("dough size: sphere radius (PL units)")
    ax.set_ylabel("target distance (PL units)")
    ax.set_title(title)
    ax.set_xlim(0.045, 0.109)
    ax.set_ylim(0.0, 0.14)
    return sc


def score_range(all_records: Sequence[dict]) -> tuple[float, float]:
    """Colour range (lo, 1) of the heatmaps: lo = the lowest cell mean (scores floored at −1), at most 0."""
    cells = cell_means(all_records)
    lo = min([c["score"] for c in cells], default=0.0)
    return (min(0.0, math.floor(lo * 10) / 10), 1.0)


def heatmap(records: Sequence[dict], path: str | Path, title: str = "IBC (Langevin)",
            vrange: tuple[float, float] | None = None) -> Path:
    """One method's heatmap (records from its train and held-out evaluations, all seeds) to ``path``."""
    plt = _plt()
    vmin, vmax = vrange or score_range(records)
    fig, ax = plt.subplots(figsize=(6.4, 4.8), dpi=110)
    sc = _draw_heatmap(ax, records, title, vmin, vmax)
    if sc is not None:
        fig.colorbar(sc, ax=ax, label="normalized EMD (1 = target reached)")
    ax.legend(loc="upper left", fontsize=8, framealpha=0.8)
    fig.tight_layout()
    return _save(fig, path)


def heatmap_grid(by_method: dict[str, Sequence[dict]], path: str | Path, titles: dict[str, str] | None = None) -> Path:
    """All methods' heatmaps side by side with one colour scale."""
    plt = _plt()
    names = [m for m in by_method if by_method[m]]
    n = max(1, len(names))
    cols = min(3, n)
    rows = math.ceil(n / cols)
    vmin, vmax = score_range([r for m in names for r in by_method[m]])
    fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols + 0.8, 3.8 * rows), dpi=100, squeeze=False,
                             layout="constrained")
    sc = None
    for k, ax in enumerate(axes.flat):
        if k >= len(names):
            ax.axis("off")
            continue
        m = names[k]
        sc = _draw_heatmap(ax, by_method[m], (titles or {}).get(m, m), vmin, vmax, size=0.55) or sc
    if sc is not None:
        fig.colorbar(sc, ax=axes, label="normalized EMD", shrink=0.6)
    return _save(fig, path)


def contact_sheet(rows: Sequence[tuple[str, Sequence[dict]]], path: str | Path, preset: str) -> Path:
    """Final dough shapes vs targets: ``rows`` = ``[(method label, [{"config", "x" (N,3), "score"}])]``."""
    from matplotlib.patches import Circle

    from doughlab.tasks import load_config

    plt = _plt()
    rows = [(label, cells) for label, cells in rows if cells]
    n_rows = max(1, len(rows))
    n_cols = max([len(c) for _, c in rows], default=1)
    fig, axes = plt.subplots(n_rows, n_cols, figsize=(2.3 * n_cols + 0.8, 2.3 * n_rows), dpi=100, squeeze=False)
    for i, (label, cells) in enumerate(rows):
        for j in range(n_cols):
            ax = axes[i, j]
            ax.set_xticks([])
            ax.set_yticks([])
            if j >= len(cells):
                ax.axis("off")
                continue
            c = cells[j]
            cfg = load_config(c["config"])
            x = np.asarray(c["x"])
            g, R = cfg.target_center, cfg.disc_radius
            d = cfg.dough_center
            lo = np.minimum([g[0] - R, g[2] - R], [d[0] - cfg.radius, d[2] - cfg.radius]) - 0.04
            hi = np.maximum([g[0] + R, g[2] + R], [d[0] + cfg.radius, d[2] + cfg.radius]) + 0.04
            ctr, half = (lo + hi) / 2, (hi - lo).max() / 2
            if np.isfinite(x).all():
                ax.scatter(x[:, 0], x[:, 2], c=x[:, 1], cmap="copper", vmin=0, vmax=0.12, s=1.5, linewidths=0)
            ax.add_patch(Circle((g[0], g[2]), R, fill=False, ec="red", lw=1.2))
            ax.add_patch(Circle((d[0], d[2]), cfg.radius, fill=False, ec="0.5", lw=0.8, ls="--"))
            ax.set_xlim(ctr[0] - half, ctr[0] + half)
            ax.set_ylim(ctr[1] - half, ctr[1] + half)
            ax.set_aspect("equal")
            score = c.get("score")
            ax.set_title(f"{cfg.name}: {score:.2f}" if score is not None and math.isfinite(score) else cfg.name,
                         fontsize=8)
            if j == 0:
                ax.set_ylabel(label, fontsize=9)
    fig.suptitle(f"final dough (top view, colour = height) vs target disc (red), preset {preset}", fontsize=9)
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    return _save(fig, path)


def learning_curves(curves: dict[str, dict[str, dict[str, list]]], path: str | Path,
                    titles: dict[str, str] | None = None) -> Path:
    """Training loss (top row, log scale) and validation score (bottom row) against step per method.

    ``curves``: ``{method: {seed: {"loss": [[step, loss], ...], "val": [[step, score], ...]}}}``."""
    plt = _plt()
    names = list(curves)
    cols = min(5, max(1, len(names)))
    blocks = math.ceil(len(names) / cols) if names else 1
    fig, axes = plt.subplots(2 * blocks, cols, figsize=(3.2 * cols, 2.6 * 2 * blocks), squeeze=False)
    for ax in axes.flat:
        ax.set_visible(False)
    for j, m in enumerate(names):
        b, c = divmod(j, cols)
        top, bottom = axes[2 * b][c], axes[2 * b + 1][c]
        top.set_visible(True)
        bottom.set_visible(True)
        for seed, c in sorted(curves[m].items()):
            if c.get("loss"):
                steps, loss = zip(*c["loss"], strict=True)
                top.plot(steps, loss, lw=1, label=f"seed {seed}")
            if c.get("val"):
                steps, val = zip(*c["val"], strict=True)
                bottom.plot(steps, val, marker="o", ms=3, lw=1)
        losses = [v for c in curves[m].values() for _, v in c.get("loss", []) if v is not None]
        if losses and min(losses) > 0:
            top.set_yscale("log")
        top.set_title((titles or {}).get(m, m), fontsize=8)
        top.tick_params(labelsize=6)
        bottom.tick_params(labelsize=6)
        bottom.set_xlabel("step", fontsize=7)
        if c == 0:
            top.set_ylabel("training loss", fontsize=7)
            bottom.set_ylabel("validation score\n(closed loop)", fontsize=7)
    fig.tight_layout()
    return _save(fig, path)


def budget_curves(curves: dict[str, Sequence[tuple[int, float, float, float]]], path: str | Path,
                  title: str = "held-out score vs demonstrations") -> Path:
    """Score against the number of demonstrations: ``curves`` = ``{label: [(n, mean, ci_lo, ci_hi)]}``, one
    line per learner with its 95 % confidence band."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 4.4), dpi=110)
    for label, pts in curves.items():
        n, mean, lo, hi = (np.array(v, dtype=float) for v in zip(*sorted(pts), strict=True))
        (line,) = ax.plot(n, mean, marker="o", label=label)
        ax.fill_between(n, lo, hi, color=line.get_color(), alpha=0.2, linewidth=0)
    ax.set_xticks(sorted({int(p[0]) for pts in curves.values() for p in pts}))
    ax.set_xlabel("demonstrations (episodes)")
    ax.set_ylabel("held-out normalized EMD (1 = target reached)")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


def _save(fig, path: str | Path) -> Path:
    plt = _plt()
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return path


def path_gap_figure(stats: dict[str, dict[str, Any]], path: str | Path, labels: dict[str, str] | None = None) -> Path:
    """The roller's distance from the expert's path against the step, one line per method, a panel per split
    (``stats``: :func:`doughlab.evaluation.rollout_stats.rollout_stats`); PNG at ``path``."""
    plt = _plt()
    splits = sorted({s for m in stats.values() for s, r in m.items() if "path_gap" in r}, reverse=True)
    fig, axes = plt.subplots(1, max(1, len(splits)), figsize=(5.2 * max(1, len(splits)), 3.8), squeeze=False,
                             sharey=True)
    kinds = list(dict.fromkeys(m.split("@")[0] for m in stats))  # one colour per learner, dashed in another setting
    for ax, split in zip(axes[0], splits, strict=False):
        for method, by_split in stats.items():
            r = by_split.get(split, {})
            if "path_gap" in r:
                ax.plot(r["path_gap"], "--" if "@" in method else "-", color=f"C{kinds.index(method.split('@')[0])}",
                        label=(labels or {}).get(method, method), linewidth=1.4)
        ax.set_title(f"{split} configurations")
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("roller's distance from the expert's")
    axes[0][-1].legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, path)
