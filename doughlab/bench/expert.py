"""`doughlab bench expert`: cost and quality of expert demonstrations, and what the warm start buys.

For each of ``configs`` training configurations (spread over the 125) it optimises from the scripted
warm start and from zero actions for ``iterations`` Adam steps, scoring the best plan in the env
every ``score_every`` iterations. Reported: seconds per demonstration, mean scores, and for each
configuration the first iteration at which each initialisation reaches the *warm start's final score*
(None if never) — the iterations the warm start saves.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import torch

from doughlab.expert.optimize import expert_settings, optimize_actions
from doughlab.tasks import get_preset, train_configs


def _first_reaching(curve: list[tuple[int, float]], level: float) -> int | None:
    return next((it for it, s in curve if s >= level - 1e-9), None)


def run_expert_bench(preset: str = "tiny", configs: int = 4, iterations: int | None = None,
                     score_every: int | None = None, lr: float | None = None) -> dict:
    torch.set_num_threads(1)
    p = get_preset(preset)
    base = expert_settings(p, iterations=iterations, lr=lr)
    every = score_every or max(1, base.iterations // 6)
    pool = train_configs()
    chosen = [pool[i] for i in np.linspace(0, len(pool) - 1, configs).round().astype(int)]
    rows = []
    for cfg in chosen:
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
