"""Torch view of a demonstration store: (observation, action) pairs, held in memory."""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from doughlab.data.errors import DatasetError
from doughlab.data.schema import DemoStore
from doughlab.data.store import episode_digest

OBS_KEYS = ("points", "goal", "tool")
PAPER_ACTION_NOISE_STD = 0.01
"""The paper's augmentation, N(0, 0.01) on demonstration actions, read as a standard deviation of 0.01."""


class DemoDataset(Dataset):
    """All steps of the chosen episodes as ``(obs, action)``.

    ``obs = {"points": (N,3), "goal": (M,3), "tool": (7,)}`` and ``action`` (A,) are float32 tensors.
    ``episodes``: store indices and/or keys (default: all). ``noise_std``: Gaussian noise added to the
    returned action on every access (the paper uses :data:`PAPER_ACTION_NOISE_STD`); drawn from a generator
    seeded by ``seed`` (with DataLoader workers, each worker starts from a copy of it). ``verify``: check
    each episode's digest while loading.

    Attributes: ``obs`` (dict of (S, ...) tensors), ``actions`` (S, A), ``episode_index`` (S,) store index
    of each sample's episode, ``step_index`` (S,) step within its episode, ``episode_keys``,
    ``action_low/high`` (A,) float32 numpy min/max of the chosen episodes' actions, ``obs_shapes``.
    """

    def __init__(self, path: str | os.PathLike, episodes: Sequence[int | str] | None = None,
                 noise_std: float = 0.0, seed: int = 0, verify: bool = True) -> None:
        if noise_std < 0:
            raise ValueError(f"noise_std must be >= 0, got {noise_std}")
        self.path = str(path)
        self.noise_std = float(noise_std)
        with DemoStore(path, mode="r") as store:
            if store.n_episodes == 0:
                raise DatasetError(f"{path}: the demo store has no episodes")
            if episodes is None:
                idx = list(range(store.n_episodes))
            else:
                idx = [store.resolve(e) for e in episodes]
                if not idx:
                    raise DatasetError(f"{path}: empty episode selection")
                if len(set(idx)) != len(idx):
                    raise DatasetError(f"{path}: episode selection has duplicates")
            names = (*OBS_KEYS, "action")
            if idx == list(range(store.n_episodes)):  # everything: one bulk read per array
                full = {n: store.read_steps(n) for n in (store.array_names if verify else names)}
                bounds = [store.episode_range(i) for i in idx]
                eps = [(i, {n: a[b0:b1] for n, a in full.items()})
                       for i, (b0, b1) in zip(idx, bounds, strict=True)]
            else:
                eps = [(i, store.episode(i).arrays) for i in idx]
                full = {n: np.concatenate([arrays[n] for _, arrays in eps]) for n in names}
            if verify:
                for i, arrays in eps:
                    if episode_digest(arrays) != store.digest(i):
                        raise DatasetError(f"{path}: corrupt demo store: the data of episode {i} "
                                           f"({store.episode_keys[i]}) does not match its recorded digest")
            lengths = [store.episode_range(i)[1] - store.episode_range(i)[0] for i in idx]
            self.episode_keys = [store.episode_keys[i] for i in idx]
        self.obs = {k: torch.from_numpy(np.ascontiguousarray(full[k], dtype=np.float32)) for k in OBS_KEYS}
        self.actions = torch.from_numpy(np.ascontiguousarray(full["action"], dtype=np.float32))
        self.episode_index = torch.repeat_interleave(torch.tensor(idx), torch.tensor(lengths))
        self.step_index = torch.cat([torch.arange(t) for t in lengths])
        acts = full["action"]
        self.action_low = acts.min(axis=0).astype(np.float32)
        self.action_high = acts.max(axis=0).astype(np.float32)
        self.obs_shapes = {k: tuple(v.shape[1:]) for k, v in self.obs.items()}
        self.action_dim = int(acts.shape[1])
        self._gen = torch.Generator().manual_seed(int(seed))

    @property
    def n_episodes(self) -> int:
        return len(self.episode_keys)

    def __len__(self) -> int:
        return int(self.actions.shape[0])

    def __getitem__(self, i: int) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        obs = {k: v[i] for k, v in self.obs.items()}
        action = self.actions[i]
        if self.noise_std > 0:
            action = action + self.noise_std * torch.randn(action.shape, generator=self._gen)
        return obs, action

    def __repr__(self) -> str:
        return (f"DemoDataset({self.path!r}, episodes={self.n_episodes}, samples={len(self)}, "
                f"noise_std={self.noise_std})")
