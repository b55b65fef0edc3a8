"""Open-loop check of a trained policy on its run's own validation (or training) observations.

For every learner: how far its actions lie from the demonstrated ones, per action dimension, in the normalized
units of its action box ([−1, 1] spans the demonstrated range plus the margin). For the implicit learners also
whether the sampler finds the minimum of the learned energy: the same observations searched exhaustively
(:func:`doughlab.policies.samplers.grid_argmin`, a regular grid of the box refined once), and

- ``energy_gap`` = E(sampler's action) − E(grid minimum): ≈ 0 when the search is not what limits the learner
  (energies are InfoNCE logits, temperature 1: a gap g is a factor eᵍ in the model's probability);
- ``demo_gap`` = E(demonstrated action) − E(grid minimum): how far above its own minimum the energy puts the expert;
- ``sampler_to_grid`` / ``grid_error`` / ``action_error``: mean |Δa| per dimension between the sampler's action and
  the grid's, the grid's and the demonstration's, the sampler's and the demonstration's;
- ``large_error_share`` (and ``grid_large_error_share``): the share of observations whose error in a dimension
  exceeds :data:`LARGE_ERROR` — another mode of the demonstrations (a roll the other way), not an imprecise one;
- ``resample_spread``: mean |Δa| between two queries of the same observation (the sampler's own randomness; 0 for
  the deterministic explicit learners), ``jitter_sensitivity``: between the observation and the same one with
  N(0, ``jitter_std``) noise on every cloud point — how far a sensor's worth of noise moves the action;
- ``at_bound`` / ``demo_at_bound``: the share of the learner's / the demonstrations' actions at the env's bound ±1
  (env units, after its clip), per dimension.

When IBC scores below explicit BC, this says whether the energy is wrong or the search. ``doughlab search-check``.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import torch

from doughlab.policies.base import Policy, load_policy, read_checkpoint_meta
from doughlab.policies.data import load_run_split
from doughlab.policies.implicit import CANDIDATE_BUDGET, ImplicitPolicy
from doughlab.policies.samplers import check_grid, grid_argmin
from doughlab.policies.train import TrainDataError, jitter_clouds

LARGE_ERROR = 0.5
"""An action error above this (a quarter of the normalized box) counts as a large one: another mode, not noise."""
JITTER_STD = 0.0025
"""Default std of the N(0, σ) noise on every cloud point for ``jitter_sensitivity`` (simulator length units: half the
clouds' point spacing at ``quick``, the cloud-jitter ablation's)."""
AT_BOUND = 1.0 - 1e-3
"""An action (env units, after the env's clip) at least this large in magnitude is at the env's bound."""
GAP_TOL = 0.1
"""An energy gap above this (a factor e^0.1 ≈ 1.1 in probability) counts as a search that stopped short."""


def _mean_abs(d: torch.Tensor) -> list[float]:
    return [round(float(x), 4) for x in d.abs().mean(0)]


def _at_bound(policy: Policy, a: torch.Tensor) -> list[float]:
    """The share of the normalized actions ``a`` that land on the env's bound ±1 in its own units (after its clip)."""
    env = policy.normalizer.unnormalize_action(a).clamp(-1.0, 1.0)
    return [round(float(x), 4) for x in (env.abs() >= AT_BOUND).float().mean(0)]


def _share_large(d: torch.Tensor) -> list[float]:
    return [round(float(x), 4) for x in (d.abs() > LARGE_ERROR).float().mean(0)]


@torch.no_grad()
def check_policy(policy: Policy, obs: Any, actions: torch.Tensor, grid_points: int = 41, batch: int = 16,
                 seed: int = 0, jitter_std: float = JITTER_STD) -> dict[str, Any]:
    """The open-loop check of ``policy`` on observations ``obs`` with demonstrated actions ``(N, H·A)`` (raw units):
    the keys of the module docstring (``grid`` None for an explicit learner or ``grid_points`` 0), the
    ``observations`` count and the milliseconds per observation of the sampler (``ms_per_obs``) and the grid."""
    policy.eval()
    gen = torch.Generator(device=policy.device).manual_seed(seed)
    noise = torch.Generator().manual_seed(seed + 1)
    implicit = isinstance(policy, ImplicitPolicy) and grid_points > 0
    if implicit:
        check_grid(grid_points, policy.action_dim)
    act, again, jittered, grid, e_act, e_grid, e_demo = [], [], [], [], [], [], []
    t_act = t_grid = 0.0
    demo = policy.prepare_action(actions)
    n = len(demo)
    for start in range(0, n, batch):
        idx = torch.arange(start, min(n, start + batch))
        part = {k: v[idx] for k, v in obs.items()} if isinstance(obs, dict) else obs[idx]
        x, _ = policy.prepare_obs(part)
        with policy.ema_weights():
            feats = policy.encoder(x)
            t0 = time.perf_counter()
            a = policy._act(feats, gen)
            t_act += time.perf_counter() - t0
            act.append(a)
            again.append(policy._act(feats, gen))
            xj, _ = policy.prepare_obs(jitter_clouds(part, jitter_std, noise))
            jittered.append(policy._act(policy.encoder(xj), gen))
            if implicit:
                e_fn = policy.energy_fn(feats)
                t0 = time.perf_counter()
                g = grid_argmin(e_fn, len(idx), policy.action_dim, grid_points, policy.device,
                                chunk=max(1, CANDIDATE_BUDGET // len(idx)))
                t_grid += time.perf_counter() - t0
                grid.append(g)
                e = e_fn(torch.stack([a, g, demo[idx]], 1))  # (b, 3)
                e_act.append(e[:, 0])
                e_grid.append(e[:, 1])
                e_demo.append(e[:, 2])
    a = torch.cat(act)
    out: dict[str, Any] = {"kind": policy.kind, "setting": policy.setting.name, "observations": n,
                           "ms_per_obs": round(1e3 * t_act / n, 2), "action_error": _mean_abs(a - demo),
                           "large_error_share": _share_large(a - demo),
                           "resample_spread": _mean_abs(a - torch.cat(again)),
                           "jitter_sensitivity": _mean_abs(a - torch.cat(jittered)), "jitter_std": jitter_std,
                           "at_bound": _at_bound(policy, a), "demo_at_bound": _at_bound(policy, demo), "grid": None}
    if implicit:
        g, gap, demo_gap = torch.cat(grid), torch.cat(e_act) - torch.cat(e_grid), torch.cat(e_demo) - torch.cat(e_grid)
        out["grid"] = {"points": grid_points, "ms_per_obs": round(1e3 * t_grid / n, 2),
                       "energy_gap_mean": round(float(gap.mean()), 4), "energy_gap_max": round(float(gap.max()), 4),
                       "share_gap_above_tol": round(float((gap > GAP_TOL).float().mean()), 4), "gap_tol": GAP_TOL,
                       "demo_gap_mean": round(float(demo_gap.mean()), 4),
                       "sampler_to_grid": _mean_abs(a - g), "grid_error": _mean_abs(g - demo),
                       "grid_large_error_share": _share_large(g - demo)}
    return out


def check_run(run_dir: str | Path, split: str = "val", grid_points: int = 41, max_obs: int = 60,
              checkpoint: str = "best", data: str | Path | None = None, seed: int = 0,
              jitter_std: float = JITTER_STD) -> dict[str, Any]:
    """:func:`check_policy` of the ``checkpoint`` (``best``/``last``) of the training run ``run_dir`` on up to
    ``max_obs`` observations spread evenly over its ``split`` episodes (``data``: the store, if it moved)."""
    policy = load_policy(Path(run_dir) / checkpoint)
    ds = load_run_split(run_dir, split, policy.setting, data)
    idx = torch.linspace(0, len(ds) - 1, min(max_obs, len(ds))).round().long().unique()
    obs, actions = ds.take(idx)
    return {"run": str(run_dir), "checkpoint": checkpoint, "split": split,
            **check_policy(policy, obs, actions, grid_points, seed=seed, jitter_std=jitter_std)}


def _check_item(item: tuple) -> dict[str, Any]:
    run_dir, kwargs = item
    return check_run(run_dir, **kwargs)


def check_runs(runs: list[str | Path], workers: int = 1, **kwargs: Any) -> list[dict[str, Any]]:
    """:func:`check_run` (its keyword arguments ``kwargs``) of every run in ``runs``, in ``workers`` processes, in
    the order given. Each run's checkpoint and log are checked here first, so a wrong directory is one
    :class:`~doughlab.policies.base.CheckpointError` or :class:`TrainDataError` before any work starts."""
    from doughlab.parallel import make_executor

    for r in runs:
        read_checkpoint_meta(Path(r) / kwargs.get("checkpoint", "best"))
        if not (Path(r) / "train_log.json").is_file():
            raise TrainDataError(f"{r} holds no train_log.json (a doughlab train run directory)")
    out: list[dict[str, Any] | None] = [None] * len(runs)
    with make_executor("local", workers=min(workers, max(1, len(runs)))) as ex:
        for i, result in ex.imap_unordered(_check_item, [(str(r), kwargs) for r in runs]):
            out[i] = result
    return out  # type: ignore[return-value]


def summarize(checks: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per (kind, setting, split): the runs' mean of every number of :func:`check_policy` (lists per dimension)."""
    groups: dict[str, list[dict[str, Any]]] = {}
    for c in checks:
        groups.setdefault(f"{c['kind']} ({c['setting']}, {c['split']})", []).append(c)

    def mean(values: list[Any]) -> Any:
        if isinstance(values[0], list):
            return [round(sum(v) / len(v), 4) for v in zip(*values, strict=True)]
        return round(sum(values) / len(values), 4)

    out = {}
    for label, runs in groups.items():
        row: dict[str, Any] = {"runs": len(runs), "action_error": mean([r["action_error"] for r in runs]),
                               **{k: mean([r[k] for r in runs])
                                  for k in ("large_error_share", "resample_spread", "jitter_sensitivity", "at_bound",
                                            "demo_at_bound")},
                               "ms_per_obs": mean([r["ms_per_obs"] for r in runs])}
        grids = [r["grid"] for r in runs if r["grid"]]
        if len(grids) == len(runs):
            row["grid"] = {k: mean([g[k] for g in grids]) for k in grids[0] if k not in ("points", "gap_tol")}
            row["grid"]["points"] = grids[0]["points"]
        out[label] = row
    return out
