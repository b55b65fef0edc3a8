"""SB3 features extractor around doughlab's point-cloud encoder.

The extractor normalizes a raw observation batch exactly as the imitation policies do
(:class:`doughlab.policies.base.Normalizer`: clouds and tool position centred and divided by one
isotropic scale) and runs :class:`doughlab.policies.encoders.PointCloudEncoder` (PointNet++ or PointNet)
on it, so the SAC actor's weights drop into the common :class:`~doughlab.policies.base.Policy` interface.
"""

from __future__ import annotations

import dataclasses

from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import Tensor

from doughlab.policies.base import POINT_KEYS
from doughlab.policies.encoders import EncoderConfig, PointCloudEncoder
from doughlab.policies.normalizer import Normalizer


class PointCloudFeatures(BaseFeaturesExtractor):
    """``{"points": (B,N,3), "goal": (B,M,3), "tool": (B,7)}`` raw → features ``(B, encoder.feature_dim)``.

    encoder: an :class:`EncoderConfig` (or its dict); normalization: :func:`cloud_statistics` output.
    """

    def __init__(self, observation_space: spaces.Dict, encoder: EncoderConfig | dict, normalization: dict):
        if not isinstance(observation_space, spaces.Dict) or any(k not in observation_space.spaces
                                                                  for k in POINT_KEYS):
            raise ValueError(f"PointCloudFeatures needs a Dict observation space with keys {list(POINT_KEYS)}, "
                             f"got {observation_space}")
        if isinstance(encoder, dict):
            from doughlab.policies.base import config_from_dict

            encoder = config_from_dict(EncoderConfig, encoder)
        normalizer = Normalizer(normalization)
        if normalizer.kind != "pointcloud":
            raise ValueError(f"normalization statistics are for {normalizer.kind!r} observations, not point clouds")
        tool_dim = observation_space["tool"].shape[0]
        net = PointCloudEncoder(encoder, tool_dim, radius_scale=normalizer.cloud_radius)
        super().__init__(observation_space, features_dim=net.out_dim)
        self.encoder_config = dataclasses.replace(encoder)
        self.normalizer = normalizer
        self.encoder = net

    def forward(self, observations: dict[str, Tensor]) -> Tensor:
        return self.encoder(self.normalizer.normalize_obs({k: observations[k] for k in POINT_KEYS}))
