"""``doughlab merge``: one study from parts that ran different training seeds of it (``reproduce --first-seed``),
on other machines or in other sittings.

A part is a ``reproduce`` run directory whose report has been written, or a published study (``doughlab
publish``: ``per_config_scores.json`` and ``run.json``). The parts must be the same study: equal settings but for
the execution-only fields (workers, executor), equal evaluated configurations and equal demonstrations (episodes,
steps, configurations, the expert's score). A learned method's seeds must not repeat across the parts; the
methods that do not depend on a seed (expert, scripted warm start) are taken from the first part, and how far
the others' scores are from it is recorded (``seedless_max_abs_diff``; 0 when the parts replicate).

Written into ``dest``: ``settings.json`` (so ``doughlab publish`` copies a merged study like a run),
``results.json|md|csv``, ``per_config_scores.json``, ``run.json`` (the parts' timings
one after the other, their training summaries joined, ``merged_from``), ``training_logs.json`` with
``learning_curves.png``, the heatmaps and ``report.html``. The contact sheet and the rollout videos need the
evaluations' files and stay with the parts.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from doughlab.evaluation.compare import load_run
from doughlab.evaluation.context import SPLITS, ReproduceError
from doughlab.evaluation.methods import SEEDLESS
from doughlab.evaluation.report import build_results, write_heatmaps, write_tables
from doughlab.evaluation.settings import EXECUTION_FIELDS, with_defaults
from doughlab.io import read_json, write_json

DEMO_KEYS = ("episodes", "steps", "configs")
"""``run.json["demos"]`` fields that must be equal across the parts (and the expert's score within 1e-6)."""


def _part(path: Path) -> dict[str, Any]:
    if not path.is_dir():
        raise ReproduceError(f"no study at {path} (the directory does not exist)")
    run = read_json(path / "run.json")
    if not isinstance(run, dict) or "settings" not in run or "methods" not in run:
        raise ReproduceError(f"{path}: no run.json with settings and methods (write the run's report first: "
                             "`doughlab reproduce --stages report`)")
    return {"path": path, "run": run, "data": load_run(path), "results": read_json(path / "results.json") or {},
            "curves": read_json(path / "training_logs.json") or {}}


def _check_same_study(first: dict[str, Any], other: dict[str, Any]) -> None:
    a, b = first["run"], other["run"]
    # a setting a part predates: its default (as `reproduce` and `compare` read recorded settings)
    sa = {k: v for k, v in with_defaults(a["settings"]).items() if k not in EXECUTION_FIELDS}
    sb = {k: v for k, v in with_defaults(b["settings"]).items() if k not in EXECUTION_FIELDS}
    diff = sorted(k for k in set(sa) | set(sb) if sa.get(k) != sb.get(k))
    if diff:
        what = ", ".join(f"{k}: {sa.get(k)!r} vs {sb.get(k)!r}" for k in diff)
        raise ReproduceError(f"{other['path']} is another study than {first['path']} ({what})")
    if a.get("eval_configs") != b.get("eval_configs"):
        raise ReproduceError(f"{other['path']} evaluates other configurations than {first['path']}")
    da, db = a.get("demos") or {}, b.get("demos") or {}
    same = all(da.get(k) == db.get(k) for k in DEMO_KEYS) and abs(
        (da.get("expert_score_mean") or 0.0) - (db.get("expert_score_mean") or 0.0)) <= 1e-6
    if not same:
        raise ReproduceError(f"{other['path']} was trained on other demonstrations than {first['path']} "
                             f"({ {k: da.get(k) for k in (*DEMO_KEYS, 'expert_score_mean')} } vs "
                             f"{ {k: db.get(k) for k in (*DEMO_KEYS, 'expert_score_mean')} })")


def _with_config_fields(records: list[dict]) -> list[dict]:
    """Records of a published study carry the configuration's name and score only: add the split, radius and
    target distance the heatmaps place them by."""
    from doughlab.tasks.configs import load_config

    out = []
    for r in records:
        if "radius" not in r:
            cfg = load_config(r["config"])
            r = {**r, "split": cfg.name.split("-")[0], "radius": cfg.radius, "target_distance": cfg.target_distance}
        out.append(r)
    return out


def _max_abs_diff(a: dict[int, list[dict]], b: dict[int, list[dict]]) -> float:
    sa = {r["config"]: r.get("score") for recs in a.values() for r in recs}
    diffs = [abs(r["score"] - sa[r["config"]]) for recs in b.values() for r in recs
             if r.get("score") is not None and sa.get(r["config"]) is not None
             and math.isfinite(r["score"]) and math.isfinite(sa[r["config"]])]
    return max(diffs, default=0.0)


def merge_data(parts: Sequence[dict[str, Any]]) -> tuple[dict[str, Any], dict[str, float]]:
    """The parts' evaluations as one ``{method: {split: {seed: records}}}`` and, per seedless method, the
    largest |score difference| of a later part's episode from the first part's."""
    seedless = set(SEEDLESS)
    data: dict[str, Any] = {}
    drift: dict[str, float] = {}
    for part in parts:
        for m, per_split in part["data"].items():
            into = data.setdefault(m, {s: {} for s in SPLITS})
            for split in SPLITS:
                for seed, recs in per_split.get(split, {}).items():
                    if m in seedless and seed in into[split]:
                        drift[m] = max(drift.get(m, 0.0), _max_abs_diff(into[split], {seed: recs}))
                        continue
                    if seed in into[split]:
                        raise ReproduceError(f"{m} seed {seed} ({split}) is in more than one part; merge parts "
                                             "that ran different seeds (reproduce --first-seed)")
                    into[split][seed] = _with_config_fields(recs)
    return data, drift


def _merged_meta(parts: Sequence[dict[str, Any]], seeds: list[int], drift: dict[str, float]) -> dict[str, Any]:
    first = parts[0]["run"]
    study = dict(first.get("study") or {})
    stages: dict[str, float] = {}
    for p in parts:
        for name, sec in ((p["run"].get("study") or {}).get("stage_times_s") or {}).items():
            stages[name] = round(stages.get(name, 0.0) + sec, 1)
    study.update({"seeds": len(seeds), "stage_times_s": stages, "wall_time_s": round(sum(stages.values()), 1),
                  "invocations": sum((p["run"].get("study") or {}).get("invocations", 0) for p in parts)})
    train: dict[str, Any] = {}
    for p in parts:
        for m, per_seed in (p["run"].get("train") or {}).items():
            train.setdefault(m, {}).update(per_seed)
    curves: dict[str, Any] = {}
    for p in parts:
        for m, per_seed in p["curves"].items():
            curves.setdefault(m, {}).update(per_seed)
    runs = [run for p in parts for run in (p["run"].get("timings") or {}).get("runs", [])]
    keep = {k: v for k, v in first.items() if k not in ("baselines", "artifacts", "inputs_digest")}
    return {**keep, "seeds": seeds, "timings": {"runs": runs}, "train": train, "study": study,
            "learning_curves": curves, "seedless_max_abs_diff": drift,
            "merged_from": [{"source": str(p["path"]), "seeds": p["run"].get("seeds"),
                             "inputs_digest": p["run"].get("inputs_digest")} for p in parts]}


def _fill_inference_ms(results: dict[str, Any], parts: Sequence[dict[str, Any]]) -> None:
    """A published study's records carry no timings: take each method's inference time from the parts' own
    results, weighted by their seeds."""
    for m, row in results["methods"].items():
        if isinstance(row.get("inference_ms_per_step"), float) and not math.isnan(row["inference_ms_per_step"]):
            continue
        vals = []
        for p in parts:
            r = p["results"].get(m) or (p["run"].get("baselines") or {}).get(m) or {}
            if r.get("inference_ms_per_step") is not None:
                vals.append((r["inference_ms_per_step"], len(r.get("seeds") or [0])))
        if vals:
            row["inference_ms_per_step"] = sum(v * n for v, n in vals) / sum(n for _, n in vals)


def merge_studies(sources: Sequence[str | Path], dest: str | Path) -> dict[str, Any]:
    """Join ``sources`` (two or more parts of one study, see the module docstring) into ``dest``; returns the
    merged results (as :func:`doughlab.evaluation.report.build_results`)."""
    if len(sources) < 2:
        raise ReproduceError("merge needs two or more parts")
    dest = Path(dest)
    paths = [Path(s) for s in sources]
    if any(dest.resolve() == p.resolve() for p in paths):
        raise ReproduceError(f"{dest} is one of the parts; write the merged study elsewhere")
    parts = [_part(p) for p in paths]
    for other in parts[1:]:
        _check_same_study(parts[0], other)
    data, drift = merge_data(parts)
    methods: dict[str, Any] = {}
    for p in parts:
        methods.update({m: d for m, d in p["run"]["methods"].items() if m in data and m not in methods})
    data = {m: d for m, d in data.items() if m in methods}
    seeds = sorted({sd for m in data if m not in SEEDLESS for sd in data[m]["heldout"]})
    results = build_results(data, methods)
    _fill_inference_ms(results, parts)
    meta = _merged_meta(parts, seeds, drift)
    dest.mkdir(parents=True, exist_ok=True)
    write_json(dest / "settings.json", {"settings": meta["settings"]})  # as a run's: `publish` and `compare` read it
    write_tables(dest, results, data, meta, write_heatmaps(dest, data, results, meta["settings"]["preset"]))
    return results
