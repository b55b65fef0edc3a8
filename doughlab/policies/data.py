"""Training on a demonstration store (the only module of ``policies`` that imports ``doughlab.data``).

:func:`load_demo_splits` holds out whole episodes for validation; :func:`train_from_store` is what
``doughlab train`` runs: check the data, build (or resume) the policy, train.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from doughlab.policies.base import CheckpointError, Policy, load_policy, read_checkpoint_meta
from doughlab.policies.train import ArrayDataset, TrainConfig, TrainDataError, build_policy, check_dataset, train


def load_demo_splits(path: str | Path, val_fraction: float = 0.1, seed: int = 0
                     ) -> tuple[ArrayDataset, ArrayDataset | None, dict[str, Any]]:
    """Train/validation datasets of the store at ``path``, split by whole episodes (seeded).

    At least one episode is held out when ``val_fraction > 0`` and the store has two or more; the
    datasets share the store's tensors (no copy). Raises :class:`TrainDataError` for a missing or empty
    store, or one the data layer refuses (its message is kept).
    """
    from doughlab.data import DatasetError, DemoDataset, DemoStore

    p = Path(path)
    if not p.exists():
        raise TrainDataError(f"no demonstration store at {p} (the directory does not exist)")
    try:
        with DemoStore(p, mode="r") as store:
            n = store.n_episodes
        if n == 0:
            raise TrainDataError(f"{p}: the demonstration store has no episodes")
        n_val = 0 if val_fraction <= 0 or n < 2 else min(n - 1, max(1, round(n * val_fraction)))
        perm = torch.randperm(n, generator=torch.Generator().manual_seed(seed)).tolist()
        val_eps, train_eps = sorted(perm[:n_val]), sorted(perm[n_val:])
        tr = DemoDataset(p, episodes=train_eps)
        va = DemoDataset(p, episodes=val_eps) if val_eps else None
    except DatasetError as e:
        raise TrainDataError(str(e)) from e
    info = {"store": str(p), "episodes": n, "train_episodes": train_eps, "val_episodes": val_eps,
            "train_samples": len(tr), "val_samples": len(va) if va is not None else 0}
    def as_arrays(d: Any) -> ArrayDataset:
        return ArrayDataset(d.obs, d.actions)

    return as_arrays(tr), (as_arrays(va) if va is not None else None), info


def train_from_store(kind: str, data: str | Path, out: str | Path, cfg: TrainConfig, val_fraction: float = 0.1,
                     preset: str = "quick", encoder: str = "pointnet2", **overrides: Any) -> tuple[Policy, dict]:
    """``doughlab train``: split ``data`` by episodes, build the policy (or resume ``out/last``), train.

    Everything about the data is checked before the first step. Returns the policy and the training log.
    """
    train_set, val_set, info = load_demo_splits(data, val_fraction, cfg.seed)
    out = Path(out)
    last = out / "last"
    if cfg.resume and (last / "train_state.pt").is_file():
        meta = read_checkpoint_meta(last)
        if meta["kind"] != kind:
            raise CheckpointError(f"{out} holds a {meta['kind']!r} training run; cannot resume it as {kind!r} "
                                  "(use another --out or delete it)")
        policy = load_policy(last, kind=kind)
        check_dataset(train_set, policy.spec, policy.action_dim, "training")
    else:
        torch.manual_seed(cfg.seed)  # the initial weights
        policy = build_policy(kind, train_set, preset, encoder, **overrides)
    log = train(policy, train_set, val_set, out, cfg, log_extra={"data": info})
    return policy, log
