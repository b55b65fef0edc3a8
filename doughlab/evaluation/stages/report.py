"""Stage ``report``: gathers the finished evaluations and the run's metadata and hands them, as plain data, to
:func:`doughlab.evaluation.report.write_all` (``results.{md,json,csv}``, heatmaps, contact sheet, rollouts,
``report.html``, ``run.json``); skipped when nothing it is made of changed."""

from __future__ import annotations

import hashlib
from dataclasses import asdict
from pathlib import Path
from typing import Any

from doughlab.evaluation import report
from doughlab.evaluation.context import SPLITS, ReproduceError, RunContext
from doughlab.evaluation.evaluate import load_evaluation
from doughlab.evaluation.progress import num
from doughlab.evaluation.stages.train import trained_steps
from doughlab.io import json_dumps, read_json
from doughlab.machine import machine_info

REPORT_FILES = ("results.json", "results.md", "results.csv", "heatmap.png", "report.html", "run.json")


def collect(ctx: RunContext) -> dict[str, Any]:
    """Per method: ``{"heldout": {seed: [records]}, "train": ..., "dirs": {split: {seed: dir}}}`` of the
    finished evaluations (in registry order)."""
    data: dict[str, Any] = {}
    for m in ctx.methods():
        recs: dict[str, Any] = {"heldout": {}, "train": {}, "dirs": {"heldout": {}, "train": {}}}
        for sd in ctx.method_seeds(m.name):
            for split in SPLITS:
                d = ctx.eval_dir(m.name, sd, split)
                records, summary = load_evaluation(d)
                if summary is None:
                    raise ReproduceError(f"evaluation {d} is incomplete")
                recs[split][sd] = records
                recs["dirs"][split][sd] = d
        data[m.name] = recs
    return data


def inputs_digest(ctx: RunContext, data: dict[str, Any]) -> str:
    """Hash of what the report is made of: settings, seeds and every evaluation's per-configuration file."""
    h = hashlib.sha256(json_dumps({"settings": asdict(ctx.settings), "seeds": ctx.seeds}, sort_keys=True).encode())
    for m in sorted(data):
        for split in SPLITS:
            for sd in sorted(data[m]["dirs"][split]):
                h.update(f"{m}/{split}/{sd}".encode())
                h.update((Path(data[m]["dirs"][split][sd]) / "per_config.json").read_bytes())
    return h.hexdigest()[:16]


def _train_meta(ctx: RunContext) -> dict[str, Any]:
    """Each training run's ``DONE.json``; an imitation run's steps are read from its ``train_log.json`` (runs made
    before ``DONE.json`` held them recorded the unused ``train_steps`` there)."""
    out: dict[str, Any] = {}
    for m in ctx.methods():
        if m.train is None:
            continue
        out[m.name] = {}
        for sd in ctx.seeds:
            done = read_json(ctx.done_marker(m.name, sd))
            log = (read_json(ctx.train_dir(m.name, sd) / "train_log.json", default=None)
                   if m.train == "imitation" else None)
            out[m.name][f"seed{sd}"] = {**done, **trained_steps(log)} if done and log else done
    return out


def _demo_meta(ctx: RunContext) -> dict[str, Any]:
    from doughlab.data import DemoStore, config_name

    with DemoStore(ctx.demos, mode="r") as st:
        s = st.summary()
        names = {config_name(st.meta(i)) for i in range(st.n_episodes)}
    return {**{k: s.get(k) for k in ("episodes", "steps", "expert_score_mean", "expert_score_std", "bytes")},
            "configs": len(names)}


