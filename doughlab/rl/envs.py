"""Environment construction for SAC: training vec envs (random training configuration per episode) and
the held-out evaluation env, each with one torch thread per process."""

from __future__ import annotations

import functools
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from doughlab.rl.config import SACConfig


def make_env(preset: str, split: str = "train", obs_points: int = 0, obs_goal: int = 0, torch_threads: int = 1,
             **env_kwargs: Any) -> gym.Env:
    """``doughlab/RollDough-v0`` at ``preset`` on ``split`` (a random configuration of it per reset),
    clouds subsampled to ``obs_points``/``obs_goal`` (0 = keep)."""
    import doughlab.tasks  # noqa: F401  (registers the env)
    from doughlab.rl.clouds import SubsampleClouds

    torch.set_num_threads(torch_threads)
    env = gym.make("doughlab/RollDough-v0", preset=preset, split=split, **env_kwargs)
    if obs_points or obs_goal:
        env = SubsampleClouds(env, obs_points, obs_goal)
    return env


def env_cloud_sizes(preset: str) -> tuple[int, int]:
    """The env's own cloud sizes ``(n_obs, n_goal)`` at ``preset``."""
    from doughlab.tasks.presets import get_preset

    p = get_preset(preset)
    return p.n_obs, p.n_goal


def make_train_vec_env(cfg: SACConfig):
    """``cfg.n_envs`` training envs under a ``VecMonitor`` that records episode return, length and the final
    normalized EMD: ``batched`` = all scenes in one batched simulator in this process
    (:class:`doughlab.rl.vec_env.BatchedRollDoughVecEnv`) or, with ``env_processes`` > 1, split over that many
    worker processes (:class:`doughlab.rl.sharded_vec_env.ShardedBatchedVecEnv`), ``subproc`` = one process each,
    ``dummy`` = one simulator each in this process."""
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecMonitor

    if cfg.vec_env == "batched" and cfg.env_processes > 1:
        from doughlab.rl.sharded_vec_env import ShardedBatchedVecEnv

        venv = ShardedBatchedVecEnv(cfg.n_envs, cfg.env_processes, cfg.preset, cfg.obs_points, cfg.obs_goal,
                                    cfg.torch_threads, split="train", device=cfg.env_device, reward=cfg.reward)
        return VecMonitor(venv, info_keywords=("normalized_emd",))
    if cfg.vec_env == "batched":
        from doughlab.rl.vec_env import BatchedRollDoughVecEnv

        torch.set_num_threads(cfg.torch_threads)
        venv = BatchedRollDoughVecEnv(cfg.n_envs, cfg.preset, cfg.obs_points, cfg.obs_goal, split="train",
                                      device=cfg.env_device, reward=cfg.reward)
        return VecMonitor(venv, info_keywords=("normalized_emd",))
    fn = functools.partial(make_env, cfg.preset, "train", cfg.obs_points, cfg.obs_goal, cfg.torch_threads,
                           device=cfg.env_device, reward=cfg.reward)
    fns = [fn] * cfg.n_envs
    if cfg.vec_env == "subproc" and cfg.n_envs > 1:
        venv = SubprocVecEnv(fns, start_method="forkserver")
    else:
        venv = DummyVecEnv(fns)
    return VecMonitor(venv, info_keywords=("normalized_emd",))


def sample_observations(cfg: SACConfig, n: int = 16, seed: int = 0) -> list[dict[str, np.ndarray]]:
    """Initial observations of ``n`` training configurations (for the normalization statistics)."""
    from doughlab.tasks.configs import train_configs

    env = make_env(cfg.preset, "train", cfg.obs_points, cfg.obs_goal, cfg.torch_threads, device=cfg.env_device)
    cfgs = train_configs()
    rng = np.random.default_rng(seed)
    out = []
    for i in rng.choice(len(cfgs), size=min(n, len(cfgs)), replace=False):
        obs, _ = env.reset(seed=int(seed + i), options={"config": cfgs[int(i)]})
        out.append(obs)
    env.close()
    return out
