"""The study's numbers as tables: per-method aggregates (:func:`build_results`), the markdown of ``results.md``,
the CSV, and every episode's score (``per_config_scores.json``).

``build_results`` maps each method to ``heldout_mean``, ``heldout_std``, ``heldout_ci95``, ``heldout_n``,
``train_mean``, ``train_std``, ``train_ci95``, ``train_n``, ``seed_std`` and ``clipped_fraction`` (the mean over
episodes of the share of steps whose action the env clipped to its box) per split, ``inference_ms_per_step``,
``paper_mean``/``paper_std`` (null where the paper reports nothing) and ``per_seed`` means; ``comparisons``
are the paired differences between rows (:mod:`doughlab.evaluation.comparisons`). Means and stds are over
all (configuration, seed) scores (:mod:`doughlab.evaluation.stats`).
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from doughlab.evaluation.comparisons import comparisons, comparisons_markdown
from doughlab.evaluation.convergence import convergence_markdown
from doughlab.evaluation.stats import SCORE_FLOOR, aggregate, score_matrix


def _mean_of(per_seed: Mapping[Any, list[dict]], key: str) -> float:
    """Mean of the finite ``key`` values over every record of every seed (NaN when none has one)."""
    vals = [r[key] for recs in per_seed.values() for r in recs
            if isinstance(r.get(key), int | float) and math.isfinite(r[key])]
    return float(np.mean(vals)) if vals else math.nan


def build_results(data: dict[str, Any], methods: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """Aggregate ``data`` into per-method numbers.

    data: per method, ``{"heldout": {seed: [records]}, "train": ..., "dirs": ...}``
    (:func:`doughlab.evaluation.stages.report.collect`); methods: per method (in row order), its
    ``label``, ``paper`` ([mean, std] or None), ``baseline`` (an extra row outside ``results.json``) and
    ``rank`` (table position) — :meth:`doughlab.evaluation.methods.Method.describe`. Returns ``{"methods":
    {name: row}, "table_order": [names], "baselines": [names]}``.
    """
    out: dict[str, Any] = {}
    for m in [m for m in methods if m in data]:
        row: dict[str, Any] = {"label": methods[m]["label"]}
        ms: list[float] = []
        for split in ("heldout", "train"):
            per_seed = data[m][split]
            configs: list[str] = []
            for recs in per_seed.values():
                for r in recs:
                    if r["config"] not in configs:
                        configs.append(r["config"])
            agg = aggregate(score_matrix(per_seed, configs))
            row.update({f"{split}_mean": agg["mean"], f"{split}_std": agg["std"], f"{split}_ci95": agg["ci95"],
                        f"{split}_mean_raw": agg["mean_raw"], f"{split}_n": agg["n"],
                        f"{split}_floored": agg["n_floored"], f"{split}_failed": agg["n_failed"],
                        f"{split}_seed_std": agg["seed_std"], f"{split}_configs": len(configs),
                        f"{split}_clipped_fraction": _mean_of(per_seed, "clipped_fraction")})
            # the expert's cost: configurations it optimised (a replayed demonstration plan costs nothing)
            ms += [r["inference_ms_per_step"] for recs in per_seed.values() for r in recs
                   if r.get("inference_ms_per_step") is not None
                   and (m != "expert" or (r.get("agent_info") or {}).get("plan_source") == "optimized")]
            row.setdefault("per_seed", {})
            for sd, recs in per_seed.items():
                sc = [max(r["score"], SCORE_FLOOR) for r in recs
                      if r.get("score") is not None and math.isfinite(r["score"])]
                row["per_seed"].setdefault(str(sd), {})[f"{split}_mean"] = float(np.mean(sc)) if sc else math.nan
        row["seeds"] = sorted(int(s) for s in data[m]["heldout"])
        row["inference_ms_per_step"] = float(np.mean(ms)) if ms else math.nan
        paper = methods[m].get("paper")
        row["paper_mean"], row["paper_std"] = tuple(paper) if paper else (None, None)
        out[m] = row
    order = sorted(out, key=lambda m: methods[m].get("rank", 50))  # stable: ties keep the row order
    return {"methods": out, "table_order": order, "baselines": [m for m in out if methods[m].get("baseline")],
            "comparisons": comparisons({m: data[m] for m in out})}


def _budget(s: dict) -> str:
    """The imitation budget of the settings ``s``: epochs (with the plateau rule) or steps, and the precision
    when it is not float32, the clouds' jitter when there is one and the learning rate when it is not the default."""
    precision = f" under {s['train_precision']} autocast" if s.get("train_precision", "float32") != "float32" else ""
    jitter = f", clouds jittered by N(0, {s['train_obs_noise']:g})" if s.get("train_obs_noise") else ""
    lr = f", learning rate {s['train_lr']:g}" if s.get("train_lr") is not None else ""
    return _steps_or_epochs(s) + precision + jitter + lr