def _learning_curves(ctx: RunContext) -> dict[str, dict[str, dict[str, list]]]:
    """Each imitation run's ``train_log.json`` reduced to its curves: ``{method: {seed: {"loss": [[step,
    loss]], "val": [[step, closed-loop score]], "best": {...}, "samples_per_s": ...}}}``."""
    curves: dict[str, dict[str, dict[str, Any]]] = {}
    for m in ctx.methods():
        if m.train != "imitation":
            continue
        for sd in ctx.seeds:
            log = read_json(ctx.train_dir(m.name, sd) / "train_log.json", default=None)
            if not log:
                continue
            curves.setdefault(m.name, {})[str(sd)] = {
                "loss": [[h["step"], h.get("loss")] for h in log.get("history", []) if "step" in h],
                "val": [[v["step"], v["score"]] for v in log.get("val", []) if v.get("score") is not None],
                "best": log.get("best"), "samples_per_s": log.get("samples_per_s"),
                **trained_steps(log), "setting": (log.get("setting") or {}).get("name")}
    return curves


def _study_meta(ctx: RunContext, demos: dict[str, Any]) -> dict[str, Any]:
    """``results.json``'s ``_meta``: what the numbers are of (seeds, data, budget, setting) and what they cost."""
    from doughlab.policies.setting import parse_setting

    s = ctx.settings
    stages: dict[str, float] = {}
    for run in ctx.timings["runs"]:
        for name, sec in run["stages"].items():
            stages[name] = round(stages.get(name, 0.0) + sec, 1)
    return {"preset": s.preset, "seeds": len(ctx.seeds), "demo_episodes": demos.get("episodes"),
            "demo_configs": demos.get("configs"), "train_steps": None if s.train_epochs else s.train_steps,
            "train_epochs": s.train_epochs or None, "batch_size": s.batch_size, "train_precision": s.train_precision,
            **({"train_obs_noise": s.train_obs_noise} if s.train_obs_noise else {}),
            **({"train_lr": s.train_lr} if s.train_lr is not None else {}),
            "setting": parse_setting(s.setting).to_dict(), "paper_setting": "single-frame",
            "wall_time_s": round(sum(stages.values()), 1), "stage_times_s": stages,
            "invocations": len(ctx.timings["runs"]), "score_ceiling": _score_ceiling(ctx)}


def _score_ceiling(ctx: RunContext) -> dict[str, Any]:
    """What a perfect episode scores on each split's evaluated configurations (:mod:`doughlab.tasks.ceiling`)."""
    from doughlab.tasks.ceiling import score_ceiling
    from doughlab.tasks.configs import load_config

    out: dict[str, Any] = {"draws": CEILING_DRAWS}
    for split, names in ctx.eval_configs().items():
        if split in SPLITS and names:
            out[split] = round(score_ceiling([load_config(n) for n in names], ctx.settings.preset,
                                             CEILING_DRAWS)["mean"], 4)
    return out


CEILING_DRAWS = 4
"""Perfect final states drawn per configuration for ``_meta.score_ceiling``."""


def run(ctx: RunContext) -> dict[str, Any]:
    """Write the report (unless it is up to date); returns the results (:func:`report.build_results`)."""
    ctx.progress.stage("report")
    data = collect(ctx)
    methods = {m.name: m.describe() for m in ctx.methods()}
    results = report.build_results(data, methods)
    digest = inputs_digest(ctx, data)
    old = read_json(ctx.out / "run.json", default={})
    if old.get("inputs_digest") == digest and all((ctx.out / f).is_file() for f in REPORT_FILES):
        ctx.progress.log("    the report is up to date with every evaluation: skipped")
        return results
    s = ctx.settings
    demos = _demo_meta(ctx)
    run_meta = {"inputs_digest": digest, "preset": s.preset, "seeds": ctx.seeds, "settings": asdict(s),
                "expert_settings": asdict(s.expert_settings()), "eval_configs": ctx.eval_configs(),
                "machine": machine_info(), "timings": ctx.timings, "train": _train_meta(ctx),
                "demos": demos, "study": _study_meta(ctx, demos), "methods": methods,
                "learning_curves": _learning_curves(ctx),
                "sac_steps": s.sac_budget() if "sac" in s.methods else None}
    report.write_all(ctx.out, results, data, run_meta)
    for m, r in results["methods"].items():
        ctx.progress.result(f"result {m}", f"held-out {num(r['heldout_mean'], 3)} ± {num(r['heldout_std'], 3)}, "
                            f"train {num(r['train_mean'], 3)} ± {num(r['train_std'], 3)}")
    return results
