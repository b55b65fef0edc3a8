"""Artifacts of a reproduction: the results table (md/json/csv), heatmaps, contact sheet, rollouts, HTML.

``results.json`` maps each method (``expert``, ``bc``, ``bc-gaussian``, ``ibc-dfo``, ``ibc-langevin``,
``sac``) to ``heldout_mean``, ``heldout_std``, ``heldout_ci95``, ``heldout_n``, ``train_mean``,
``train_std``, ``train_ci95``, ``train_n``, ``seed_std`` per split, ``inference_ms_per_step``,
``paper_mean``/``paper_std`` (null where the paper reports nothing) and ``per_seed`` means.
``_comparisons`` lists paired differences between rows (:mod:`doughlab.evaluation.comparisons`).
The run's settings, machine and timings go to ``run.json``. Means and stds are over all (configuration,
seed) scores (:mod:`doughlab.evaluation.stats`).
"""

from __future__ import annotations

import csv
import html
import io
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from doughlab.evaluation.comparisons import comparisons, comparisons_markdown, verdict
from doughlab.evaluation.figures import contact_sheet, heatmap, heatmap_grid, learning_curves, score_range
from doughlab.evaluation.stats import SCORE_FLOOR, aggregate, score_matrix
from doughlab.io import copy_file, write_json, write_text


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
                        f"{split}_seed_std": agg["seed_std"], f"{split}_configs": len(configs)})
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
    """The imitation budget of the settings ``s``: epochs (with the plateau rule) or steps."""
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


def _ms(x: Any) -> str:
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
                     _pm(r["train_mean"], r["train_std"]), _ci(r["train_ci95"]), _ms(r["inference_ms_per_step"])))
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
    total = sum(run.get("total_s", 0.0) for run in meta["timings"]["runs"])
    mach = meta["machine"]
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
        "table (Gaussian BC and the scripted warm start are not in it).",
        "",
        f"Demonstrations: {meta['demos'].get('episodes')} (expert score "
        f"{_pm(meta['demos'].get('expert_score_mean'), meta['demos'].get('expert_score_std'))}); BC/IBC "
        f"training: {_budget(s)}, batch {s['batch_size']}; SAC: "
        f"{meta.get('sac_steps', '–')} environment steps. Machine: {mach.get('cpu', '?')}, "
        f"{mach.get('cores_available', mach.get('cpu_count'))} cores, {s['workers']} workers; wall time "
        f"{total / 60:.1f} min over {len(meta['timings']['runs'])} invocation(s).",
    ]
    paired = comparisons_markdown(results.get("comparisons", []),
                                  {m: r["label"] for m, r in results["methods"].items()})
    if paired:
        notes += ["", "Paired differences (the same configurations and seeds; 95 % CI by the same bootstrap):", "",
                  paired.rstrip("\n")]
    return "\n".join(lines + notes) + "\n"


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


def _all_records(data: dict[str, Any], m: str) -> list[dict]:
    return [r for split in ("heldout", "train") for recs in data[m][split].values() for r in recs]


def write_figures(out: Path, data: dict[str, Any], results: dict[str, Any], preset: str,
                  contact_configs: int) -> dict[str, Any]:
    """Heatmaps, contact sheet and rollout videos; returns their relative paths."""
    present = [m for m in results["methods"] if m in data]
    LABELS = {m: results["methods"][m]["label"] for m in present}
    arts: dict[str, Any] = {"heatmaps": {}, "rollouts": {}}
    main = "ibc-langevin" if "ibc-langevin" in data else next((m for m in present if m not in ("expert", "scripted")),
                                                             present[0])
    vr = score_range([r for m in present for r in _all_records(data, m)])  # one colour scale for all
    heatmap(_all_records(data, main), out / "heatmap.png", title=f"{LABELS[main]} ({preset})", vrange=vr)
    arts["heatmap"] = "heatmap.png"
    for m in present:
        name = f"heatmap_{m}.png"
        heatmap(_all_records(data, m), out / name, title=f"{LABELS[m]} ({preset})", vrange=vr)
        arts["heatmaps"][m] = name
    heatmap_grid({m: _all_records(data, m) for m in present}, out / "heatmap_all.png",
                 titles={m: LABELS[m] for m in present})
    arts["heatmap_all"] = "heatmap_all.png"
    # contact sheet: seed 0 (first seed) of each method on the first held-out configurations
    rows = []
    for m in present:
        seed = min(data[m]["heldout"])
        d = Path(data[m]["dirs"]["heldout"][seed])
        cells = []
        for r in data[m]["heldout"][seed][:contact_configs]:
            with np.load(d / r["final"]) as z:
                cells.append({"config": r["config"], "x": z["x"], "score": r.get("score")})
        rows.append((LABELS[m], cells))
    if contact_configs > 0:
        contact_sheet(rows, out / "contact_sheet.png", preset)
        arts["contact_sheet"] = "contact_sheet.png"
    # rollouts
    for m in present:
        seed = min(data[m]["heldout"])
        d = Path(data[m]["dirs"]["heldout"][seed])
        for r in data[m]["heldout"][seed]:
            if r.get("video"):
                src = d / r["video"]
                dst = out / "rollouts" / f"{m}_{r['config']}{src.suffix}"
                if not dst.is_file() or dst.stat().st_size != src.stat().st_size:
                    copy_file(src, dst)
                arts["rollouts"].setdefault(m, []).append({"config": r["config"], "path": str(dst.relative_to(out)),
                                                           "score": r.get("score")})
    return arts


