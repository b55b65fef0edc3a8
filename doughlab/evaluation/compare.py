"""``doughlab compare``: two ``reproduce`` runs side by side, method by method, as paired differences.

The ablation workflow: rerun part of a study into a second run directory with one setting changed (``reproduce
--out B --set train_epochs=24 --set methods=bc``, reusing A's ``demos/``), then compare B with A. For every
method evaluated in both runs and each split, the (seed, configuration) episodes the two runs share are paired
and d = score(B) − score(A) is summarised with the study's bootstrap CI
(:func:`doughlab.evaluation.comparisons.paired_difference`: scores floored at −1, seeds then configurations
resampled). The settings that differ between the two runs' ``settings.json`` are listed beside the numbers, so
the result says what was changed. Reading a run directory never writes to it.

Either side may also be a *published* study (``doughlab publish``'s directory, e.g. ``docs/quick``): its
``per_config_scores.json`` holds every episode's score, so a new run can be paired with the committed study
after the original run directory is gone.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

import numpy as np

from doughlab.evaluation.comparisons import (
    comparisons,
    comparisons_markdown,
    interval_text,
    paired_difference,
    study_pairs,
    verdict,
)
from doughlab.evaluation.context import SPLITS, ReproduceError
from doughlab.evaluation.evaluate import load_evaluation, record_scores
from doughlab.evaluation.methods import SEEDLESS
from doughlab.evaluation.settings import with_defaults
from doughlab.evaluation.stats import floored
from doughlab.io import read_json

_SEED_DIR = re.compile(r"seed(\d+)$")


def load_run(run: str | Path, methods: list[str] | None = None) -> dict[str, dict[str, dict[int, list[dict]]]]:
    """``{method: {split: {seed: records}}}`` of the finished evaluations under ``run/eval/`` (an evaluation
    without its ``summary.json`` is unfinished and left out); ``methods``: only these."""
    root = Path(run)
    if not (root / "eval").is_dir() and (root / "per_config_scores.json").is_file():
        return _load_published(root, methods)
    if not (root / "settings.json").is_file() or not (root / "eval").is_dir():
        raise ReproduceError(f"{root} is neither a reproduce run directory (settings.json and eval/ expected) "
                             f"nor a published study (per_config_scores.json)")
    data: dict[str, dict[str, dict[int, list[dict]]]] = {}
    for mdir in sorted(p for p in (root / "eval").iterdir() if p.is_dir()):
        if methods is not None and mdir.name not in methods:
            continue
        per_split: dict[str, dict[int, list[dict]]] = {s: {} for s in SPLITS}
        for sdir in sorted(mdir.iterdir()):
            m = _SEED_DIR.match(sdir.name)
            if not m:
                continue
            for split in SPLITS:
                records, summary = load_evaluation(sdir / split)
                if summary is not None and records:
                    per_split[split][int(m.group(1))] = records
        if any(per_split.values()):
            data[mdir.name] = per_split
    return data


def _load_published(root: Path, methods: list[str] | None) -> dict[str, dict[str, dict[int, list[dict]]]]:
    """:func:`load_run`'s form from a published study's ``per_config_scores.json``
    (``{method: {split: {seed: {config: score}}}}``)."""
    scores = read_json(root / "per_config_scores.json")
    if not isinstance(scores, dict):
        raise ReproduceError(f"{root / 'per_config_scores.json'}: not a mapping of method → split → seed → scores")
    try:
        return {m: {split: {int(sd): [{"config": c, "score": v} for c, v in per_config.items()]
                            for sd, per_config in scores[m].get(split, {}).items()} for split in SPLITS}
                for m in scores if methods is None or m in methods}
    except (AttributeError, TypeError, ValueError) as err:
        raise ReproduceError(f"{root / 'per_config_scores.json'}: malformed ({err})") from None


def settings_diff(a: str | Path, b: str | Path) -> dict[str, list[Any]] | None:
    """``{field: [value in a, value in b]}`` for every reproduce setting that differs between the two runs; None
    when a side has no ``settings.json`` (a study published before it was kept): the difference is unknown."""
    sa = (read_json(Path(a) / "settings.json", default={}) or {}).get("settings")
    sb = (read_json(Path(b) / "settings.json", default={}) or {}).get("settings")
    if not sa or not sb:
        return None
    sa, sb = with_defaults(sa), with_defaults(sb)  # a setting a run predates: its default
    return {k: [sa.get(k), sb.get(k)] for k in sorted(set(sa) | set(sb)) if sa.get(k) != sb.get(k)}


def _mean(per_seed: dict[int, list[dict]], configs: set[str]) -> float:
    s = floored(record_scores([r for recs in per_seed.values() for r in recs if r["config"] in configs]))
    return float(np.nanmean(s)) if np.isfinite(s).any() else math.nan


def compare_runs(a: str | Path, b: str | Path, methods: list[str] | None = None) -> dict[str, Any]:
    """Paired differences B − A for every method evaluated in both runs (or ``methods``), both splits.

    Returns ``{"a", "b", "settings_differ", "rows"}``; each row: ``method``, ``split``, ``a_mean`` and ``b_mean``
    (over the shared episodes), ``mean`` (of B − A), ``ci95``, ``n`` (pairs), ``seeds``, ``configs``, ``resolved``.
    """
    da, db = load_run(a), load_run(b)
    shared = [m for m in da if m in db and (methods is None or m in methods)]
    if methods is not None:
        missing = [m for m in methods if m not in shared]
        if missing:
            raise ReproduceError(f"not evaluated in both runs: {', '.join(missing)} (in {a}: {sorted(da)}; "
                                 f"in {b}: {sorted(db)})")
    if not shared:
        raise ReproduceError(f"{a} and {b} have no finished evaluation of a common method")
    rows = []
    for m in shared:
        for split in SPLITS:
            seeds = sorted(set(da[m][split]) & set(db[m][split]))  # a seed is paired with the same seed only
            pair = {"B": {split: {sd: db[m][split][sd] for sd in seeds}},
                    "A": {split: {sd: da[m][split][sd] for sd in seeds}}}
            d = paired_difference(pair, "B", "A", split) if seeds else None
            if d is None:
                continue
            configs = ({r["config"] for sd in seeds for r in db[m][split][sd]}
                       & {r["config"] for sd in seeds for r in da[m][split][sd]})
            rows.append({"method": m, "split": split, "a_mean": _mean(pair["A"][split], configs),
                         "b_mean": _mean(pair["B"][split], configs),
                         **{k: d[k] for k in ("mean", "ci95", "n", "seeds", "configs", "resolved", "ci95_seeds",
                                              "resolved_seeds")}})
    return {"a": str(a), "b": str(b), "settings_differ": settings_diff(a, b), "rows": rows}


def study_comparisons(run: str | Path, methods: list[str] | None = None) -> tuple[dict[str, Any], str]:
    """One run's (or published study's) own paired differences, :func:`doughlab.evaluation.comparisons.study_pairs`
    (only pairs of ``methods`` when given), recomputed from its episode scores: ``({"study", "rows"}, markdown)``."""
    data = load_run(run)
    pairs = [(a, b) for a, b in study_pairs(list(data)) if methods is None or (a in methods and b in methods)]
    if not pairs:
        raise ReproduceError(f"{run}: no pair of the study's rows to compare among {sorted(data)}")
    rows = comparisons(data, pairs)
    return {"study": str(run), "rows": rows}, f"Study `{run}`: A − B.\n\n" + comparisons_markdown(rows, {})


def compare_markdown(result: dict[str, Any]) -> str:
    """The comparison as a markdown table, with the settings that differ above it."""
    lines = [f"A = `{result['a']}`, B = `{result['b']}`.", ""]
    diff = result["settings_differ"]
    if diff is None:
        lines.append("Settings that differ: unknown (a side has no settings.json).")
    else:
        lines.append("Settings that differ: " + ("; ".join(f"`{k}` {va!r} → {vb!r}" for k, (va, vb) in diff.items())
                                                 if diff else "none") + ".")
    lines += ["", "| method | split | A | B | B − A [95 % CI] | pairs | CI excludes 0 | over seeds (t) | "
              "t excludes 0 |", "|---|---|---|---|---|---|---|---|---|"]
    for r in result["rows"]:
        lines.append(f"| {r['method']} | {r['split']} | {r['a_mean']:.3f} | {r['b_mean']:.3f} | "
                     f"{r['mean']:+.3f} {interval_text(r['ci95'], 3)} | {r['n']} | {verdict(r, '', 'B', 'A')} | "
                     f"{interval_text(r.get('ci95_seeds'), 3)} | {verdict(r, '_seeds', 'B', 'A')} |")
    seeds = min((r["seeds"] for r in result["rows"] if r["method"] not in SEEDLESS), default=0)
    if seeds and seeds < 3:
        lines += ["", f"With {seeds} seed(s) paired the bootstrap CI leaves out {'all' if seeds == 1 else 'most'} of "
                  "the run-to-run spread: where nothing changed it excludes 0 far more often than 5 % of the time "
                  "(`doughlab calibrate` measures how often on a study's own scores)."]
    return "\n".join(lines) + "\n"
