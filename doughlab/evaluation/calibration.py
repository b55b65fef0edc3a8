"""``doughlab calibrate``: how far a study's confidence intervals can be trusted at a number of seeds.

A paired difference between two training runs of the same method (nothing changed but the seed) should be
"resolved" — its 95 % CI excluding 0 — in 5 % of comparisons. Whether the study's two-level bootstrap
(:func:`doughlab.evaluation.stats.bootstrap_ci`) does that depends on how much of a run's score is the run
itself: a training seed moves the mean over all configurations (σ_run) as well as each configuration
(σ_cell), and with few seeds the bootstrap cannot see σ_run. Three measurements, from a study's own scores:

1. **Variance components** per method and split, from the (seeds, configs) array of floored scores by a
   two-way analysis of variance without replication (method of moments): σ²_cell = the residual mean
   square, σ²_run = max(0, (MS_seed − σ²_cell) / configs).
2. **Seed-pair nulls**: every pair of seeds of a method compared as two one-seed runs, paired by
   configuration with the study's bootstrap (:func:`doughlab.evaluation.comparisons.paired_difference`).
   Nothing differs but the seed, so each resolved pair is a false positive.
3. **Simulated nulls and power**: paired differences d[s, c] = effect + √2·σ_run·u_s + √2·σ_cell·e_sc
   (u, e ~ N(0, 1); the √2 because both sides are runs) at the pooled components (the root mean square over
   rows) and at the largest σ_run's row, for each number of seeds; the share of intervals that exclude 0,
   for the bootstrap (the same resampling as the study's, vectorised over resamples) and for Student's t over
   the per-seed means (:func:`doughlab.evaluation.stats.seed_t_interval`).
"""

from __future__ import annotations

import itertools
import math
from pathlib import Path
from typing import Any

import numpy as np

from doughlab.evaluation.compare import load_run
from doughlab.evaluation.comparisons import paired_difference
from doughlab.evaluation.context import SPLITS, ReproduceError
from doughlab.evaluation.stats import CI_LEVEL, N_BOOTSTRAP, floored, score_matrix, seed_t_interval


def variance_components(scores: np.ndarray) -> dict[str, Any] | None:
    """σ_run and σ_cell of a (seeds, configs) score array (configurations with a NaN left out); None with
    fewer than 2 seeds or 2 configurations."""
    x = np.asarray(scores, dtype=float)
    x = x[:, np.isfinite(x).all(axis=0)]
    n_s, n_c = x.shape
    if n_s < 2 or n_c < 2:
        return None
    resid = x - x.mean(1, keepdims=True) - x.mean(0, keepdims=True) + x.mean()
    s2_cell = float((resid**2).sum() / ((n_s - 1) * (n_c - 1)))
    ms_seed = float(n_c * ((x.mean(1) - x.mean()) ** 2).sum() / (n_s - 1))
    return {"sd_run": math.sqrt(max(0.0, (ms_seed - s2_cell) / n_c)), "sd_cell": math.sqrt(s2_cell),
            "seeds": int(n_s), "configs": int(n_c)}


def seed_pair_nulls(per_seed: dict[int, list[dict]], split: str) -> list[dict[str, Any]]:
    """Every pair of seeds (a < b) of one method and split as two one-seed runs: d = score(b) − score(a) per
    configuration, with the study's bootstrap CI (over configurations)."""
    out = []
    for a, b in itertools.combinations(sorted(per_seed), 2):
        d = paired_difference({"b": {split: {0: per_seed[b]}}, "a": {split: {0: per_seed[a]}}}, "b", "a", split)
        if d is not None:
            out.append({"seeds": [a, b], "mean": d["mean"], "ci95": d["ci95"], "resolved": d["resolved"]})
    return out


def _bootstrap_excludes_zero(d: np.ndarray, rng: np.random.Generator, n_boot: int) -> np.ndarray:
    """For ``d (sims, seeds, configs)``: whether the two-level bootstrap's 95 % percentile CI excludes 0."""
    sims, n_s, n_c = d.shape
    out = np.empty(sims, dtype=bool)
    a = (1 - CI_LEVEL) / 2
    for i in range(sims):
        rows = rng.integers(n_s, size=(n_boot, n_s))
        cols = rng.integers(n_c, size=(n_boot, n_c))
        means = d[i][rows[:, :, None], cols[:, None, :]].mean(axis=(1, 2))
        lo, hi = np.quantile(means, [a, 1 - a])
        out[i] = lo > 0 or hi < 0
    return out


def _t_excludes_zero(d: np.ndarray) -> np.ndarray:
    out = np.empty(d.shape[0], dtype=bool)
    for i in range(d.shape[0]):
        t = seed_t_interval(d[i])
        out[i] = t is not None and (t[0] > 0 or t[1] < 0)
    return out


def simulate(sd_run: float, sd_cell: float, seeds: list[int], configs: int, effect: float, sims: int,
             rng: np.random.Generator, n_boot: int = N_BOOTSTRAP) -> list[dict[str, Any]]:
    """Share of paired-difference intervals that exclude 0 at ``effect`` = 0 (false positives) and at
    ``effect`` (power), per number of seeds; ``t_over_seeds`` is None for one seed."""
    rows = []
    for n_s in seeds:
        rate: dict[str, dict[str, float | None]] = {"bootstrap": {}, "t_over_seeds": {}}
        for name, shift in (("null", 0.0), ("effect", effect)):
            d = (shift + math.sqrt(2) * sd_run * rng.standard_normal((sims, n_s, 1))
                 + math.sqrt(2) * sd_cell * rng.standard_normal((sims, n_s, configs)))
            rate["bootstrap"][name] = float(_bootstrap_excludes_zero(d, rng, n_boot).mean())
            rate["t_over_seeds"][name] = float(_t_excludes_zero(d).mean()) if n_s > 1 else None
        rows.append({"seeds": n_s, **rate})
    return rows