def write_all(out: Path, results: dict[str, Any], data: dict[str, Any], meta: dict[str, Any]) -> None:
    """Every artifact of a reproduction (figures first, the table and report last); a pure function of the
    collected ``data``, the ``results`` and the run's metadata ``meta`` (settings, seeds, ``sac_steps``,
    machine, timings, ...)."""
    s = meta["settings"]
    arts = write_figures(out, data, results, s["preset"], s["contact_configs"])
    curves = meta.get("learning_curves") or {}
    if curves:
        write_json(out / "training_logs.json", curves)
        learning_curves(curves, out / "learning_curves.png",
                        titles={m: results["methods"][m]["label"] for m in curves if m in results["methods"]})
        arts["learning_curves"] = "learning_curves.png"
    baselines = set(results["baselines"])
    table = {m: r for m, r in results["methods"].items() if m not in baselines}
    write_json(out / "results.json", {**table, "_meta": meta.get("study", {}),
                                      "_comparisons": results.get("comparisons", [])})
    write_text(out / "results.csv", results_csv(results))
    write_json(out / "per_config_scores.json", per_config_scores(data, list(results["methods"])))
    write_text(out / "results.md", results_markdown(results, meta))
    run = {k: v for k, v in meta.items() if k != "learning_curves"}
    write_json(out / "run.json", {**run, "baselines": {m: r for m, r in results["methods"].items() if m in baselines},
                                  "artifacts": arts})
    write_text(out / "report.html", report_html(results, data, meta, arts))


# ----------------------------------------------------------------------------------------------------
# HTML
# ----------------------------------------------------------------------------------------------------
CSS = """body{font-family:system-ui,sans-serif;max-width:1200px;margin:2em auto;padding:0 1em;color:#222}
table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;padding:4px 8px;text-align:left}
th{background:#f3f3f3}img{max-width:100%}.videos{display:flex;flex-wrap:wrap;gap:8px}
.videos figure{margin:0}figcaption{font-size:12px}code{background:#f5f5f5}small{color:#666}"""


def _notes(results: dict[str, Any], meta: dict[str, Any]) -> str:
    notes = results_markdown(results, meta).split("\n\n", 1)[-1]
    return notes.split("\n\nPaired differences", 1)[0].replace("**", "")


def _comparisons_html(results: dict[str, Any]) -> list[str]:
    rows = results.get("comparisons") or []
    if not rows:
        return []
    label = {m: r["label"] for m, r in results["methods"].items()}
    body = [(f"{label.get(r['a'], r['a'])} − {label.get(r['b'], r['b'])}", r["split"],
             f"{r['mean']:+.2f} [{r['ci95'][0]:+.2f}, {r['ci95'][1]:+.2f}]", r["n"], verdict(r)) for r in rows]
    return ["<h3>Paired differences</h3>", "<p>Score of A minus score of B on the same configurations and seeds; "
            "95 % CI by the table's bootstrap.</p>",
            _table_html(("A − B", "split", "mean [95 % CI]", "pairs", "CI excludes 0"), body)]


