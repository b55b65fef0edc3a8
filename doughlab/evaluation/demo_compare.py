"""``doughlab demos compare``: the experts of two demonstration stores, episode by episode.

Two stores made on the same configurations with other expert settings (``reproduce --set expert_iterations=40``
against the preset's, ``demos generate --iterations N``) hold pairs of episodes with the same configuration and
sampling seed. For every such pair d = expert score(B) − expert score(A); the mean of d gets the study's
bootstrap CI (:func:`~doughlab.evaluation.stats.bootstrap_ci`, the pairs resampled) and a Student-t interval over
the pairs. Beside it: the expert settings that differ (the stores' ``settings`` attribute), each store's optimiser
seconds per demonstration (the episodes' ``optimize_seconds``, one core each) and its mean best-score-so-far curve
over the iterations at which every episode was scored (the episodes' ``score_curve``). Reading never writes.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from doughlab.data import DatasetError, DemoStore, config_name
from doughlab.evaluation.stats import bootstrap_ci, seed_t_interval


def _episodes(path: str | Path) -> tuple[dict[tuple[str, int], dict[str, Any]], dict[str, Any]]:
    """``{(configuration, seed): meta}`` of a store's episodes with an expert score, and the store's attributes."""
    with DemoStore(path, mode="r") as store:  # a missing or corrupt store: DatasetError naming it
        metas = [store.meta(i) for i in range(store.n_episodes)]
        attrs = store.attrs
    out = {}
    for m in metas:
        if m.get("expert_score") is not None:
            out.setdefault((config_name(m), int(m.get("seed", 0))), m)
    return out, attrs


def best_so_far_curve(metas: list[dict[str, Any]]) -> list[list[float]]:
    """``[[iteration, mean best score so far]]`` over the iterations at which every episode was scored."""
    curves = []
    for m in metas:
        best, curve = -np.inf, {}
        for it, score in sorted((int(it), float(s)) for it, s in m.get("score_curve") or []):
            best = curve[it] = max(best, score)  # the episode's best over all its scorings up to ``it``
        curves.append(curve)
    if not curves or not all(curves):
        return []
    its = sorted(set.intersection(*(set(c) for c in curves)))
    return [[it, float(np.mean([c[it] for c in curves]))] for it in its]


def compare_demo_stores(a: str | Path, b: str | Path) -> dict[str, Any]:
    """The paired comparison of stores ``a`` and ``b`` (module docstring) as plain JSON."""
    ea, attrs_a = _episodes(a)
    eb, attrs_b = _episodes(b)
    keys = sorted(set(ea) & set(eb))
    if not keys:
        raise DatasetError(f"{a} and {b} share no episode (same configuration and seed): nothing to pair")
    sa = np.array([ea[k]["expert_score"] for k in keys], dtype=float)
    sb = np.array([eb[k]["expert_score"] for k in keys], dtype=float)
    d = sb - sa
    lo, hi = bootstrap_ci(d[None, :])
    t = seed_t_interval(d[:, None]) if len(d) > 1 else None  # one "seed" per pair: the t-interval over pairs
    set_a, set_b = attrs_a.get("settings") or {}, attrs_b.get("settings") or {}
    differ = {k: [set_a.get(k), set_b.get(k)] for k in sorted(set(set_a) | set(set_b)) if set_a.get(k) != set_b.get(k)}

    def seconds(metas: list[dict[str, Any]]) -> float | None:
        s = [m["optimize_seconds"] for m in metas if m.get("optimize_seconds") is not None]
        return float(np.mean(s)) if s else None

    side = {}
    for name, eps, scores in (("a", ea, sa), ("b", eb, sb)):
        metas = [eps[k] for k in keys]
        side[name] = {"store": str(a if name == "a" else b), "episodes": len(eps), "mean": float(scores.mean()),
                      "std": float(scores.std(ddof=1)) if len(scores) > 1 else 0.0,
                      "optimize_seconds_per_demo": seconds(metas), "best_so_far_curve": best_so_far_curve(metas)}
    return {"a": side["a"], "b": side["b"], "pairs": len(keys), "settings_differ": differ,
            "difference": {"mean": float(d.mean()), "ci95": [lo, hi], "ci95_t": None if t is None else list(t),
                           "resolved": bool(lo > 0 or hi < 0), "b_higher_fraction": float(np.mean(d > 0))},
            "per_episode": [{"config": k[0], "seed": k[1], "a": float(x), "b": float(y)}
                            for k, x, y in zip(keys, sa, sb, strict=True)]}


def demo_compare_markdown(r: dict[str, Any]) -> str:
    """The comparison as a short markdown report."""
    a, b, d = r["a"], r["b"], r["difference"]
    differ = "; ".join(f"`{k}` {v[0]} → {v[1]}" for k, v in r["settings_differ"].items()) or "none"
    t = d["ci95_t"]
    lines = [f"A = `{a['store']}`, B = `{b['store']}`; expert settings that differ: {differ}.", "",
             "| | A | B | B − A [95 % bootstrap CI] | t-interval | pairs | B higher in |",
             "|---|---|---|---|---|---|---|",
             f"| expert score | {a['mean']:.3f} ± {a['std']:.3f} | {b['mean']:.3f} ± {b['std']:.3f} | "
             f"{d['mean']:+.3f} [{d['ci95'][0]:+.3f}, {d['ci95'][1]:+.3f}] | "
             + ("–" if t is None else f"[{t[0]:+.3f}, {t[1]:+.3f}]")
             + f" | {r['pairs']} | {100 * d['b_higher_fraction']:.0f} % |"]
    sec = [x["optimize_seconds_per_demo"] for x in (a, b)]
    if None not in sec:
        lines += ["", f"Optimiser seconds per demonstration (one core each): A {sec[0]:.1f}, B {sec[1]:.1f} "
                      f"({sec[1] / sec[0]:.2f}×)."]
    for name, x in (("A", a), ("B", b)):
        if x["best_so_far_curve"]:
            its = " · ".join(f"{it}: {v:.3f}" for it, v in x["best_so_far_curve"])
            lines += ["", f"{name}'s mean best score so far, by iteration: {its}."]
    return "\n".join(lines) + "\n"
