"""A compact replay buffer for point-cloud observations, its memory estimate and the refusal check.

SB3's ``DictReplayBuffer`` keeps every key twice (observation and next observation) in its space's
dtype. :class:`PointCloudReplayBuffer` keeps the goal cloud once (it is the same in both halves of a
transition: one target per episode) and can store clouds as float16 (half the memory; the rounding is
under 2.5e-4 in PL units, 1.6 % of a paper-preset cell). It samples the same batches in the same layout.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.buffers import DictReplayBuffer
from stable_baselines3.common.type_aliases import DictReplayBufferSamples

from doughlab.machine import available_memory
from doughlab.rl.config import fmt_bytes

SHARED_KEYS = ("goal",)  # identical in obs and next_obs of every transition
CLOUD_KEYS = ("points", "goal")


class BufferTooLargeError(MemoryError):
    """The requested replay buffer cannot fit in the memory available."""


@dataclass(frozen=True)
class BufferEstimate:
    """Bytes per transition (total and by field) and in all for ``buffer_size`` transitions."""

    buffer_size: int
    per_transition: int
    parts: dict[str, int]
    total: int
    available: int | None

    @property
    def max_fitting(self) -> int | None:
        """Largest buffer size that :func:`check_buffer_fits` accepts (None if memory is unknown)."""
        if self.available is None:
            return None
        return int(self.available * MEMORY_FRACTION // self.per_transition)

    def describe(self) -> str:
        parts = ", ".join(f"{k} {fmt_bytes(v)}" for k, v in self.parts.items())
        avail = "unknown" if self.available is None else fmt_bytes(self.available)
        return (f"replay buffer: {self.buffer_size:,} transitions × {fmt_bytes(self.per_transition)} "
                f"({parts}) = {fmt_bytes(self.total)}; memory available {avail}")


MEMORY_FRACTION = 0.8  # at most this share of the available memory may go to the buffer


def estimate_buffer(observation_space: spaces.Dict, action_space: spaces.Box, buffer_size: int,
                    cloud_dtype: str = "float32", available: int | None = -1) -> BufferEstimate:
    """Memory of a :class:`PointCloudReplayBuffer` of ``buffer_size`` transitions.

    Per transition: each observation key twice (goal once), the action, and reward/done/timeout
    (float32 each). ``available=-1`` reads :func:`available_memory`.
    """
    parts: dict[str, int] = {}
    for key, box in observation_space.spaces.items():
        itemsize = np.dtype(cloud_dtype).itemsize if key in CLOUD_KEYS else np.dtype(box.dtype).itemsize
        copies = 1 if key in SHARED_KEYS else 2
        parts[key] = copies * int(np.prod(box.shape)) * itemsize
    parts["action+reward+flags"] = int(np.prod(action_space.shape)) * 4 + 3 * 4
    per = sum(parts.values())
    avail = available_memory() if available == -1 else available
    return BufferEstimate(int(buffer_size), per, parts, per * int(buffer_size), avail)


def check_buffer_fits(est: BufferEstimate) -> None:
    """Raise :class:`BufferTooLargeError` with a message if the buffer exceeds 80 % of available memory."""
    if est.available is None:
        return
    if est.total > MEMORY_FRACTION * est.available:
        raise BufferTooLargeError(
            f"{est.describe()}: this exceeds {MEMORY_FRACTION:.0%} of the available memory. "
            f"Use a buffer of at most {est.max_fitting:,} transitions (--buffer-size), store the clouds as "
            "float16 (--buffer-dtype float16) or subsample them (--obs-points/--obs-goal).")


class PointCloudReplayBuffer(DictReplayBuffer):
    """``DictReplayBuffer`` storing the goal cloud once per transition and clouds in ``cloud_dtype``.

    Sampled batches have SB3's layout (``next_observations["goal"]`` is the observation's goal); float16
    clouds come back as float16 tensors, which SB3's ``preprocess_obs`` casts to float32.
    """

    def __init__(self, buffer_size: int, observation_space: spaces.Dict, action_space: spaces.Space,
                 device: Any = "auto", n_envs: int = 1, optimize_memory_usage: bool = False,
                 handle_timeout_termination: bool = True, cloud_dtype: str = "float32"):
        super().__init__(buffer_size, observation_space, action_space, device=device, n_envs=n_envs,
                         optimize_memory_usage=optimize_memory_usage,
                         handle_timeout_termination=handle_timeout_termination)
        self.cloud_dtype = np.dtype(cloud_dtype)
        # np.zeros is lazy: the parent's arrays cost nothing until written, so re-allocating is free
        for key in CLOUD_KEYS:
            if key in self.observations:
                shape = self.observations[key].shape
                self.observations[key] = np.zeros(shape, dtype=self.cloud_dtype)
                if key not in SHARED_KEYS:
                    self.next_observations[key] = np.zeros(shape, dtype=self.cloud_dtype)
        for key in SHARED_KEYS:
            if key in self.next_observations:
                del self.next_observations[key]

    @property
    def nbytes(self) -> int:
        """Bytes the buffer's arrays take once full."""
        arrays = [*self.observations.values(), *self.next_observations.values(), self.actions, self.rewards,
                  self.dones, self.timeouts]
        return int(sum(a.nbytes for a in arrays))

    def add(self, obs, next_obs, action, reward, done, infos) -> None:  # type: ignore[override]
        for key in self.observations:
            self.observations[key][self.pos] = np.asarray(obs[key])
        for key in self.next_observations:
            self.next_observations[key][self.pos] = np.asarray(next_obs[key])
        self.actions[self.pos] = np.asarray(action).reshape((self.n_envs, self.action_dim))
        self.rewards[self.pos] = np.asarray(reward)
        self.dones[self.pos] = np.asarray(done)
        if self.handle_timeout_termination:
            self.timeouts[self.pos] = np.array([info.get("TimeLimit.truncated", False) for info in infos])
        self.pos += 1
        if self.pos == self.buffer_size:
            self.full = True
            self.pos = 0

    def _get_samples(self, batch_inds: np.ndarray, env=None) -> DictReplayBufferSamples:  # type: ignore[override]
        # the global RNG, as SB3 (seeded by SAC(seed=...))
        env_indices = np.random.randint(0, high=self.n_envs, size=(len(batch_inds),))  # noqa: NPY002
        obs = {key: o[batch_inds, env_indices] for key, o in self.observations.items()}
        nxt = {key: (self.next_observations[key] if key in self.next_observations else o)[batch_inds, env_indices]
               for key, o in self.observations.items()}
        obs_, nxt_ = self._normalize_obs(obs, env), self._normalize_obs(nxt, env)
        dones = self.dones[batch_inds, env_indices] * (1 - self.timeouts[batch_inds, env_indices])
        return DictReplayBufferSamples(
            observations={k: self.to_torch(v) for k, v in obs_.items()},
            actions=self.to_torch(self.actions[batch_inds, env_indices]),
            next_observations={k: self.to_torch(v) for k, v in nxt_.items()},
            dones=self.to_torch(dones).reshape(-1, 1),
            rewards=self.to_torch(self._normalize_reward(self.rewards[batch_inds, env_indices].reshape(-1, 1), env)),
        )
