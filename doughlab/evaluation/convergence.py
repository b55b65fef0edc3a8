"""Did the imitation budget suffice? Each training run read from its learning curve.

A run (``training_logs.json``'s ``{"val": [[step, score]], "best": {"step": …}, "steps": n, "budget_steps": N}``)
is classified by

- ``stopped_by``: ``"plateau"`` when it ended before its budget (the plateau rule), else ``"budget"``;
- ``best_at_end``: its kept checkpoint is within one validation interval of the run's end (the last validation,
  or the one before a short final interval) — on a run that used its whole budget, the score was still rising
  when the budget ran out (*budget-bound*: more training might have helped);
- ``best_at_first``: its kept checkpoint is its first validation (the score never beat the barely trained
  model: the choice rests on the validation configurations' noise);
- ``best_fraction``: the kept checkpoint's step over the run's steps;
- ``max_swing``: the largest change of the validation score between two successive validations (None with one):
  how far apart checkpoints a few hundred steps apart roll — the noise the checkpoint choice works against;
- ``val_score``: the validation score it was kept for, and (:func:`add_evaluated_scores`) its evaluated
  ``heldout_mean`` / ``train_mean``: the best of ~10 noisy validations overstates the model (``val_optimism``).

:func:`convergence` sums them per method; :func:`convergence_markdown` is the table of ``results.md``;
:func:`study_convergence` reads a study directory (a ``reproduce`` run or a published one; ``doughlab
convergence``).
"""

from __future__ import annotations

from collections.abc import Mapping
from itertools import pairwise
from pathlib import Path
from typing import Any

import numpy as np

from doughlab.errors import FileFormatError
from doughlab.evaluation.stats import floored
from doughlab.io import read_json


def run_convergence(curve: Mapping[str, Any]) -> dict[str, Any] | None:
    """The classification of one run's curve (above), or None without validations or a kept checkpoint."""
    val = [v for v in curve.get("val") or [] if v and v[1] is not None]
    best = (curve.get("best") or {}).get("step")
    steps = curve.get("steps")
    if not val or best is None or not steps:
        return None
    budget = curve.get("budget_steps") or steps
    score = (curve.get("best") or {}).get("score")
    interval = val[1][0] - val[0][0] if len(val) > 1 else steps
    swing = max((abs(b[1] - a[1]) for a, b in pairwise(val)), default=None)
    return {"stopped_by": "plateau" if steps < budget else "budget", "best_step": int(best), "steps": int(steps),
            "budget_steps": int(budget), "best_fraction": round(best / steps, 3),
            "best_at_end": best > steps - interval, "best_at_first": best == val[0][0],
            "val_score": float(score) if isinstance(score, int | float) else None,
            "max_swing": None if swing is None else round(float(swing), 4)}


def convergence(curves: Mapping[str, Mapping[str, Mapping[str, Any]]]) -> dict[str, dict[str, Any]]:
    """Per method ``{"runs", "plateau", "budget_bound", "best_at_first", "per_seed": {seed: run}}``, where
    ``budget_bound`` counts runs that used their whole budget with the best checkpoint at its end (``best_at_end``)."""
    out: dict[str, dict[str, Any]] = {}
    for method, seeds in curves.items():
        per_seed = {sd: r for sd, c in seeds.items() if (r := run_convergence(c)) is not None}
        if not per_seed:
            continue
        runs = per_seed.values()
        out[method] = {"runs": len(per_seed),
                       "plateau": sum(r["stopped_by"] == "plateau" for r in runs),
                       "budget_bound": sum(r["stopped_by"] == "budget" and r["best_at_end"] for r in runs),
                       "best_at_first": sum(r["best_at_first"] for r in runs),
                       "per_seed": per_seed}
    return out