def _table_html(header: tuple[str, ...], rows: list[tuple]) -> str:
    h = "".join(f"<th>{html.escape(str(c))}</th>" for c in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><tr>{h}</tr>{body}</table>"


def report_html(results: dict[str, Any], data: dict[str, Any], meta: dict[str, Any], arts: dict[str, Any]) -> str:
    LABELS = {m: r["label"] for m, r in results["methods"].items()}
    s = meta["settings"]
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>doughlab reproduction ({s['preset']})</title>"
             f"<style>{CSS}</style></head><body>",
             f"<h1>doughlab reproduction — preset {html.escape(s['preset'])}, {len(meta['seeds'])} seed(s)</h1>",
             "<p>Implicit BC with Langevin MCMC vs explicit BC on the dough-rolling task, experts by trajectory "
             "optimisation through the differentiable MPM simulator. Score: normalized EMD "
             "(1 = target reached, 0 = dough left alone).</p>",
             "<h2>Results</h2>", _table_html(TABLE_HEADER, table_rows(results)),
             f"<p><small>{html.escape(_notes(results, meta))}</small></p>",
             *_comparisons_html(results),
             "<p>Files: <a href='results.md'>results.md</a> · <a href='results.json'>results.json</a> · "
             "<a href='results.csv'>results.csv</a> · <a href='run.json'>run.json</a></p>",
             "<h2>Performance over dough size × target distance</h2>",
             "<p>Training configurations as circles, held-out as triangles (dashed box: training range).</p>",
             f"<img src='{arts['heatmap']}' alt='heatmap'>",
             f"<img src='{arts['heatmap_all']}' alt='heatmaps of every method'>"]
    if arts.get("learning_curves"):
        parts += ["<h2>Learning curves</h2>", "<p>Training loss and closed-loop validation score (normalized EMD on "
                  "validation configurations) against the gradient step; the kept checkpoint is the best "
                  "validation score (<a href='training_logs.json'>training_logs.json</a>).</p>",
                  f"<img src='{arts['learning_curves']}' alt='learning curves'>"]
    if arts.get("contact_sheet"):
        parts += ["<h2>Final dough shapes vs targets (held-out)</h2>",
                  f"<img src='{arts['contact_sheet']}' alt='contact sheet'>"]
    if arts["rollouts"]:
        parts.append("<h2>Rollouts (held-out configurations)</h2>")
        for m, vids in arts["rollouts"].items():
            parts.append(f"<h3>{html.escape(LABELS[m])}</h3><div class='videos'>")
            for v in vids:
                cap = f"{v['config']}: {v['score']:.3f}" if isinstance(v.get("score"), float) else v["config"]
                src = html.escape(v["path"])
                media = (f"<video src='{src}' controls muted loop width='256'></video>" if src.endswith(".mp4")
                         else f"<img src='{src}' width='256'>")
                parts.append(f"<figure>{media}<figcaption>{html.escape(cap)}</figcaption></figure>")
            parts.append("</div>")
    # settings
    parts.append("<h2>Settings</h2>")
    parts.append(_table_html(("setting", "value"), [(k, v) for k, v in s.items()]))
    parts.append(_table_html(("expert setting", "value"), list(meta["expert_settings"].items())))
    parts.append(f"<p>Demonstrations: {meta['demos'].get('episodes')} episodes, {meta['demos'].get('steps')} steps. "
                 f"SAC environment steps: {meta.get('sac_steps')}.</p>")
    tr_rows = []
    for m, seeds in meta["train"].items():
        for sd, d in seeds.items():
            if d:
                best = d.get("best") or {}
                if isinstance(best.get("score"), float):
                    val = f"closed-loop score {best['score']:.3f}"
                else:
                    val = f"action MSE {best['metric']:.4g}" if isinstance(best.get("metric"), float) else "–"
                steps = f"{d.get('steps')} of {d['budget_steps']}" if d.get("budget_steps") else d.get("steps")
                tr_rows.append((m, sd, f"{d.get('seconds', 0):.0f}", steps, best.get("step", "–"), val))
    if tr_rows:
        parts.append(_table_html(("training run", "seed", "seconds", "steps", "best step", "best validation"),
                                 tr_rows))
    # timings
    parts.append("<h2>Timings</h2>")
    t_rows = []
    for i, run in enumerate(meta["timings"]["runs"]):
        st = ", ".join(f"{k} {v / 60:.1f} min" for k, v in run["stages"].items())
        if run.get("running") and run is not meta["timings"]["runs"][-1]:
            st += f" (stopped during {run['running']})"
        t_rows.append((i + 1, run["started"], f"{run.get('total_s', 0) / 60:.1f} min", st))
    parts.append(_table_html(("invocation", "started", "total", "stages"), t_rows))
    parts.append("<p><small>A resumed run lists each invocation; the report stage of the current one is not "
                 "included.</small></p>")
    parts.append("<h2>Machine</h2>")
    parts.append(_table_html(("", ""), list(meta["machine"].items())))
    # per configuration
    parts.append("<h2>Per configuration</h2>")
    for m in data:
        rows = []
        for split in ("heldout", "train"):
            for sd, recs in data[m][split].items():
                for r in recs:
                    sc = r.get("score")
                    rows.append((split, sd, r["config"], f"{r['radius']:.3f}", f"{r['target_distance']:.3f}",
                                 f"{sc:.3f}" if isinstance(sc, float) else "failed",
                                 _ms(r.get("inference_ms_per_step"))))
        parts.append(f"<details><summary>{html.escape(LABELS[m])}</summary>"
                     + _table_html(("split", "seed", "config", "radius", "distance", "score", "ms/step"), rows)
                     + "</details>")
    parts.append("</body></html>")
    return "\n".join(parts)