def _steps_or_epochs(s: dict) -> str:
    if s.get("train_epochs"):
        from doughlab.policies.train import TrainConfig  # the study trains with its plateau_after

        rule = (f", stopped after {s['plateau_patience']} validations without improvement once "
                f"{TrainConfig.plateau_after:.0%} of it has run" if s.get("plateau_patience") else "")
        return f"{s['train_epochs']:g} epochs{rule}"
    return f"{s['train_steps']} steps"


def _pm(mean: Any, std: Any, digits: int = 2) -> str:
    if mean is None or std is None or not (math.isfinite(mean) and math.isfinite(std)):
        return "–"
    return f"{mean:.{digits}f} ± {std:.{digits}f}"


def _ci(ci: Any, digits: int = 2) -> str:
    if not ci or ci[0] is None or not all(isinstance(c, float) and math.isfinite(c) for c in ci):
        return "–"
    return f"[{ci[0]:.{digits}f}, {ci[1]:.{digits}f}]"


def fmt_ms(x: Any) -> str:
    if x is None or not math.isfinite(x):
        return "–"
    return f"{x:,.0f}" if x >= 100 else f"{x:.1f}"


TABLE_HEADER = ("Method", "Held-out (ours)", "95 % CI", "Paper (held-out)", "Training configs (ours)",
                "95 % CI", "Inference ms/step")


def table_rows(results: dict[str, Any]) -> list[tuple[str, ...]]:
    """Rows of the results table in ``results["table_order"]`` (the paper's: explicit BC, SAC, IBC DFO, IBC
    Langevin, expert; Gaussian BC after explicit BC and the scripted warm start last)."""
    rows = []
    for m in results["table_order"]:
        r = results["methods"][m]
        paper = _pm(r["paper_mean"], r["paper_std"]) if r["paper_mean"] is not None else "not reported"
        rows.append((r["label"], _pm(r["heldout_mean"], r["heldout_std"]), _ci(r["heldout_ci95"]), paper,
                     _pm(r["train_mean"], r["train_std"]), _ci(r["train_ci95"]), fmt_ms(r["inference_ms_per_step"])))
    return rows


def expert_train_note(results: dict[str, Any], settings: dict[str, Any]) -> str:
    r = results["methods"].get("expert")
    if r is None or settings.get("expert_train") != "demonstrated":
        return ""
    return (f"The expert's training-configuration score is over the {r['train_n']} demonstrated ones of them "
            "(their demonstrations' plans replayed). ")


def floored_note(results: dict[str, Any]) -> str:
    """Which methods had floored episodes, e.g. ``"floored: IBC (DFO) 1 of 35"``."""
    parts = []
    for r in results["methods"].values():
        k = r.get("heldout_floored", 0) + r.get("train_floored", 0)
        if k:
            parts.append(f"{r['label']} {k} of {r['heldout_n'] + r['train_n']}")
    return ("floored episodes: " + ", ".join(parts)) if parts else "no episode was floored"


