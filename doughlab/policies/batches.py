"""Training data plumbing: in-memory ``(obs, action)`` datasets, splits, checks, the seeded endless batch
iterator and the validation action MSE (:func:`doughlab.policies.train.train` uses them)."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import DataLoader, Dataset, Subset

from doughlab.policies.base import ObservationError, ObsSpec, Policy
from doughlab.policies.encoders import GROUP_PREFIX


class TrainDataError(ValueError):
    """The training data is missing, empty, malformed or does not match the policy."""


# ----------------------------------------------------------------------------------------------------
# datasets
# ----------------------------------------------------------------------------------------------------
class ArrayDataset(Dataset):
    """In-memory ``(obs, action)`` dataset: ``obs (N, D)`` or a dict of ``(N, …)`` tensors, ``actions (N, A)``."""

    def __init__(self, obs: Tensor | dict[str, Tensor], actions: Tensor):
        self.obs = {k: _stored(v, k) for k, v in obs.items()} if isinstance(obs, dict) \
            else torch.as_tensor(obs, dtype=torch.float32)
        self.actions = torch.as_tensor(actions, dtype=torch.float32)
        n = len(self.actions)
        lens = {len(v) for v in self.obs.values()} if isinstance(self.obs, dict) else {len(self.obs)}
        if lens != {n}:
            raise TrainDataError(f"ArrayDataset: {n} actions but observation lengths {sorted(lens)}")

    def __len__(self) -> int:
        return len(self.actions)

    def take(self, idx: Tensor) -> tuple[Tensor | dict[str, Tensor], Tensor]:
        """A batch at indices ``idx``."""
        obs = {k: v[idx] for k, v in self.obs.items()} if isinstance(self.obs, dict) else self.obs[idx]
        return obs, self.actions[idx]

    def __getitem__(self, i: int):
        return self.take(torch.as_tensor(i))

    def subset(self, idx: Tensor) -> ArrayDataset:
        return ArrayDataset(*self.take(torch.as_tensor(idx)))


def _stored(v: Any, key: str) -> Tensor:
    """An observation array as stored: float32, except index arrays (``group/…`` groupings) kept integer."""
    if key.startswith(GROUP_PREFIX):
        return torch.as_tensor(v, dtype=torch.int32)
    return torch.as_tensor(v, dtype=torch.float32)


def with_groupings(policy: Policy, dataset: Dataset, batch_size: int = 256) -> Dataset:
    """``dataset`` with the policy's point-cloud groupings (:meth:`Policy.groupings`) stored beside every
    observation, so that training batches carry them and the encoder does not recompute farthest-point sampling
    and the ball query for a stored observation at every step; ``dataset`` itself where it is not held as
    tensors (or has per-access noise) or the encoder has no grouping. Index arrays: int32; with the quick
    encoder 2.9 kB per observed frame and 1.4 kB for the goal, about 20 MB for the quick study's history set."""
    arrays = as_arrays(dataset)
    if arrays is None or not isinstance(arrays.obs, dict) or len(arrays) == 0:
        return dataset
    parts = [policy.groupings(arrays.take(torch.arange(s, min(s + batch_size, len(arrays))))[0])
             for s in range(0, len(arrays), batch_size)]
    if not parts[0]:
        return dataset
    extra = {k: torch.cat([part[k] for part in parts]) for k in parts[0]}
    return ArrayDataset({**arrays.obs, **extra}, arrays.actions)


def as_arrays(dataset: Dataset) -> ArrayDataset | None:
    """An :class:`ArrayDataset` view of ``dataset`` if it holds its samples as tensors (``obs`` and
    ``actions`` attributes, no per-access noise — e.g. ``doughlab.data.DemoDataset``), else ``None``."""
    if isinstance(dataset, ArrayDataset):
        return dataset
    obs, actions = getattr(dataset, "obs", None), getattr(dataset, "actions", None)
    if getattr(dataset, "noise_std", 0.0) or not isinstance(actions, Tensor):
        return None
    if isinstance(obs, Tensor) or (isinstance(obs, dict) and all(isinstance(v, Tensor) for v in obs.values())):
        try:
            return ArrayDataset(obs, actions)
        except TrainDataError:
            return None
    return None


def split_dataset(dataset: Dataset, val_fraction: float, seed: int = 0) -> tuple[Dataset, Dataset | None]:
    """Random item split (use episode splits where a dataset has episodes, see ``policies.data``)."""
    n = len(dataset)
    n_val = int(round(n * val_fraction)) if val_fraction > 0 else 0
    if n_val == 0:
        return dataset, None
    if n_val >= n:
        raise TrainDataError(f"val_fraction {val_fraction} leaves no training items out of {n}")
    perm = torch.randperm(n, generator=torch.Generator().manual_seed(seed))
    tr, va = perm[n_val:].sort().values, perm[:n_val].sort().values
    if isinstance(dataset, ArrayDataset):
        return dataset.subset(tr), dataset.subset(va)
    return Subset(dataset, tr.tolist()), Subset(dataset, va.tolist())


