"""`doughlab bench departures`: what the task's departures from PlasticineLab's RollingPin do.

Each variant is the preset with one setting moved to (or toward) PlasticineLab's (:data:`VARIANTS`). For
each variant and configuration the expert (the preset's settings) optimises the plan from the scripted
warm start; the plan is then replayed open loop ``draws`` times with Gaussian noise of standard deviation
σ added to every action component (clipped to [−1, 1]). The expert's score says what the variant does to
the demonstrations; the score lost under noise says what a learner's small action error costs in it
(σ = 0.1 and 0.3 bracket BC's: its final training loss at ``quick``, an MSE of ≈ 0.04 in normalised units,
is an RMSE of ≈ 0.2 in action units). Every variant gets the same noise draws for a configuration.

Work items run in ``workers`` processes; the JSON at ``json_path`` is rewritten after every item and
finished items are skipped when the same command runs again, so an interrupted run resumes.
"""

from __future__ import annotations

import json
import math
import platform
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from doughlab.bench.expert import spread_train_configs
from doughlab.evaluation.stats import bootstrap_ci
from doughlab.io import write_json
from doughlab.machine import machine_info
from doughlab.tasks import Preset, get_preset, heldout_configs

PL_SUPPORT_SHARE = 1.7e-4
"""PlasticineLab's support threshold (absolute grid mass 1e-4 at its total mass ≈ 0.6) as a share of the mass."""

VARIANTS: dict[str, tuple[str, Callable[[Preset], dict[str, Any]]]] = {
    "base": ("this project's preset", lambda p: {}),
    "vertical-half": ("half the vertical travel per episode (0.3 instead of 0.6; PL's 0.05 would not reach "
                      "the disc from the canonical start)",
                      lambda p: {"vertical_per_episode": 0.5 * p.vertical_per_episode}),
    "support-pl": ("PL's target support (nodes above ≈1.7e-4 of the mass instead of 1e-6: a smaller zero-SDF "
                   "zone)", lambda p: {"support_threshold": PL_SUPPORT_SHARE}),
    "episode-2x": ("twice the simulated time per env step (substeps ×2): roll, yaw and vertical speeds halved, "
                   "PL's episode time", lambda p: {"substeps": 2 * p.substeps}),
}
NOISE_SIGMAS = (0.1, 0.3)


def variant_preset(preset: str | Preset, variant: str) -> Preset:
    """The preset with ``variant``'s change applied (``base``: unchanged)."""
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; choose from {', '.join(VARIANTS)}")
    p = get_preset(preset)
    return p.with_(**VARIANTS[variant][1](p))


def _configs(n_train: int, n_heldout: int) -> list:
    return spread_train_configs(n_train) + heldout_configs()[:n_heldout]


def _item(args: tuple) -> dict:
    """One (variant, configuration): expert plan, its score, the warm start's, and noisy replays."""
    import torch

    from doughlab.expert.optimize import env_score, expert_settings, optimize_actions
    from doughlab.tasks import make_target

    torch.set_num_threads(1)
    preset, variant, config, sigmas, draws, seed = args
    p = variant_preset(preset, variant)
    t0 = time.perf_counter()
    r = optimize_actions(config, p, expert_settings(p))
    seconds = time.perf_counter() - t0
    rng = np.random.default_rng([seed, int(config.name.split("-")[-1]), config.name.startswith("heldout")])
    noisy = {str(s): [env_score(config, np.clip(r.actions + rng.normal(0.0, s, r.actions.shape), -1, 1), p)
                      for _ in range(draws)] for s in sigmas}
    support = int((make_target(config, p).sdf == 0).sum())
    return {"variant": variant, "config": config.name, "split": config.name.split("-")[0], "score": r.score,
            "warm_start_score": r.init_score, "best_iteration": r.best_iteration, "expert_seconds": seconds,
            "noisy_scores": noisy, "support_nodes": support}


