"""Training on a demonstration store (the only module of ``policies`` that imports ``doughlab.data``).

:func:`load_demo_splits` holds out whole *configurations* for validation (every episode of a validation
configuration); :func:`train_from_store` is what ``doughlab train`` runs: check the data, build (or resume) the
policy, train with the checkpoint chosen by closed-loop normalized EMD on validation configurations.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from doughlab.policies.base import CheckpointError, Policy, load_policy, override_config, read_checkpoint_meta
from doughlab.policies.overrides import setting_keys
from doughlab.policies.presets import default_config
from doughlab.policies.runner import rollout_scores
from doughlab.policies.setting import SETTINGS, Setting
from doughlab.policies.train import ArrayDataset, TrainConfig, TrainDataError, build_policy, check_dataset, train


def split_configurations(names: list[str], val_fraction: float, seed: int = 0) -> tuple[list[str], list[str]]:
    """Distinct configuration names → (training, validation) names, a seeded split with at least one validation
    configuration when ``val_fraction > 0`` and there are two or more."""
    distinct = sorted(set(names))
    n = len(distinct)
    n_val = 0 if val_fraction <= 0 or n < 2 else min(n - 1, max(1, round(n * val_fraction)))
    perm = torch.randperm(n, generator=torch.Generator().manual_seed(seed)).tolist()
    val = sorted(distinct[i] for i in perm[:n_val])
    return sorted(set(distinct) - set(val)), val


def load_demo_splits(path: str | Path, val_fraction: float = 0.1, seed: int = 0, setting: Setting | None = None,
                     episodes: int | None = None) -> tuple[ArrayDataset, ArrayDataset | None, dict[str, Any]]:
    """Train/validation datasets (windows of ``setting``) of the store at ``path``, split by configuration.

    A seeded ``val_fraction`` of the distinct configurations is held out with all of its episodes, so no
    validation configuration is also a training one. ``info`` lists the episodes and configuration names of
    both sides, ``val_configs`` (one configuration dict per validation configuration, for rollouts) and
    ``config_dicts`` (name → configuration dict of every stored configuration). ``episodes``: use only the
    store's first that many episodes (None: all).
    Raises :class:`TrainDataError` for a missing or empty store, or one the data layer refuses.
    """
    from doughlab.data import DatasetError, DemoDataset, DemoStore, config_name

    s = setting or SETTINGS["single-frame"]
    p = Path(path)
    if not p.exists():
        raise TrainDataError(f"no demonstration store at {p} (the directory does not exist)")
    try:
        with DemoStore(p, mode="r") as store:
            n = store.n_episodes
            if episodes is not None:
                if not 1 <= episodes <= n:
                    raise TrainDataError(f"{p}: cannot train on the first {episodes} episodes of a store of {n}")
                n = episodes
            metas = [store.meta(i) for i in range(n)]
        if n == 0:
            raise TrainDataError(f"{p}: the demonstration store has no episodes")
        names = [config_name(m, default=f"episode-{i}") for i, m in enumerate(metas)]
        train_names, val_names = split_configurations(names, val_fraction, seed)
        val_set = set(val_names)
        val_eps = [i for i, nm in enumerate(names) if nm in val_set]
        train_eps = [i for i, nm in enumerate(names) if nm not in val_set]
        window = dict(obs_frames=s.obs_frames, prev_actions=s.prev_actions, chunk=s.chunk)
        tr = DemoDataset(p, episodes=train_eps, **window)
        va = DemoDataset(p, episodes=val_eps, **window) if val_eps else None
    except DatasetError as e:
        raise TrainDataError(str(e)) from e
    config_dicts = {}
    for nm, meta in zip(names, metas, strict=True):
        if "config" in meta:
            config_dicts.setdefault(nm, meta["config"])
    val_configs = [config_dicts[nm] for nm in val_names if nm in config_dicts]
    info = {"store": str(p), "episodes": n, "train_episodes": train_eps, "val_episodes": val_eps,
            "train_configs": train_names, "val_config_names": val_names, "val_configs": val_configs,
            "config_dicts": config_dicts,
            "train_samples": len(tr), "val_samples": len(va) if va is not None else 0,
            "preset": metas[0].get("preset") if metas else None}

    def as_arrays(d: Any) -> ArrayDataset:
        return ArrayDataset(d.obs, d.actions)

    return as_arrays(tr), (as_arrays(va) if va is not None else None), info


def closed_loop_metric(configs: list[dict], preset: str, seed: int = 0):
    """Validation metric for :func:`~doughlab.policies.train.train`: minus the mean final normalized EMD of
    closed-loop rollouts on ``configs`` (lower is better), with the per-configuration scores to log."""
    def metric(policy: Policy) -> tuple[float, dict[str, Any]]:
        scores = rollout_scores(policy, configs, preset, seed)
        mean = float(np.mean(scores))
        return -mean, {"score": mean, "scores": [round(x, 4) for x in scores]}

    return metric


def train_from_store(kind: str, data: str | Path, out: str | Path, cfg: TrainConfig, val_fraction: float = 0.1,
                     preset: str = "quick", encoder: str = "pointnet2", setting: Setting | str | None = None,
                     val_rollouts: int = 0, episodes: int | None = None,
                     config_overrides: dict[str, Any] | None = None, **overrides: Any) -> tuple[Policy, dict]:
    """``doughlab train``: split ``data`` by configuration, build the policy (or resume ``out/last``), train.

    ``setting``: the observation/action setting (name or :class:`Setting`; default ``single-frame``).
    ``val_rollouts`` > 0: the checkpoint is chosen by the closed-loop normalized EMD of rollouts on (up to) that
    many validation configurations at the store's preset; 0 (the default here; ``doughlab train`` and
    ``reproduce`` ask for 4): by validation action MSE. ``episodes``: train on the store's first that many
    episodes only (None: all). ``config_overrides``: dotted config fields set on the preset's default config
    (``{"noise_draws": 8}``; ``doughlab train --policy-set``); resuming a run trained with other values is refused.
    Everything about the data is checked before the first step. Returns the policy and the training log.
    """
    if not 0 <= val_fraction < 1:  # also refuses NaN
        raise TrainDataError(f"val_fraction must be in [0, 1), got {val_fraction}")
    if val_rollouts < 0:
        raise TrainDataError(f"val_rollouts must be ≥ 0, got {val_rollouts}")
    if isinstance(setting, str) or setting is None:
        from doughlab.policies.setting import parse_setting

        setting = parse_setting(setting or "single-frame")
    if setting_keys(config_overrides):
        raise TrainDataError("the observation/action setting is not a config override: use setting= "
                             "(doughlab train --setting, --obs-frames, …)")
    out = Path(out)
    last = out / "last"
    if cfg.resume and (last / "train_state.pt").is_file():
        meta = read_checkpoint_meta(last)
        if meta["kind"] != kind:
            raise CheckpointError(f"{out} holds a {meta['kind']!r} training run; cannot resume it as {kind!r} "
                                  "(use another --out or delete it)")
        policy = load_policy(last, kind=kind)
        if policy.setting != setting:
            raise CheckpointError(f"{out} was trained with setting {policy.setting.name!r} ({policy.setting}); "
                                  f"cannot resume it with {setting.name!r} (use another --out or delete it)")
        if override_config(policy.config, config_overrides, kind) != policy.config:
            raise CheckpointError(f"{out} was trained with other values of {sorted(config_overrides or {})}; "
                                  f"cannot resume it with {config_overrides} (use another --out or delete it)")
        train_set, val_set, info = load_demo_splits(data, val_fraction, cfg.seed, setting, episodes)
        check_dataset(train_set, policy.spec, policy.action_dim, "training")
    else:
        config = override_config(default_config(kind, preset, encoder), config_overrides, kind)  # before any I/O
        train_set, val_set, info = load_demo_splits(data, val_fraction, cfg.seed, setting, episodes)
        torch.manual_seed(cfg.seed)  # the initial weights
        policy = build_policy(kind, train_set, preset, encoder, config=config, setting=setting, **overrides)
    metric, rollout_configs = None, _task_configs(info["val_configs"])[:max(0, val_rollouts)]
    if rollout_configs:
        metric = closed_loop_metric(rollout_configs, info.get("preset") or preset, cfg.seed)
    log = train(policy, train_set, val_set, out, cfg, val_metric=metric,
                log_extra={"data": info, "val_rollouts": len(rollout_configs),
                           "config_overrides": config_overrides or {},
                           "val_metric": "-normalized_emd (closed loop)" if metric else "action_mse"})
    return policy, log


def load_run_split(run_dir: str | Path, split: str = "val", setting: Setting | None = None,
                   data: str | Path | None = None) -> ArrayDataset:
    """The ``split`` (``val`` or ``train``) episodes of the store a training run used, as its ``train_log.json``
    records them, in windows of ``setting`` (default: single-frame). ``data``: the store, if it has moved since.
    Raises :class:`TrainDataError` for a run without a log, a log without its split, or a missing store."""
    from doughlab.data import DatasetError, DemoDataset

    log_path = Path(run_dir) / "train_log.json"
    if split not in ("val", "train"):
        raise TrainDataError(f"split is 'val' or 'train', got {split!r}")
    try:
        info = json.loads(log_path.read_text())["data"]
        episodes = info[f"{split}_episodes"]
        store = Path(data or info["store"])
    except FileNotFoundError:
        raise TrainDataError(f"{run_dir} holds no train_log.json (a doughlab train run directory)") from None
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise TrainDataError(f"{log_path} does not record the {split} episodes of its store ({e})") from None
    if not episodes:
        raise TrainDataError(f"{log_path}: the run had no {split} episodes")
    if not store.exists():
        raise TrainDataError(f"no demonstration store at {store} (the run's; pass the store if it moved)")
    s = setting or SETTINGS["single-frame"]
    try:
        ds = DemoDataset(store, episodes=episodes, obs_frames=s.obs_frames, prev_actions=s.prev_actions, chunk=s.chunk)
    except DatasetError as e:
        raise TrainDataError(str(e)) from e
    return ArrayDataset(ds.obs, ds.actions)


def _task_configs(configs: list[dict]) -> list[dict]:
    """The stored configurations that are task configurations (a synthetic store's are not: no rollouts)."""
    from doughlab.tasks import ConfigError, load_config

    out = []
    for c in configs:
        try:
            load_config(c)
        except (ConfigError, TypeError, ValueError):
            return []
        out.append(c)
    return out
