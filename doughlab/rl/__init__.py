"""SAC baseline (stable-baselines3) on point clouds, behind the common policy interface.

::

    from doughlab.rl import train_sac, sac_budget, load_sac_policy
    ckpt = train_sac("tiny", steps=sac_budget("tiny"), seed=0, out="runs/sac-tiny")
    policy = load_sac_policy(ckpt)            # or doughlab.policies.load_policy(ckpt) after importing doughlab.rl
    actions = policy.predict(obs_batch)       # (B, 3) in [-1, 1]

Importing this package registers the policy kind ``"sac"``; stable-baselines3 is imported only when
training (``train_sac``, ``PointCloudFeatures``, ``PointCloudReplayBuffer`` load lazily).
"""

from typing import Any

from doughlab.rl.config import BUDGETS, SACConfig, sac_budget, sac_config, sac_encoder_config
from doughlab.rl.policy import SACPolicy, SACPolicyConfig, load_sac_policy

_LAZY = {
    "train_sac": "doughlab.rl.train", "RunConfigError": "doughlab.rl.train",
    "PointCloudFeatures": "doughlab.rl.features", "SubsampleClouds": "doughlab.rl.clouds",
    "cloud_statistics": "doughlab.rl.clouds",
    "PointCloudReplayBuffer": "doughlab.rl.buffer", "BufferTooLargeError": "doughlab.rl.buffer",
    "estimate_buffer": "doughlab.rl.buffer", "check_buffer_fits": "doughlab.rl.buffer",
    "make_env": "doughlab.rl.envs", "run_episodes": "doughlab.rl.callbacks",
    "BatchedRollDoughVecEnv": "doughlab.rl.vec_env",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'doughlab.rl' has no attribute {name!r}")


__all__ = ["BUDGETS", "SACConfig", "SACPolicy", "SACPolicyConfig", "load_sac_policy", "sac_budget", "sac_config",
           "sac_encoder_config", *_LAZY]
