"""How the methods act closed loop: statistics of the evaluation episodes' actions and roller paths.

Every evaluation record keeps the episode's ``actions`` ``(T, A)`` (as the agent returned them, before the env's
clip; A = roll, yaw, vertical) and ``tool_path`` ``(T + 1, 3)`` (the roller's centre from the reset on). Per method
and split, over its (seed, configuration) episodes:

- ``step_change``: mean |aₜ − aₜ₋₁| per dimension (env units, box [−1, 1]);
- ``sign_flips``: the share of consecutive steps whose action reverses sign, both beyond ``FLIP_MIN`` in magnitude
  (a roll forward then back);
- ``at_bound``: the share of steps at the env's bound (|a| ≥ 1 − 10⁻³ after the clip) per dimension;
- against the expert's episode of the same configuration (the expert agent is evaluated once; on demonstrated
  training configurations it replays the demonstration): ``path_gap`` — the roller centre's distance from the
  expert's at each step (simulator length units), its mean over steps and at the end — and ``action_gap``, mean
  |aₜ − aₜ^expert| per dimension. Closed loop, a learner that matched the expert exactly would score 0 on both.

``doughlab rollout-stats RUN``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from doughlab.evaluation.evaluate import EvaluationError

FLIP_MIN = 0.25
"""Both actions of a sign flip exceed this magnitude (env units), so dithering around 0 is not counted."""
AT_BOUND = 1.0 - 1e-3
EXPERT = "expert"


def _episodes(run: Path) -> dict[str, dict[str, dict[str, list[dict]]]]:
    """``{method: {split: {config: [records over seeds]}}}`` of the records that hold actions."""
    out: dict[str, dict[str, dict[str, list[dict]]]] = {}
    for path in sorted((run / "eval").glob("*/seed*/*/per_config.json")):
        method, split = path.parts[-4], path.parts[-2]
        try:
            records = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise EvaluationError(f"{path}: unreadable evaluation records ({e})") from None
        for r in records:
            if r.get("actions") and r.get("tool_path"):
                out.setdefault(method, {}).setdefault(split, {}).setdefault(r["config"], []).append(r)
    return out


def episode_stats(actions: np.ndarray, path: np.ndarray, expert: dict | None = None) -> dict[str, Any]:
    """The statistics of one episode (``actions (T, A)``, ``path (T+1, 3)``), and against ``expert``'s record."""
    executed = np.clip(actions, -1.0, 1.0)
    prev, cur = actions[:-1], actions[1:]
    flips = (prev * cur < 0) & (np.abs(prev) > FLIP_MIN) & (np.abs(cur) > FLIP_MIN)
    out: dict[str, Any] = {"step_change": np.abs(np.diff(actions, axis=0)).mean(0) if len(actions) > 1 else None,
                           "sign_flips": flips.mean(0) if len(actions) > 1 else None,
                           "at_bound": (np.abs(executed) >= AT_BOUND).mean(0)}
    if expert is not None:
        e_act, e_path = np.asarray(expert["actions"]), np.asarray(expert["tool_path"])
        n, m = min(len(actions), len(e_act)), min(len(path), len(e_path))
        out["action_gap"] = np.abs(actions[:n] - e_act[:n]).mean(0)
        out["path_gap"] = np.linalg.norm(path[:m] - e_path[:m], axis=1)
    return out


def _mean(values: list) -> list[float] | None:
    values = [v for v in values if v is not None]
    if not values:
        return None
    return [round(float(x), 4) for x in np.mean(np.stack(values), axis=0)]


def rollout_stats(run: str | Path, methods: list[str] | None = None,
                  expert_run: str | Path | None = None) -> dict[str, dict[str, Any]]:
    """``{method: {split: stats}}`` for the evaluated methods of the reproduce run ``run`` (all, or ``methods``):
    the module docstring's statistics as means over episodes, ``path_gap`` per step, ``path_gap_mean`` and
    ``path_gap_final``, and ``episodes``. ``expert_run``: take the expert's episodes from that run (an ablation run
    that did not evaluate the expert, on the same configurations). Raises :class:`EvaluationError` when no record
    holds actions (a run evaluated before they were recorded: evaluate it again)."""
    eps = _episodes(Path(run))
    if not eps:
        raise EvaluationError(f"{run}: no evaluation record holds actions and a roller path (evaluated before they "
                              "were recorded? evaluate again into a new OUT pointing at its demos/ and train/)")
    source = eps if expert_run is None else _episodes(Path(expert_run))
    if expert_run is not None and EXPERT not in source:
        raise EvaluationError(f"{expert_run}: no expert evaluation with actions and a roller path")
    expert = {split: {c: rs[0] for c, rs in cfgs.items()} for split, cfgs in source.get(EXPERT, {}).items()}
    out: dict[str, dict[str, Any]] = {}
    for method in methods or sorted(eps):
        if method not in eps:
            raise EvaluationError(f"{run}: no evaluation of {method!r} with actions (evaluated: {sorted(eps)})")
        for split, cfgs in sorted(eps[method].items()):
            stats = [episode_stats(np.asarray(r["actions"]), np.asarray(r["tool_path"]),
                                   None if method == EXPERT else expert.get(split, {}).get(c))
                     for c, rs in cfgs.items() for r in rs]
            row: dict[str, Any] = {"episodes": len(stats),
                                   **{k: _mean([s[k] for s in stats]) for k in ("step_change", "sign_flips",
                                                                               "at_bound")}}
            gaps = [s for s in stats if "path_gap" in s]
            if gaps:
                t = min(len(s["path_gap"]) for s in gaps)
                curve = np.mean([s["path_gap"][:t] for s in gaps], axis=0)
                row.update(action_gap=_mean([s["action_gap"] for s in gaps]), vs_expert=len(gaps),
                           path_gap=[round(float(x), 4) for x in curve],
                           path_gap_mean=round(float(curve.mean()), 4), path_gap_final=round(float(curve[-1]), 4))
            out.setdefault(method, {})[split] = row
    return out


def rollout_markdown(stats: dict[str, dict[str, Any]]) -> str:
    """One markdown table: a row per (method, split); per-dimension values as roll / yaw / vertical."""

    def dims(v: list[float] | None) -> str:
        return " / ".join(f"{x:.3f}" for x in v) if v else "–"

    lines = ["| method | split | episodes | step change | sign flips | at bound | action gap to the expert | "
             "roller path gap to the expert (mean / final) |", "|---|---|---|---|---|---|---|---|"]
    for method, splits in stats.items():
        for split, r in splits.items():
            gap = f"{r['path_gap_mean']:.4f} / {r['path_gap_final']:.4f}" if "path_gap_mean" in r else "–"
            lines.append(f"| {method} | {split} | {r['episodes']} | {dims(r['step_change'])} | "
                         f"{dims(r['sign_flips'])} | {dims(r['at_bound'])} | {dims(r.get('action_gap'))} | {gap} |")
    return "\n".join(lines) + "\n"
