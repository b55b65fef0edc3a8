"""Cloud subsampling and normalization statistics of SAC's observations (no stable-baselines3 needed)."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from torch import Tensor

from doughlab.policies.base import POINT_KEYS
from doughlab.policies.normalizer import Normalizer


def subsample_indices(n_from: int, n_to: int) -> np.ndarray:
    """Evenly strided indices ``(n_to,)`` into a cloud of ``n_from`` points (all of them if n_to ≥ n_from).

    The env's cloud is a seeded random subset of the visible particles sorted by particle index, so every
    k-th point is again an even, deterministic subset; no RNG is involved (the same at train and test).
    """
    if n_to <= 0 or n_to >= n_from:
        return np.arange(n_from)
    return np.floor(np.arange(n_to) * (n_from / n_to)).astype(np.int64)


def subsample_cloud(x: Any, n_to: int) -> Any:
    """``x (..., N, 3)`` (numpy or torch) → ``(..., n_to, 3)`` with :func:`subsample_indices`."""
    n_from = x.shape[-2]
    if n_to <= 0 or n_to >= n_from:
        return x
    idx = subsample_indices(n_from, n_to)
    return x[..., torch.as_tensor(idx) if isinstance(x, Tensor) else idx, :]


class SubsampleClouds(gym.ObservationWrapper):
    """Keep ``n_points`` of the observed cloud and ``n_goal`` of the goal cloud (0 = keep all)."""

    def __init__(self, env: gym.Env, n_points: int = 0, n_goal: int = 0):
        super().__init__(env)
        self.n = {"points": int(n_points), "goal": int(n_goal)}
        new = dict(env.observation_space.spaces)
        for key, n in self.n.items():
            box = new[key]
            if 0 < n < box.shape[0]:
                new[key] = spaces.Box(subsample_cloud(box.low, n), subsample_cloud(box.high, n), dtype=box.dtype)
        self.observation_space = spaces.Dict(new)

    def observation(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        out = dict(obs)
        for key, n in self.n.items():
            out[key] = np.ascontiguousarray(subsample_cloud(obs[key], n))
        return out


def cloud_statistics(observations: list[dict[str, np.ndarray]]) -> dict[str, Any]:
    """Normalization statistics (:class:`Normalizer` JSON) from unbatched observations.

    Clouds: centre = mean observed point, scale = RMS distance to it, ``cloud_radius`` = median per-cloud
    RMS radius in scaled units (the PointNet++ ball-query radii are multiples of it). Actions: SAC's own
    [−1, 1] (the env's action space), so the action transform is the identity.
    """
    if not observations:
        raise ValueError("need at least one observation to compute cloud statistics")
    obs = {k: torch.as_tensor(np.stack([o[k] for o in observations])) for k in POINT_KEYS}
    stats = Normalizer.compute(torch.zeros(1, 3), obs).to_json()
    stats["action_low"], stats["action_high"] = [-1.0] * 3, [1.0] * 3
    return stats