def _paired(rows: list[dict], variant: str, key: Callable[[dict], float]) -> dict | None:
    """Mean difference variant − base over the configurations both have, with the study's bootstrap 95 % CI
    (:func:`doughlab.evaluation.stats.bootstrap_ci`, over configurations)."""
    base = {r["config"]: key(r) for r in rows if r["variant"] == "base"}
    pairs = [(key(r), base[r["config"]]) for r in rows if r["variant"] == variant and r["config"] in base]
    if variant == "base" or not pairs:
        return None
    d = np.array([a - b for a, b in pairs])
    return {"mean": float(d.mean()), "ci95": list(bootstrap_ci(d[None])), "pairs": len(d)}


def summarize(rows: list[dict]) -> dict[str, dict]:
    """Per variant: mean expert score (all, train, held-out), warm start, score lost under each noise σ,
    and paired differences against ``base``."""
    out = {}
    for v in dict.fromkeys(r["variant"] for r in rows):
        mine = [r for r in rows if r["variant"] == v]
        mean = lambda f, rs=mine: float(np.mean([f(r) for r in rs])) if rs else math.nan  # noqa: E731
        sigmas = mine[0]["noisy_scores"].keys()
        lost = {s: (lambda r, s=s: r["score"] - float(np.mean(r["noisy_scores"][s]))) for s in sigmas}
        out[v] = {"description": VARIANTS[v][0], "configs": len(mine), "expert_score": mean(lambda r: r["score"]),
                  "expert_score_train": mean(lambda r: r["score"], [r for r in mine if r["split"] == "train"]),
                  "expert_score_heldout": mean(lambda r: r["score"], [r for r in mine if r["split"] == "heldout"]),
                  "warm_start_score": mean(lambda r: r["warm_start_score"]),
                  "expert_seconds": mean(lambda r: r["expert_seconds"]),
                  "support_nodes": mean(lambda r: r["support_nodes"]),
                  "score_lost_to_noise": {s: mean(f) for s, f in lost.items()},
                  "expert_score_vs_base": _paired(rows, v, lambda r: r["score"]),
                  "noise_loss_vs_base": {s: _paired(rows, v, f) for s, f in lost.items()}}
    return out


def run_departures_bench(preset: str = "quick", variants: tuple[str, ...] = tuple(VARIANTS), train: int = 6,
                         heldout: int = 4, sigmas: tuple[float, ...] = NOISE_SIGMAS, draws: int = 4,
                         workers: int = 1, seed: int = 0, json_path: str | Path | None = None,
                         progress: Callable[[dict], None] | None = None) -> dict:
    """Expert score and noise sensitivity per variant over ``train`` training configurations (spread over
    the 125) and the first ``heldout`` held-out ones; resumes from ``json_path`` when it holds the same
    settings."""
    from doughlab.parallel import make_executor

    if not variants or train < 0 or heldout < 0 or draws < 1:
        raise ValueError("train and heldout must be ≥ 0, draws ≥ 1, and at least one variant given")
    for v in variants:
        variant_preset(preset, v)  # unknown names fail before any work
    settings = {"preset": get_preset(preset).name, "sigmas": list(sigmas), "draws": draws, "seed": seed}
    rows: list[dict] = []
    if json_path and Path(json_path).exists():
        old = json.loads(Path(json_path).read_text())
        if old.get("settings") == settings:
            rows = old.get("rows", [])
    done = {(r["variant"], r["config"]) for r in rows}
    items = [(preset, v, c, tuple(sigmas), draws, seed) for v in variants for c in _configs(train, heldout)
             if (v, c.name) not in done]
    t0, host = time.perf_counter(), machine_info()

    def result() -> dict:
        return {"settings": settings, "machine": f"{platform.machine()}, {workers} worker(s)", "host": host,
                "wall_seconds_this_run": time.perf_counter() - t0, "variants": summarize(rows), "rows": rows}

    with make_executor("local", workers=workers) as ex:
        for _, row in ex.imap_unordered(_item, items):
            rows.append(row)
            if json_path:
                write_json(json_path, result(), indent=2)
            if progress:
                progress(row)
    return result()