def convergence_rows(conv: Mapping[str, Mapping[str, Any]], labels: Mapping[str, str]) -> list[list[str]]:
    """One row per method: label, runs, plateau stops, budget-bound runs, first-validation picks, "best step /
    steps" per seed, the largest swing between successive validations per seed ("–" for a run without one) and
    the validation score's optimism ("–" without evaluated scores)."""
    rows = []
    for m, c in conv.items():
        runs = [r for _, r in sorted(c["per_seed"].items())]
        seeds = ", ".join(f"{r['best_step']}/{r['steps']}" for r in runs)
        swings = " / ".join("–" if r.get("max_swing") is None else f"{r['max_swing']:.2f}" for r in runs)
        opt = "–" if c.get("val_optimism") is None else f"{c['val_optimism']:+.2f}"
        rows.append([labels.get(m, m), str(c["runs"]), str(c["plateau"]), str(c["budget_bound"]),
                     str(c["best_at_first"]), seeds, swings, opt])
    return rows


def convergence_markdown(conv: Mapping[str, Mapping[str, Any]], labels: Mapping[str, str]) -> str:
    """The table "did the budget suffice" (one row per method), or "" without runs; with evaluated scores
    (:func:`add_evaluated_scores`) a column of the validation score's optimism."""
    if not conv:
        return ""
    opt = any(c.get("val_optimism") is not None for c in conv.values())
    head = ["Method", "runs", "stopped by the plateau", "budget-bound (best within the last validation interval)",
            "best at the first validation", "best step / steps, per seed",
            "largest change between successive validations, per seed"]
    head += ["validation − held-out score (mean)"] if opt else []
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(row[:len(head)]) + " |" for row in convergence_rows(conv, labels)]
    return "\n".join(lines) + "\n"


def add_evaluated_scores(conv: dict[str, dict[str, Any]], scores: Mapping[str, Any]) -> None:
    """Put each run's evaluated means (floored at −1, as in the table) beside its ``val_score``, and per method
    ``val_optimism`` (mean validation score of the kept checkpoints − their mean held-out score); ``scores``:
    ``per_config_scores.json``'s ``{method: {split: {seed: {config: score}}}}``."""
    for m, c in conv.items():
        gaps = []
        for sd, r in c["per_seed"].items():
            for split in ("heldout", "train"):
                got = floored([x for x in ((scores.get(m) or {}).get(split) or {}).get(sd, {}).values()
                               if isinstance(x, int | float)])
                got = got[np.isfinite(got)]
                r[f"{split}_mean"] = float(got.mean()) if got.size else None
            if r["val_score"] is not None and r["heldout_mean"] is not None:
                gaps.append(r["val_score"] - r["heldout_mean"])
        c["val_optimism"] = sum(gaps) / len(gaps) if gaps else None


def study_convergence(study: str | Path) -> tuple[dict[str, dict[str, Any]], dict[str, str]]:
    """:func:`convergence` of ``study/training_logs.json`` and the methods' labels (from ``results.json`` when
    there is one); a missing or malformed file raises :class:`FileFormatError` naming it."""
    path = Path(study) / "training_logs.json"
    curves = read_json(path)
    if curves is None:
        raise FileFormatError(f"{path} does not exist: not a study directory (reproduce's OUT after its report "
                              "stage, or a published study)")
    ok = isinstance(curves, dict) and all(isinstance(v, dict) and all(isinstance(c, dict) for c in v.values())
                                          for v in curves.values())
    if not ok:
        raise FileFormatError(f"{path} is not {{method: {{seed: learning curve}}}}")
    try:
        conv = convergence(curves)
    except (TypeError, IndexError, KeyError, ValueError) as e:
        raise FileFormatError(f"{path} holds a malformed learning curve ({e})") from e
    scores = read_json(Path(study) / "per_config_scores.json", default=None)
    if isinstance(scores, dict):
        add_evaluated_scores(conv, scores)
    results = read_json(Path(study) / "results.json", default={}) or {}
    labels = {m: r["label"] for m, r in results.items() if isinstance(r, dict) and "label" in r}
    return conv, labels