def results_markdown(results: dict[str, Any], meta: dict[str, Any]) -> str:
    rows = table_rows(results)
    lines = ["| " + " | ".join(TABLE_HEADER) + " |", "|" + "---|" * len(TABLE_HEADER)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    s = meta["settings"]
    cfg = meta["eval_configs"]
    seeds = meta["seeds"]
    # results.json's wall time (the stage times when the report began) where the metadata has it, so the two agree
    total = (meta.get("study") or {}).get("wall_time_s")
    if total is None:
        total = sum(run.get("total_s", 0.0) for run in meta["timings"]["runs"])
    mach = meta["machine"]
    sac = "" if meta.get("sac_steps") is None else f"; SAC: {meta['sac_steps']} environment steps"  # none without SAC
    notes = [
        "",
        f"Normalized EMD (1 = target reached, 0 = dough left alone), preset **{s['preset']}**, "
        f"{len(seeds)} training seed(s). Held-out: {len(cfg['heldout'])} of the 10 held-out configurations; "
        f"training: {len(cfg['train'])} of the 125 training configurations (a spread over dough size × target "
        f"distance, {len(cfg.get('train_demonstrated', []))} of them demonstrated). Mean ± std over all "
        "(configuration, seed) pairs, each score floored at −1 (dough ending more than twice as far from the "
        f"target as it started; {floored_note(results)}); 95 % CI of the mean by a bootstrap over seeds and "
        "configurations. "
        f"{expert_train_note(results, s)}"
        "Expert and scripted warm start do not depend on a training seed (evaluated once). The expert's "
        "inference time is its trajectory optimisation spread over the episode's steps (configurations it "
        "optimised; a demonstrated configuration replays the demonstration's plan). Paper: its Figure 3 "
        "table (Gaussian BC and the scripted warm start are not in it)."
        f"{_ceiling_note(meta.get('study', {}).get('score_ceiling'))}",
        "",
        f"Demonstrations: {meta['demos'].get('episodes')} (expert score "
        f"{_pm(meta['demos'].get('expert_score_mean'), meta['demos'].get('expert_score_std'))}); BC/IBC "
        f"training: {_budget(s)}, batch {s['batch_size']}{sac}. Machine: {mach.get('cpu', '?')}, "
        f"{mach.get('cores_available', mach.get('cpu_count'))} cores, {s['workers']} workers; wall time "
        f"{total / 60:.1f} min over {len(meta['timings']['runs'])} invocation(s).",
    ]
    conv = {m: r["training"] for m, r in results["methods"].items() if r.get("training")}
    if conv:
        notes += ["", "Did the budget suffice (`training` in results.json; `doughlab.evaluation.convergence`):", "",
                  convergence_markdown(conv, {m: r["label"] for m, r in results["methods"].items()}).rstrip("\n")]
    paired = comparisons_markdown(results.get("comparisons", []),
                                  {m: r["label"] for m, r in results["methods"].items()})
    if paired:
        notes += ["", "Paired differences (the same configurations and seeds; 95 % CI by the same bootstrap, and "
                  "Student's t over the per-seed differences, the seed as the unit; `doughlab calibrate` measures "
                  "how often each resolves a difference that is not there):", "",
                  paired.rstrip("\n")]
    return "\n".join(lines + notes) + "\n"


def _ceiling_note(ceiling: dict[str, Any] | None) -> str:
    if not ceiling or "heldout" not in ceiling:
        return ""
    train = f" and {ceiling['train']:.2f} on the training ones" if "train" in ceiling else ""
    return (f" A perfect episode (the target disc filled by other particles, `doughlab configs ceiling`) scores "
            f"{ceiling['heldout']:.2f} on these held-out configurations{train}: the metric's ceiling, not 1.")


CSV_FIELDS = ("method", "label", "heldout_mean", "heldout_std", "heldout_ci95_low", "heldout_ci95_high", "heldout_n",
              "train_mean", "train_std", "train_ci95_low", "train_ci95_high", "train_n", "inference_ms_per_step",
              "paper_mean", "paper_std")


def results_csv(results: dict[str, Any]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(CSV_FIELDS)
    for m, r in results["methods"].items():
        w.writerow([m, r["label"], r["heldout_mean"], r["heldout_std"], *r["heldout_ci95"], r["heldout_n"],
                    r["train_mean"], r["train_std"], *r["train_ci95"], r["train_n"], r["inference_ms_per_step"],
                    r["paper_mean"], r["paper_std"]])
    return buf.getvalue()


def per_config_scores(data: dict[str, Any], methods: list[str]) -> dict[str, Any]:
    """``{method: {split: {seed: {config: raw score}}}}``: every episode of the table, unfloored."""
    return {m: {split: {str(sd): {r["config"]: r.get("score") for r in recs} for sd, recs in data[m][split].items()}
                for split in ("heldout", "train")} for m in methods}
