"""The trained SAC actor behind the common policy interface (kind ``"sac"``).

:class:`SACPolicy` is a :class:`doughlab.policies.base.Policy`: ``predict(obs_batch) -> actions (B, 3)``
(numpy or torch, batched or not), ``save(dir)``, and ``load_policy(dir)`` once :mod:`doughlab.rl` is
imported (importing it registers the kind; :func:`load_sac_policy` does so itself). Its action is SAC's
deterministic one, ``tanh(μ(MLP(encoder(obs))))``, identical to SB3's ``model.predict(obs,
deterministic=True)`` with the same weights. Observations with the env's cloud sizes are subsampled the
way training subsampled them (``obs_points``/``obs_goal``); other sizes go to the encoder as they are.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from doughlab.policies.base import (
    POLICY_REGISTRY,
    CheckpointError,
    Normalizer,
    Obs,
    ObsSpec,
    Policy,
    load_policy,
    register,
)
from doughlab.policies.encoders import EncoderConfig


@dataclass
class SACPolicyConfig:
    """Actor architecture: encoder, MLP widths (ReLU), and the cloud subsampling of training.

    obs_points/obs_goal: points kept (0 = all); env_points/env_goal: the env's cloud sizes, the inputs
    that get subsampled.
    """

    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    net_arch: tuple[int, ...] = (256, 256)
    obs_points: int = 0
    obs_goal: int = 0
    env_points: int = 0
    env_goal: int = 0


class SACPolicy(Policy):
    """Deterministic SAC actor (see module docstring). Build with :meth:`from_sb3` or :func:`load_policy`."""

    kind = "sac"
    config_cls = SACPolicyConfig

    def __init__(self, spec: ObsSpec, action_dim: int, normalizer: Normalizer, config: SACPolicyConfig):
        if spec.kind != "pointcloud":
            raise ValueError(f"SAC policies observe point clouds, not {spec.describe()}")
        super().__init__(spec, action_dim, normalizer, config)
        layers: list[nn.Module] = []
        width = self.feature_dim
        for w in config.net_arch:
            layers += [nn.Linear(width, w), nn.ReLU()]
            width = w
        self.latent_pi = nn.Sequential(*layers)  # same layout (and state-dict keys) as SB3's Actor
        self.mu = nn.Linear(width, action_dim)

    def _act(self, feats: Tensor, generator: torch.Generator | None = None) -> Tensor:
        return torch.tanh(self.mu(self.latent_pi(feats)))

    def prepare_obs(self, obs: Obs) -> tuple[Tensor | dict[str, Tensor], bool]:
        from doughlab.rl.clouds import subsample_cloud

        if isinstance(obs, dict):
            obs = dict(obs)
            for key, n_env, n in (("points", self.config.env_points, self.config.obs_points),
                                  ("goal", self.config.env_goal, self.config.obs_goal)):
                if key in obs and n and obs[key].shape[-2] == n_env:
                    obs[key] = subsample_cloud(obs[key], n)
        return super().prepare_obs(obs)

    def loss(self, obs: Obs, action: Tensor, generator: torch.Generator | None = None):
        raise NotImplementedError("a SAC policy is trained by reinforcement learning: doughlab.rl.train_sac")

    # -- from a stable-baselines3 model ---------------------------------------------------------------
    @classmethod
    def from_sb3(cls, model: Any) -> SACPolicy:
        """Copy the actor of an SB3 ``SAC`` model whose features extractor is
        :class:`doughlab.rl.features.PointCloudFeatures` (its env wrapped by ``SubsampleClouds`` or not)."""
        from doughlab.rl.features import PointCloudFeatures

        actor = model.actor
        fx = actor.features_extractor
        if not isinstance(fx, PointCloudFeatures):
            raise TypeError(f"the SB3 model's features extractor is {type(fx).__name__}, not PointCloudFeatures")
        if actor.use_sde:
            raise ValueError("SAC with gSDE is not supported")
        space = model.observation_space
        meta = getattr(model, "doughlab_meta", {}) or {}
        n_pts, n_goal = space["points"].shape[0], space["goal"].shape[0]
        config = SACPolicyConfig(
            encoder=fx.encoder_config, net_arch=tuple(actor.net_arch),
            obs_points=n_pts if meta.get("env_points", n_pts) != n_pts else 0,
            obs_goal=n_goal if meta.get("env_goal", n_goal) != n_goal else 0,
            env_points=int(meta.get("env_points", n_pts)), env_goal=int(meta.get("env_goal", n_goal)))
        spec = ObsSpec("pointcloud", n_points=config.env_points, n_goal=config.env_goal,
                       tool_dim=space["tool"].shape[0])
        policy = cls(spec, int(model.action_space.shape[0]), Normalizer(fx.normalizer.to_json()), config)
        policy.encoder.load_state_dict(fx.encoder.state_dict())
        policy.latent_pi.load_state_dict(actor.latent_pi.state_dict())
        policy.mu.load_state_dict(actor.mu.state_dict())
        return policy.to("cpu").eval()


if POLICY_REGISTRY.get(SACPolicy.kind) is not SACPolicy:
    register(SACPolicy)


def load_sac_policy(directory: str | Path, map_location: str | torch.device = "cpu") -> SACPolicy:
    """Load a ``"sac"`` policy checkpoint (raises :class:`CheckpointError` for another kind)."""
    policy = load_policy(directory, kind=SACPolicy.kind, map_location=map_location)
    if not isinstance(policy, SACPolicy):
        raise CheckpointError(f"{directory}: loaded {type(policy).__name__}, not SACPolicy")
    return policy
