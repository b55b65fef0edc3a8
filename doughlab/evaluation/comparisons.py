"""Paired differences between the study's rows, with bootstrap confidence intervals.

Two methods evaluated on the same configurations with the same seeds are compared episode by episode:
d = score(A) − score(B) per (seed, configuration), both floored at −1 as in the table, and the 95 % CI of
the mean of d comes from the same two-level bootstrap as the table's (:func:`doughlab.evaluation.stats.
bootstrap_ci`). Pairing removes the spread over configurations that both methods share, so a paired CI
resolves differences the two rows' own CIs overlap on. A seedless row (the expert, the scripted warm start)
is paired with every seed of the other. ``resolved`` is True where the CI excludes 0.

Each row also carries ``ci95_seeds``, Student's t over the per-seed mean differences (df = seeds − 1; None with
one seed) and ``resolved_seeds``: a training seed as the unit, so it holds however few seeds there are. At
``quick`` the bootstrap's false-positive rate was measured at 0.08–0.12 with 3 seeds and 0.10–0.44 with 1–2,
against its nominal 0.05 (``doughlab calibrate``, README "How far the CIs can be trusted"); a difference both
intervals resolve is the safer claim.

The pairs (:func:`study_pairs`): the paper's ordering (IBC-Langevin > IBC-DFO > explicit BC) in each setting,
diffusion against BC and IBC-Langevin, every learner's setting against the paper's single frame, and every
learner against the scripted warm start it has to beat and the expert it imitates (on the training split, the
demonstrated configurations where the expert is evaluated).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from doughlab.evaluation.stats import bootstrap_ci, floored, score_matrix, seed_t_interval

LEARNERS = ("bc", "bc-gaussian", "ibc-dfo", "ibc-langevin", "diffusion")
PAPER_ORDER = (("ibc-langevin", "ibc-dfo"), ("ibc-dfo", "bc"), ("ibc-langevin", "bc"))


def study_pairs(methods: list[str], suffix: str = "@single-frame") -> list[tuple[str, str]]:
    """(A, B) pairs of the rows present in ``methods``: A − B is reported."""
    pairs: list[tuple[str, str]] = []
    for tail in ("", suffix):
        pairs += [(a + tail, b + tail) for a, b in PAPER_ORDER]
        pairs += [("diffusion" + tail, "bc" + tail), ("diffusion" + tail, "ibc-langevin" + tail)]
    pairs += [(m, m + suffix) for m in LEARNERS]
    pairs += [(m + tail, "scripted") for tail in ("", suffix) for m in LEARNERS]
    pairs += [(m + tail, "expert") for tail in ("", suffix) for m in LEARNERS]
    return [(a, b) for a, b in pairs if a in methods and b in methods]


def _matrix(per_seed: dict[int, list[dict]], configs: list[str]) -> dict[int, np.ndarray]:
    return {sd: floored(score_matrix({sd: recs}, configs))[0] for sd, recs in per_seed.items()}


ROUNDING = 1e-12
"""Paired differences smaller than this are float rounding (two evaluations of the same weights and plan summed
in another order), counted as ties: otherwise a t over identical scores resolves a 1e-17 "difference"."""


def paired_difference(data: dict[str, Any], a: str, b: str, split: str) -> dict[str, Any] | None:
    """Mean and 95 % CI of score(a) − score(b) over shared (seed, configuration) pairs of ``split`` (differences
    below :data:`ROUNDING` counted as 0); None when the two rows share no configuration."""
    sa, sb = data[a][split], data[b][split]
    configs = sorted({r["config"] for recs in sa.values() for r in recs}
                     & {r["config"] for recs in sb.values() for r in recs})
    if not configs:
        return None
    ma, mb = _matrix(sa, configs), _matrix(sb, configs)
    if len(ma) == 1 or len(mb) == 1:  # a seedless row pairs with every seed of the other
        one, many = (ma, mb) if len(ma) == 1 else (mb, ma)
        base = next(iter(one.values()))
        rows = [(base, m) if one is ma else (m, base) for m in many.values()]
    else:
        rows = [(ma[sd], mb[sd]) for sd in sorted(set(ma) & set(mb))]
    if not rows:
        return None
    d = np.stack([x - y for x, y in rows])
    d = np.where(np.abs(d) < ROUNDING, 0.0, d)  # NaN stays NaN
    ok = d[np.isfinite(d)]
    if len(ok) == 0:
        return None
    lo, hi = bootstrap_ci(d)
    t = seed_t_interval(d)
    return {"a": a, "b": b, "split": split, "mean": float(ok.mean()), "ci95": [lo, hi], "n": int(len(ok)),
            "seeds": len(rows), "configs": len(configs), "resolved": bool(lo > 0 or hi < 0),
            "ci95_seeds": None if t is None else list(t),
            "resolved_seeds": None if t is None else bool(t[0] > 0 or t[1] < 0)}


def comparisons(data: dict[str, Any], pairs: list[tuple[str, str]] | None = None) -> list[dict[str, Any]]:
    """:func:`paired_difference` for every pair (default :func:`study_pairs`) and both splits."""
    pairs = study_pairs(list(data)) if pairs is None else pairs
    out = []
    for a, b in pairs:
        for split in ("heldout", "train"):
            if a in data and b in data:
                d = paired_difference(data, a, b, split)
                if d is not None:
                    out.append(d)
    return out


def verdict(row: dict[str, Any], key: str = "", a: str = "A", b: str = "B") -> str:
    """"yes: A > B" / "yes: A < B" where the CI excludes 0, else "no"; ``key="_seeds"``: the t interval over seeds
    ("–" where the row has none: one seed)."""
    ci = row.get("ci95" + key)
    if ci is None:
        return "–"
    if not row["resolved" + key]:
        return "no"
    return f"yes: {a} > {b}" if ci[0] > 0 else f"yes: {a} < {b}"


def interval_text(ci: list[float] | None, digits: int = 2) -> str:
    """``[lo, hi]`` with signs, "[–]" for a NaN interval, "–" for none."""
    if ci is None:
        return "–"
    lo, hi = ci
    return f"[{lo:+.{digits}f}, {hi:+.{digits}f}]" if math.isfinite(lo) else "[–]"


def comparisons_markdown(rows: list[dict[str, Any]], labels: dict[str, str]) -> str:
    """A table of the paired differences (A − B, mean [95 % CI], resolved or not, by the bootstrap and by the
    t interval over seeds)."""
    if not rows:
        return ""
    lines = ["| A − B | split | mean difference [95 % CI] | pairs | CI excludes 0 | over seeds (t) | t excludes 0 |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {labels.get(r['a'], r['a'])} − {labels.get(r['b'], r['b'])} | {r['split']} | "
                     f"{r['mean']:+.2f} {interval_text(r['ci95'])} | {r['n']} | {verdict(r)} | "
                     f"{interval_text(r.get('ci95_seeds'))} | {verdict(r, '_seeds')} |")
    return "\n".join(lines) + "\n"