def _item_spec(dataset: Dataset, name: str) -> tuple[ObsSpec, int]:
    if dataset is None or len(dataset) == 0:
        raise TrainDataError(f"the {name} dataset is empty")
    try:
        item = dataset[0]
        obs, action = item
    except (TypeError, ValueError) as e:
        raise TrainDataError(f"{name} dataset items must be (obs, action) pairs: {e}") from e
    try:
        spec = ObsSpec.from_sample(obs)
    except ObservationError as e:
        raise TrainDataError(f"{name} dataset: {e}") from e
    shape = tuple(np.shape(action))
    if len(shape) != 1:
        raise TrainDataError(f"{name} dataset: actions must have shape (A,), got {shape}")
    return spec, shape[0]


def check_dataset(dataset: Dataset, spec: ObsSpec, action_dim: int, name: str = "training") -> None:
    """Raise :class:`TrainDataError` if ``dataset`` is empty or its items do not fit (spec, action_dim)."""
    got, a = _item_spec(dataset, name)
    if not spec.compatible(got):
        raise TrainDataError(f"{name} dataset holds {got.describe()} but the policy expects {spec.describe()}")
    if a != action_dim:
        raise TrainDataError(f"{name} dataset has {a}-d actions but the policy outputs {action_dim}-d actions")


def dataset_arrays(dataset: Dataset, max_obs: int = 2000, seed: int = 0
                   ) -> tuple[Tensor, Tensor | dict[str, Tensor]]:
    """All actions ``(N, A)`` and up to ``max_obs`` observations (stacked) for normalization statistics."""
    arrays = as_arrays(dataset)
    if arrays is not None:
        if not torch.isfinite(arrays.actions).all():
            raise TrainDataError("the training actions contain NaN or infinite values")
        idx = torch.randperm(len(arrays), generator=torch.Generator().manual_seed(seed))[:max_obs]
        return arrays.actions, arrays.take(idx)[0]
    n = len(dataset)
    keep = set(torch.randperm(n, generator=torch.Generator().manual_seed(seed))[:max_obs].tolist())
    actions, obs_list = [], []
    for i in range(n):
        obs, a = dataset[i]
        actions.append(torch.as_tensor(a, dtype=torch.float32))
        if i in keep:
            obs_list.append(obs)
    acts = torch.stack(actions)
    if isinstance(obs_list[0], dict):
        stacked: Tensor | dict[str, Tensor] = {k: torch.stack([torch.as_tensor(o[k]) for o in obs_list]).float()
                                               for k in obs_list[0]}
    else:
        stacked = torch.stack([torch.as_tensor(o) for o in obs_list]).float()
    if not torch.isfinite(acts).all():
        raise TrainDataError("the training actions contain NaN or infinite values")
    return acts, stacked


def iterate_batches(dataset: Dataset, batch_size: int, seed: int, start_step: int = 0
                    ) -> Iterator[tuple[Any, Tensor]]:
    """Endless shuffled batches from step ``start_step`` on; epoch e is the permutation seeded by
    (seed, e), so a resumed run sees exactly the batches an uninterrupted one would."""
    n = len(dataset)
    bs = min(batch_size, n)
    per_epoch = n // bs
    dataset = as_arrays(dataset) or dataset
    epoch, offset = divmod(start_step, per_epoch)
    while True:
        perm = torch.randperm(n, generator=torch.Generator().manual_seed(seed * 1_000_003 + epoch))
        batches = [perm[s * bs:(s + 1) * bs] for s in range(offset, per_epoch)]
        if isinstance(dataset, ArrayDataset):
            for idx in batches:
                yield dataset.take(idx)
        else:
            yield from DataLoader(dataset, batch_sampler=[b.tolist() for b in batches], num_workers=0)
        epoch, offset = epoch + 1, 0


def _to_device(obs: Any, device: torch.device) -> Any:
    if isinstance(obs, dict):
        return {k: torch.as_tensor(v).to(device) for k, v in obs.items()}
    return torch.as_tensor(obs).to(device)


# ----------------------------------------------------------------------------------------------------
# validation
# ----------------------------------------------------------------------------------------------------
def val_action_mse(policy: Policy, dataset: Dataset, max_samples: int = 256, seed: int = 0,
                   batch_size: int = 64) -> float:
    """Mean squared error (raw action units, mean over dimensions) of ``predict`` on up to
    ``max_samples`` items of ``dataset`` (the first ones of a seeded permutation; inference seeded)."""
    n = min(len(dataset), max_samples)
    idx = torch.randperm(len(dataset), generator=torch.Generator().manual_seed(seed))[:n].sort().values
    gen = torch.Generator(device=policy.device).manual_seed(seed)
    dataset = as_arrays(dataset) or dataset
    total = 0.0
    for s in range(0, n, batch_size):
        chunk = idx[s:s + batch_size]
        if isinstance(dataset, ArrayDataset):
            obs, act = dataset.take(chunk)
        else:
            items = [dataset[int(i)] for i in chunk]
            obs0 = items[0][0]
            obs = {k: torch.stack([torch.as_tensor(it[0][k]) for it in items]) for k in obs0} \
                if isinstance(obs0, dict) else torch.stack([torch.as_tensor(it[0]) for it in items])
            act = torch.stack([torch.as_tensor(it[1]) for it in items])
        pred = policy.predict(_to_device(obs, policy.device), generator=gen)
        total += float((pred.cpu() - act.float()).square().mean(-1).sum())
    return total / n
