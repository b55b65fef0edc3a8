"""stable-baselines3 ``VecEnv`` over :class:`doughlab.tasks.vector_env.RollDoughVectorEnv` (B scenes, one sim).

SB3 resets a finished env within the step that ends it and expects ``infos[i]["terminal_observation"]``
and ``infos[i]["TimeLimit.truncated"]``; the vector env runs in gymnasium's ``SAME_STEP`` autoreset mode,
whose ``final_obs``/``final_info`` supply exactly that. Clouds are subsampled to ``obs_points`` /
``obs_goal`` (0 = keep) as :class:`doughlab.rl.clouds.SubsampleClouds` does for one env.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices

from doughlab.rl.clouds import subsample_cloud


class BatchedRollDoughVecEnv(VecEnv):
    """SB3 view of ``n_envs`` scenes of ``doughlab/RollDough-v0`` at ``preset`` stepped together.

    env_kwargs go to :class:`~doughlab.tasks.vector_env.RollDoughVectorEnv` (``split``, ``device``, ...).
    """

    def __init__(self, n_envs: int, preset: str = "quick", obs_points: int = 0, obs_goal: int = 0, **env_kwargs: Any):
        from gymnasium.vector import AutoresetMode

        from doughlab.tasks.vector_env import RollDoughVectorEnv

        self.venv = RollDoughVectorEnv(n_envs, preset, autoreset_mode=AutoresetMode.SAME_STEP, **env_kwargs)
        self.n = {"points": int(obs_points), "goal": int(obs_goal)}
        single = dict(self.venv.single_observation_space.spaces)
        for key, n in self.n.items():
            box = single[key]
            if 0 < n < box.shape[0]:
                single[key] = spaces.Box(subsample_cloud(box.low, n), subsample_cloud(box.high, n), dtype=box.dtype)
        self._actions: np.ndarray | None = None
        super().__init__(n_envs, spaces.Dict(single), self.venv.single_action_space)

    def _subsample(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return {k: np.ascontiguousarray(subsample_cloud(v, self.n[k])) if k in self.n else v for k, v in obs.items()}

    def _unbatch(self, infos: dict[str, Any]) -> list[dict[str, Any]]:
        out: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        for key, value in infos.items():
            if key.startswith("_") or key in ("final_obs", "final_info"):
                continue
            mask = infos.get(f"_{key}", np.ones(self.num_envs, dtype=bool))
            for i in np.flatnonzero(mask):
                v = value[i]
                out[i][key] = v.item() if isinstance(v, np.generic) else v
        return out

    # ------------------------------------------------------------------ VecEnv API
    def reset(self):
        seeds = self._seeds
        seed: Any = None if all(s is None for s in seeds) else seeds
        options = self._options[0] if self._options and self._options[0] else None
        obs, infos = self.venv.reset(seed=seed, options=options)
        self.reset_infos = self._unbatch(infos)
        self._reset_seeds()
        self._reset_options()
        return self._subsample(obs)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions, dtype=np.float64).reshape(self.num_envs, -1)

    def step_wait(self):
        obs, rewards, terminated, truncated, infos = self.venv.step(self._actions)
        dones = terminated | truncated
        out = self._unbatch(infos)
        if dones.any():
            final_obs, final_info = infos["final_obs"], infos["final_info"]
            finals = self._unbatch(final_info)
            for i in np.flatnonzero(dones):
                self.reset_infos[i] = out[i]
                out[i] = finals[i]
                out[i]["terminal_observation"] = self._subsample(final_obs[i])
                out[i]["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
        return self._subsample(obs), rewards.astype(np.float32), dones, out

    def close(self) -> None:
        self.venv.close()

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        value = getattr(self.venv, attr_name)
        return [value for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        setattr(self.venv, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs) -> list[Any]:
        raise NotImplementedError("the scenes share one simulator: call methods on .venv instead")

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]
