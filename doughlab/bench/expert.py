"""`doughlab bench expert`: cost and quality of expert demonstrations, and what the warm start buys.

For each of ``configs`` training configurations (spread over the 125) it optimises from the scripted
warm start and from zero actions for ``iterations`` Adam steps, scoring the best plan in the env
every ``score_every`` iterations. Reported: seconds per demonstration, mean scores, and for each
configuration the first iteration at which each initialisation reaches the *warm start's final score*
(None if never) — the iterations the warm start saves. With ``--batch B`` (:func:`run_batch_bench`) it
measures the batched expert instead: seconds per demonstration and scores, batched vs one at a time.
"""

from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from doughlab.expert.batch import optimize_batch
from doughlab.expert.optimize import expert_settings, optimize_actions, scored_at
from doughlab.machine import machine_info
from doughlab.tasks import get_preset, train_configs


def _first_reaching(curve: list[tuple[int, float]], level: float) -> int | None:
    return next((it for it, s in curve if s >= level - 1e-9), None)


def run_expert_bench(preset: str = "tiny", configs: int = 4, iterations: int | None = None,
                     score_every: int | None = None, lr: float | None = None) -> dict:
    torch.set_num_threads(1)
    p = get_preset(preset)
    base = expert_settings(p, iterations=iterations, lr=lr)
    every = score_every or max(1, base.iterations // 6)
    rows = []
    for cfg in spread_train_configs(configs):
        row = {"config": cfg.name}
        for init in ("scripted", "zero"):
            t0 = time.perf_counter()
            r = optimize_actions(cfg, p, replace(base, init=init, score_every=every))
            row[init] = {"score": r.score, "init_score": r.init_score, "seconds": time.perf_counter() - t0,
                         "score_curve": [(0, r.init_score), *r.score_curve], "best_loss": r.best_loss}
        level = row["scripted"]["score"]
        row["iterations_to_warm_final"] = {k: _first_reaching(row[k]["score_curve"], level)
                                           for k in ("scripted", "zero")}
        rows.append(row)
    mean = lambda k, f: float(np.mean([r[k][f] for r in rows]))  # noqa: E731
    return {"preset": p.name, "iterations": base.iterations, "lr": base.lr, "configs": len(rows),
            "seconds_per_demo": mean("scripted", "seconds"), "score_mean_scripted_init": mean("scripted", "score"),
            "score_mean_zero_init": mean("zero", "score"), "warm_start_score_mean": mean("scripted", "init_score"),
            "zero_reached_warm_final": sum(r["iterations_to_warm_final"]["zero"] is not None for r in rows),
            "rows": rows}


def spread_train_configs(n: int) -> list:
    """``n`` training configurations evenly spaced over the 125 (first and last included; none for 0)."""
    pool = train_configs()
    return [pool[i] for i in np.linspace(0, len(pool) - 1, n).round().astype(int)]


def scored_iterations(iterations: int, every: int) -> list[int]:
    """The iterations the expert scores at ``score_every`` = ``every``: 0 (the warm start), then those of
    :func:`~doughlab.expert.optimize.scored_at`."""
    return [0] + [i for i in range(1, iterations + 1) if scored_at(i, iterations, every)]


def sparser_scoring(rows: list[dict], iterations: int, phase_seconds: dict[str, float], seconds_per_scoring: float,
                    budgets: tuple[int, ...] | None = None, everies: tuple[int, ...] = (1, 2, 3, 4, 5)) -> dict:
    """What a shorter run or sparser scoring would have kept, from a run scored at every iteration.

    The Adam iterates do not depend on when they are scored, so the best-by-score plan of a run of T ≤
    ``iterations`` iterations scored every k is the best of this run's scores at :func:`scored_iterations` (T, k).
    Per (T, k): ``mean`` best score over the configurations, ``per_config``, ``scorings`` (warm start included)
    and ``seconds_per_demo`` estimated from this run's per-pass costs (setup + (T+1) forward and loss passes + T
    backward passes + the scorings). ``rows``: the bench's rows (``batched.score_curve`` with every iteration);
    ``budgets``: the T (default 10, 20, 30, 40, 60 below ``iterations``, and ``iterations``)."""
    curves = [dict((int(i), float(v)) for i, v in r["batched"]["score_curve"]) for r in rows]
    missing = [i for i in range(iterations + 1) if any(i not in c for c in curves)]
    if missing:
        raise ValueError(f"sparser_scoring needs a score at every iteration; none at {missing[:5]}")
    ph = phase_seconds
    fwd = (ph.get("forward", 0.0) + ph.get("loss", 0.0)) / (iterations + 1)
    bwd = ph.get("backward", 0.0) / max(iterations, 1)
    out: dict[str, dict] = {}
    if budgets is None:
        budgets = (*(t for t in (10, 20, 30, 40, 60) if t < iterations), iterations)
    for T in (t for t in budgets if t <= iterations):
        for k in everies:
            its = scored_iterations(T, k)
            best = [max(c[i] for i in its) for c in curves]
            out[f"T{T}_every{k}"] = {"iterations": T, "score_every": k, "mean": float(np.mean(best)),
                                     "per_config": best, "scorings": len(its),
                                     "seconds_per_demo": ph.get("setup", 0.0) + (T + 1) * fwd + T * bwd
                                     + len(its) * seconds_per_scoring}
    return out


def _write(path, result: dict) -> None:
    if path is not None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(result, indent=2))


