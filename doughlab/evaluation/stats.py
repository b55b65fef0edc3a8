"""Aggregation of per-configuration scores over configurations and seeds, with confidence intervals.

Scores are floored at :data:`SCORE_FLOOR` = −1 before averaging: the normalised EMD is unbounded below (a
final dough ``k`` times farther from the target than the initial one scores 1 − k), and a policy that flings
the dough into the domain's walls (seen with under-trained policies at the coarse ``tiny`` resolution,
scores down to −7) would otherwise dominate a mean over 10 configurations. The floor counts such an
episode as "twice as far as at the start"; the raw mean is reported too (``mean_raw``) with the number of
floored episodes (``n_floored``). Per-configuration records always keep the raw score.

For one method and split, ``scores`` is a (seeds, configs) array (NaN for a failed episode, left out).
Reported: the mean and standard deviation over all (seed, configuration) scores pooled (the paper's
"mean ± std") and a 95 % confidence interval of the mean from a two-level bootstrap (resample
seeds, then configurations, with replacement; 2,000 resamples, seeded), so it covers both the spread over
configurations and over training seeds. With one seed it is the bootstrap over configurations. Also the
standard deviation of the per-seed means (``seed_std``, 0 with one seed).

:func:`seed_t_interval` is the other interval a difference is read with: Student's t over the per-seed means
(df = seeds − 1), the training seed as the unit. With 1–2 seeds the bootstrap cannot see the run-to-run spread
(one seed: none of it) and resolves differences that are not there; the t interval covers it at any number of
seeds, at the price of width (``doughlab calibrate`` measures both on a study's own scores).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from scipy.stats import t as student_t

N_BOOTSTRAP = 2000
CI_LEVEL = 0.95
SCORE_FLOOR = -1.0


def floored(scores: np.ndarray) -> np.ndarray:
    """Scores with values below :data:`SCORE_FLOOR` raised to it (NaN kept)."""
    s = np.asarray(scores, dtype=float)
    return np.where(np.isfinite(s), np.maximum(s, SCORE_FLOOR), s)


def bootstrap_ci(scores: np.ndarray, n_boot: int = N_BOOTSTRAP, level: float = CI_LEVEL, seed: int = 0
                 ) -> tuple[float, float]:
    """Percentile CI of the mean of a (seeds, configs) array by resampling seeds, then configurations."""
    s = np.atleast_2d(np.asarray(scores, dtype=float))
    if not np.isfinite(s).any():
        return (math.nan, math.nan)
    rng = np.random.default_rng(seed)
    n_s, n_c = s.shape
    means = np.empty(n_boot)
    for b in range(n_boot):
        rows = s[rng.integers(n_s, size=n_s)]
        cols = rng.integers(n_c, size=n_c)
        means[b] = np.nanmean(rows[:, cols]) if np.isfinite(rows[:, cols]).any() else np.nan
    means = means[np.isfinite(means)]
    a = (1 - level) / 2
    return (float(np.quantile(means, a)), float(np.quantile(means, 1 - a)))


def seed_t_interval(scores: np.ndarray, level: float = CI_LEVEL) -> tuple[float, float] | None:
    """Student-t interval of the mean of the per-seed means of a (seeds, configs) array (NaN left out of each
    seed's mean), df = seeds − 1; None with fewer than 2 seeds that have a finite score."""
    s = np.atleast_2d(np.asarray(scores, dtype=float))
    means = np.array([np.nanmean(r) for r in s if np.isfinite(r).any()])
    if len(means) < 2:
        return None
    half = float(student_t.ppf(0.5 + level / 2, len(means) - 1)) * float(means.std(ddof=1)) / math.sqrt(len(means))
    centre = float(means.mean())
    return (centre - half, centre + half)


def aggregate(scores: np.ndarray) -> dict[str, Any]:
    """``mean``, ``std``, ``ci95`` [lo, hi] (of the floored scores), ``mean_raw``, ``n`` (finite scores),
    ``n_floored``, ``n_failed``, ``seed_std``, ``seeds``, ``configs`` of a (seeds, configs) score array."""
    raw = np.atleast_2d(np.asarray(scores, dtype=float))
    s = floored(raw)
    ok = s[np.isfinite(s)]
    if len(ok) == 0:
        return {"mean": math.nan, "std": math.nan, "ci95": [math.nan, math.nan], "mean_raw": math.nan, "n": 0,
                "n_floored": 0, "n_failed": int(s.size), "seed_std": math.nan, "seeds": int(s.shape[0]),
                "configs": int(s.shape[1])}
    per_seed = np.array([np.nanmean(r) for r in s if np.isfinite(r).any()])
    lo, hi = bootstrap_ci(s)
    ok_raw = raw[np.isfinite(raw)]
    return {"mean": float(ok.mean()), "std": float(ok.std()), "ci95": [lo, hi], "mean_raw": float(ok_raw.mean()),
            "n": int(len(ok)), "n_floored": int((ok_raw < SCORE_FLOOR).sum()), "n_failed": int(s.size - len(ok)),
            "seed_std": float(per_seed.std()) if len(per_seed) > 1 else 0.0, "seeds": int(s.shape[0]),
            "configs": int(s.shape[1])}


def score_matrix(per_seed_records: dict[int, list[dict]], configs: list[str]) -> np.ndarray:
    """(seeds, configs) array of scores from ``{seed: records}`` (missing or failed: NaN)."""
    seeds = sorted(per_seed_records)
    m = np.full((len(seeds), len(configs)), np.nan)
    col = {c: j for j, c in enumerate(configs)}
    for i, sd in enumerate(seeds):
        for r in per_seed_records[sd]:
            j = col.get(r["config"])
            if j is not None and r.get("score") is not None:
                m[i, j] = float(r["score"])
    return m