def calibrate(study: str | Path, seeds: tuple[int, ...] = (1, 2, 3, 5, 10), effect: float = 0.15, sims: int = 400,
              seed: int = 0, n_boot: int = N_BOOTSTRAP) -> dict[str, Any]:
    """The three measurements of the module docstring for a reproduce run or a published study."""
    if sims < 1 or not seeds or min(seeds) < 1 or not math.isfinite(effect):
        raise ReproduceError(f"calibrate needs sims ≥ 1, seed counts ≥ 1 and a finite effect (got sims={sims}, "
                             f"seeds={list(seeds)}, effect={effect})")
    data = load_run(study)
    rows, nulls = [], []
    for method, per_split in data.items():
        for split in SPLITS:
            per_seed = per_split.get(split) or {}
            if len(per_seed) < 2:  # a seedless row (expert, scripted) or one seed: no run-to-run spread to see
                continue
            configs = sorted(set.intersection(*({r["config"] for r in recs} for recs in per_seed.values())))
            comp = variance_components(floored(score_matrix(per_seed, configs)))
            if comp is None:
                continue
            pairs = seed_pair_nulls(per_seed, split)
            rows.append({"method": method, "split": split, **comp,
                         "seed_pairs": len(pairs), "seed_pairs_resolved": sum(p["resolved"] for p in pairs)})
            nulls += [{"method": method, "split": split, **p} for p in pairs]
    if not rows:
        raise ReproduceError(f"{study}: no method with 2 or more seeds evaluated: nothing to calibrate against")
    pooled = {"sd_run": math.sqrt(float(np.mean([r["sd_run"] ** 2 for r in rows]))),
              "sd_cell": math.sqrt(float(np.mean([r["sd_cell"] ** 2 for r in rows])))}
    worst = max(rows, key=lambda r: r["sd_run"])
    configs = int(round(float(np.median([r["configs"] for r in rows]))))
    rng = np.random.default_rng(seed)
    cases = {"pooled": pooled, "largest_sd_run": {"sd_run": worst["sd_run"], "sd_cell": worst["sd_cell"],
                                                  "method": worst["method"], "split": worst["split"]}}
    sim = {name: {**c, "rates": simulate(c["sd_run"], c["sd_cell"], list(seeds), configs, effect, sims, rng, n_boot)}
           for name, c in cases.items()}
    n_null = len(nulls)
    return {"study": str(study), "components": rows, "seed_pair_nulls": nulls,
            "seed_pair_false_positive_rate": (sum(p["resolved"] for p in nulls) / n_null) if n_null else None,
            "simulation": {"configs": configs, "effect": effect, "sims": sims, "seed": seed, "n_boot": n_boot,
                           "level": CI_LEVEL, **sim}}


def _rate(v: float | None) -> str:
    return "–" if v is None else f"{v:.2f}"


def calibration_markdown(result: dict[str, Any]) -> str:
    """The components, the seed-pair nulls and the simulated rates as markdown."""
    lines = [f"Study `{result['study']}`: σ_run (a training run's shift of the mean over configurations) and σ_cell "
             "(run × configuration), floored scores.", "",
             "| method | split | seeds | configs | σ_run | σ_cell | one-seed pairs resolved |",
             "|---|---|---|---|---|---|---|"]
    for r in result["components"]:
        lines.append(f"| {r['method']} | {r['split']} | {r['seeds']} | {r['configs']} | {r['sd_run']:.3f} | "
                     f"{r['sd_cell']:.3f} | {r['seed_pairs_resolved']} of {r['seed_pairs']} |")
    fp = result["seed_pair_false_positive_rate"]
    lines += ["", f"Seed-pair nulls (two seeds of one method as two one-seed runs, the study's bootstrap): "
              f"{_rate(fp)} of {len(result['seed_pair_nulls'])} comparisons resolved (nominal 0.05).", ""]
    s = result["simulation"]
    for name, case in ((k, v) for k, v in s.items() if isinstance(v, dict) and "rates" in v):
        where = f" ({case['method']}, {case['split']})" if "method" in case else ""
        lines += [f"Simulated, {name.replace('_', ' ')}{where}: σ_run {case['sd_run']:.3f}, σ_cell "
                  f"{case['sd_cell']:.3f}, {s['configs']} configurations, {s['sims']} simulations; share of 95 % "
                  f"intervals that exclude 0:", "",
                  f"| seeds | bootstrap, no effect | t over seeds, no effect | bootstrap, effect {s['effect']:+.2f} | "
                  f"t over seeds, effect {s['effect']:+.2f} |", "|---|---|---|---|---|"]
        for r in case["rates"]:
            lines.append(f"| {r['seeds']} | {_rate(r['bootstrap']['null'])} | {_rate(r['t_over_seeds']['null'])} | "
                         f"{_rate(r['bootstrap']['effect'])} | {_rate(r['t_over_seeds']['effect'])} |")
        lines.append("")
    return "\n".join(lines)