def run_batch_bench(preset: str = "tiny", configs: int = 4, batch: int = 4, iterations: int | None = None,
                    score_every: int | None = None, lr: float | None = None, sequential: bool = True,
                    json_path: str | Path | None = None, emd_weight: float | None = None,
                    softness: float | None = None, reset_at_bounds: bool | None = None) -> dict:
    """The batched expert against one configuration at a time, same warm start and iterations.

    ``configs`` training configurations (spread over the 125) are optimised ``batch`` at a time by
    :func:`~doughlab.expert.optimize_batch`; with ``sequential`` also one at a time by
    :func:`~doughlab.expert.optimize_actions`. ``seconds_per_demo``: wall seconds of this one-core
    process per demonstration (optimisation and scoring, as ``demos generate`` spends them before the
    replay); ``cpu_seconds_per_demo``: the process's CPU seconds (less sensitive to a loaded machine).
    The JSON at ``json_path`` is rewritten after every scoring, so an interrupted run keeps its curve.
    ``emd_weight``, ``softness``, ``reset_at_bounds``: the expert's EMD loss term, contact softness and projected
    Adam (:class:`~doughlab.expert.ExpertSettings`).
    """
    if batch < 1 or configs < 1:
        raise ValueError(f"batch and configs must be ≥ 1, got batch={batch}, configs={configs}")
    torch.set_num_threads(1)
    p = get_preset(preset)
    s = expert_settings(p, iterations=iterations, lr=lr, score_every=score_every, emd_weight=emd_weight,
                        softness=softness, reset_at_bounds=reset_at_bounds)
    chosen = spread_train_configs(configs)
    rows = [{"config": c.name, "batched": {"score_curve": []}} for c in chosen]
    result = {"preset": p.name, "iterations": s.iterations, "lr": s.lr, "score_every": s.score_every,
              "emd_weight": s.emd_weight, "softness": s.loss_preset(p).opt_softness,
              "select": s.select, "init": s.init, "reset_at_bounds": s.reset_at_bounds,
              "configs": len(chosen), "batch": batch, "rows": rows,
              "complete": False, "host": machine_info()}
    t_wall, t_cpu = time.perf_counter(), time.process_time()
    timings: dict[str, float] = {}
    for start in range(0, len(chosen), batch):
        group = chosen[start:start + batch]

        def progress(it, losses, scores, start=start):
            if scores is not None:
                for b, sc in enumerate(scores):
                    rows[start + b]["batched"]["score_curve"].append((it, float(sc)))
                _write(json_path, result)

        for b, r in enumerate(optimize_batch(group, p, s, callback=progress, timings=timings)):
            rows[start + b]["batched"] = {"score": r.score, "init_score": r.init_score, "best_iteration":
                                          r.best_iteration, "best_loss": r.best_loss, "loss_curve": r.loss_curve,
                                          "score_curve": [(0, r.init_score), *r.score_curve]}
    result["seconds_per_demo"] = (time.perf_counter() - t_wall) / len(chosen)
    result["cpu_seconds_per_demo"] = (time.process_time() - t_cpu) / len(chosen)
    n = len(chosen)
    result["phase_seconds_per_demo"] = {k: v / n for k, v in timings.items()}
    n_scores = len(rows[0]["batched"]["score_curve"])  # the warm start's and each scored iterate's
    result["seconds_per_iteration_per_demo"] = sum(timings.get(k, 0.0) for k in ("forward", "loss", "backward")) \
        / n / max(s.iterations, 1)
    result["seconds_per_scoring_per_demo"] = timings.get("score", 0.0) / n / n_scores
    result["score_mean"] = float(np.mean([r["batched"]["score"] for r in rows]))
    curves = np.array([[sc for _, sc in r["batched"]["score_curve"]] for r in rows])
    its = [it for it, _ in rows[0]["batched"]["score_curve"]]
    result["mean_score_curve"] = [(it, float(v)) for it, v in zip(its, curves.mean(0), strict=True)]
    result["mean_best_so_far_curve"] = [(it, float(v)) for it, v in
                                        zip(its, np.maximum.accumulate(curves, axis=1).mean(0), strict=True)]
    if s.score_every == 1:
        result["sparser_scoring"] = sparser_scoring(rows, s.iterations, result["phase_seconds_per_demo"],
                                                    result["seconds_per_scoring_per_demo"])
    _write(json_path, result)
    if sequential:
        t_wall, t_cpu = time.perf_counter(), time.process_time()
        for row, cfg in zip(rows, chosen, strict=True):
            r = optimize_actions(cfg, p, s)
            row["one_at_a_time"] = {"score": r.score, "init_score": r.init_score, "best_iteration": r.best_iteration,
                                    "best_loss": r.best_loss, "loss_curve": r.loss_curve,
                                    "score_curve": [(0, r.init_score), *r.score_curve]}
            row["score_diff"] = row["batched"]["score"] - r.score
            row["first_loss_rel_diff"] = abs(row["batched"]["loss_curve"][0] - r.loss_curve[0]) / r.loss_curve[0]
        result["seconds_per_demo_one_at_a_time"] = (time.perf_counter() - t_wall) / len(chosen)
        result["cpu_seconds_per_demo_one_at_a_time"] = (time.process_time() - t_cpu) / len(chosen)
        result["score_mean_one_at_a_time"] = float(np.mean([r["one_at_a_time"]["score"] for r in rows]))
        result["score_max_abs_diff"] = float(max(abs(r["score_diff"]) for r in rows))
    result["complete"] = True
    _write(json_path, result)
    return result
