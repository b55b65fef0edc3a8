"""Artifacts of a reproduction: the results table (md/json/csv; made by :mod:`doughlab.evaluation.tables`),
heatmaps, contact sheet, rollouts, HTML.

``results.json`` maps each method (``expert``, ``bc``, ``bc-gaussian``, ``ibc-dfo``, ``ibc-langevin``,
``sac``) to ``heldout_mean``, ``heldout_std``, ``heldout_ci95``, ``heldout_n``, ``train_mean``,
``train_std``, ``train_ci95``, ``train_n``, ``seed_std`` per split, ``inference_ms_per_step``,
``paper_mean``/``paper_std`` (null where the paper reports nothing), ``per_seed`` means and, for an imitation
learner, ``training`` (did the budget suffice: :mod:`doughlab.evaluation.convergence`).
``_comparisons`` lists paired differences between rows (:mod:`doughlab.evaluation.comparisons`).
The run's settings, machine and timings go to ``run.json``. Means and stds are over all (configuration,
seed) scores (:mod:`doughlab.evaluation.stats`).
"""

from __future__ import annotations

import html
from pathlib import Path
from typing import Any

import numpy as np

from doughlab.evaluation.comparisons import interval_text, verdict
from doughlab.evaluation.convergence import add_evaluated_scores, convergence, convergence_rows
from doughlab.evaluation.figures import contact_sheet, heatmap, heatmap_grid, learning_curves, score_range
from doughlab.evaluation.tables import (
    TABLE_HEADER,
    build_results,
    fmt_ms,
    per_config_scores,
    results_csv,
    results_markdown,
    table_rows,
)
from doughlab.io import copy_file, write_json, write_text

__all__ = ["build_results", "report_html", "table_rows", "write_all", "write_figures", "write_heatmaps", "write_tables"]


def _all_records(data: dict[str, Any], m: str) -> list[dict]:
    return [r for split in ("heldout", "train") for recs in data[m][split].values() for r in recs]


def write_heatmaps(out: Path, data: dict[str, Any], results: dict[str, Any], preset: str) -> dict[str, Any]:
    """Every method's heatmap, one colour scale for all (needs the scores only); returns their relative paths."""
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
    return arts


def write_figures(out: Path, data: dict[str, Any], results: dict[str, Any], preset: str,
                  contact_configs: int) -> dict[str, Any]:
    """Heatmaps, contact sheet and rollout videos (these two need the evaluations' files); returns their
    relative paths."""
    arts = write_heatmaps(out, data, results, preset)
    present = [m for m in results["methods"] if m in data]
    LABELS = {m: results["methods"][m]["label"] for m in present}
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
    write_tables(out, results, data, meta, write_figures(out, data, results, s["preset"], s["contact_configs"]))


def write_tables(out: Path, results: dict[str, Any], data: dict[str, Any], meta: dict[str, Any],
                 arts: dict[str, Any]) -> None:
    """The learning curves, ``results.json|csv|md``, ``per_config_scores.json``, ``run.json`` and
    ``report.html`` (with the figures ``arts`` already written)."""
    curves = meta.get("learning_curves") or {}
    scores = per_config_scores(data, list(results["methods"]))
    conv = convergence(curves)
    add_evaluated_scores(conv, scores)
    for m, c in conv.items():
        if m in results["methods"]:
            results["methods"][m]["training"] = c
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
    write_json(out / "per_config_scores.json", scores)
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
    return notes.split("\n\nDid the budget suffice", 1)[0].split("\n\nPaired differences", 1)[0].replace("**", "")


def _comparisons_html(results: dict[str, Any]) -> list[str]:
    rows = results.get("comparisons") or []
    if not rows:
        return []
    label = {m: r["label"] for m, r in results["methods"].items()}
    body = [(f"{label.get(r['a'], r['a'])} − {label.get(r['b'], r['b'])}", r["split"],
             f"{r['mean']:+.2f} {interval_text(r['ci95'])}", r["n"], verdict(r),
             interval_text(r.get("ci95_seeds")), verdict(r, "_seeds")) for r in rows]
    return ["<h3>Paired differences</h3>", "<p>Score of A minus score of B on the same configurations and seeds; "
            "95 % CI by the table's bootstrap, and Student's t over the per-seed mean differences (the seed as "
            "the unit; none with one seed).</p>",
            _table_html(("A − B", "split", "mean [95 % CI]", "pairs", "CI excludes 0", "over seeds (t)",
                         "t excludes 0"), body)]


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
    conv = convergence_rows({m: r["training"] for m, r in results["methods"].items() if r.get("training")},
                            {m: r["label"] for m, r in results["methods"].items()})
    if conv:
        parts += ["<h3>Did the budget suffice?</h3>", "<p>Budget-bound: the run used its whole budget and its best "
                  "checkpoint is within its last validation interval (still improving).</p>",
                  _table_html(("method", "runs", "stopped by the plateau", "budget-bound",
                               "best at the first validation", "best step / steps",
                               "largest validation swing", "validation − held-out"), conv)]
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
    sac = "" if meta.get("sac_steps") is None else f" SAC environment steps: {meta['sac_steps']}."
    parts.append(f"<p>Demonstrations: {meta['demos'].get('episodes')} episodes, {meta['demos'].get('steps')} steps."
                 f"{sac}</p>")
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
                                 fmt_ms(r.get("inference_ms_per_step"))))
        parts.append(f"<details><summary>{html.escape(LABELS[m])}</summary>"
                     + _table_html(("split", "seed", "config", "radius", "distance", "score", "ms/step"), rows)
                     + "</details>")
    parts.append("</body></html>")
    return "\n".join(parts)
