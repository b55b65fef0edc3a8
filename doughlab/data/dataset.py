"""Torch view of a demonstration store: (observation window, action chunk) pairs, held in memory.

Windows (diffusion_policy's sequence sampler idea), per sample at step t of an episode: the k observations
ending at t (before the episode's start the first one is repeated), the p actions executed before t (zeros
before the start) and the H actions from t on (after the end the last one is repeated). With k = 1, p = 0,
H = 1 a sample is exactly one stored step.

A store whose episodes hold ``labelled`` (T,) (``doughlab demos relabel``: the expert re-planned from a policy's
state) gives samples only at the labelled steps; the steps before still fill the windows' history (the frames
and actions the policy saw and took).
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from doughlab.data.errors import DatasetError
from doughlab.data.schema import DemoStore, config_name
from doughlab.data.store import episode_digest

OBS_KEYS = ("points", "goal", "tool")
PAPER_ACTION_NOISE_STD = 0.01
"""The paper's augmentation, N(0, 0.01) on demonstration actions, read as a standard deviation of 0.01."""


def window_indices(lengths: Sequence[int], obs_frames: int = 1, prev_actions: int = 0, chunk: int = 1
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Global step indices of every sample's window, for consecutive episodes of ``lengths`` steps.

    Returns ``frames (S, k)`` (clamped to the episode's first step), ``prev (S, p)`` (−1 before the start:
    a zero action) and ``chunk (S, H)`` (clamped to the episode's last step); S = sum(lengths), oldest first.
    """
    if obs_frames < 1 or prev_actions < 0 or chunk < 1:
        raise ValueError(f"need obs_frames ≥ 1, prev_actions ≥ 0, chunk ≥ 1; got {obs_frames}, {prev_actions}, "
                         f"{chunk}")
    frames, prev, ahead = [], [], []
    start = 0
    for n in lengths:
        t = np.arange(n)[:, None]
        frames.append(start + np.maximum(t + np.arange(1 - obs_frames, 1)[None], 0))
        back = t + np.arange(-prev_actions, 0)[None]
        prev.append(np.where(back >= 0, start + back, -1))
        ahead.append(start + np.minimum(t + np.arange(chunk)[None], n - 1))
        start += n
    return (np.concatenate(frames).astype(np.int64), np.concatenate(prev).astype(np.int64),
            np.concatenate(ahead).astype(np.int64))


class DemoDataset(Dataset):
    """All steps of the chosen episodes as ``(obs, action)`` windows.

    ``obs = {"points": (N,3), "goal": (M,3), "tool": (7,)}`` and ``action`` (A,) are float32 tensors (one frame,
    one action: the defaults). With ``obs_frames`` k > 1 ``points`` is ``(k,N,3)`` and ``tool`` ``(k,7)``, oldest
    first; with ``prev_actions`` p > 0 ``obs["prev_action"]`` is ``(p,A)``; with ``chunk`` H > 1 ``action`` is the
    flat chunk ``(H·A,)`` (row-major ``(H, A)``). See the module docstring for the padding.
    ``episodes``: store indices and/or keys (default: all). ``noise_std``: Gaussian noise added to the
    returned action on every access (the paper uses :data:`PAPER_ACTION_NOISE_STD`); drawn from a generator
    seeded by ``seed`` (with DataLoader workers, each worker starts from a copy of it). ``verify``: check
    each episode's digest while loading.

    Attributes: ``obs`` (dict of (S, ...) windows), ``actions`` (S, H·A), ``step_actions`` (S, A) the stored
    actions, ``episode_index`` (S,) store index of each sample's episode, ``step_index`` (S,) step within its
    episode, ``episode_keys``, ``episode_configs`` (configuration name per chosen episode), ``action_low/high``
    (A,) float32 numpy min/max of the chosen episodes' (labelled) actions, ``obs_shapes``.
    """

    def __init__(self, path: str | os.PathLike, episodes: Sequence[int | str] | None = None,
                 noise_std: float = 0.0, seed: int = 0, verify: bool = True, obs_frames: int = 1,
                 prev_actions: int = 0, chunk: int = 1) -> None:
        if noise_std < 0:
            raise ValueError(f"noise_std must be >= 0, got {noise_std}")
        if obs_frames < 1 or prev_actions < 0 or chunk < 1:
            raise ValueError(f"need obs_frames ≥ 1, prev_actions ≥ 0, chunk ≥ 1; got {obs_frames}, "
                             f"{prev_actions}, {chunk}")
        self.obs_frames, self.prev_actions, self.chunk = int(obs_frames), int(prev_actions), int(chunk)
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
            names = (*OBS_KEYS, "action", *(["labelled"] if "labelled" in store.array_names else []))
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
            self.episode_configs = [config_name(store.meta(i)) for i in idx]
        steps = {k: torch.from_numpy(np.ascontiguousarray(full[k], dtype=np.float32)) for k in OBS_KEYS}
        self.step_actions = torch.from_numpy(np.ascontiguousarray(full["action"], dtype=np.float32))
        self.obs, self.actions = _windows(steps, self.step_actions, lengths, self.obs_frames, self.prev_actions,
                                          self.chunk)
        self.episode_index = torch.repeat_interleave(torch.tensor(idx), torch.tensor(lengths))
        self.step_index = torch.cat([torch.arange(t) for t in lengths])
        acts = full["action"]
        if "labelled" in full:  # samples at the expert-labelled steps only (module docstring)
            keep = np.asarray(full["labelled"]) > 0.5
            if not keep.any():
                raise DatasetError(f"{path}: the chosen episodes have no labelled step")
            mask = torch.from_numpy(keep)
            self.obs = {k: v[mask] for k, v in self.obs.items()}
            self.actions, self.step_actions = self.actions[mask], self.step_actions[mask]
            self.episode_index, self.step_index = self.episode_index[mask], self.step_index[mask]
            acts = acts[keep]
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
        window = f", obs_frames={self.obs_frames}, prev_actions={self.prev_actions}, chunk={self.chunk}" \
            if (self.obs_frames, self.prev_actions, self.chunk) != (1, 0, 1) else ""
        return (f"DemoDataset({self.path!r}, episodes={self.n_episodes}, samples={len(self)}, "
                f"noise_std={self.noise_std}{window})")


def _windows(steps: dict[str, torch.Tensor], actions: torch.Tensor, lengths: Sequence[int], k: int, p: int,
             h: int) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """Per-step arrays → per-sample windows (see :func:`window_indices`)."""
    if (k, p, h) == (1, 0, 1):
        return steps, actions
    frames, prev, ahead = (torch.from_numpy(a) for a in window_indices(lengths, k, p, h))
    obs = {"goal": steps["goal"]}
    for name in ("points", "tool"):
        obs[name] = steps[name][frames] if k > 1 else steps[name]
    if p > 0:
        padded = torch.cat([actions, torch.zeros(1, actions.shape[1])])  # index −1: the zero action
        obs["prev_action"] = padded[prev]
    return obs, actions[ahead].flatten(1)
