"""Policies: explicit BC (MSE, Gaussian NLL), implicit BC (energy model; DFO or Langevin inference), diffusion.

Common interface (``base.Policy``): ``predict(obs_batch) -> actions (B, H·A)``, ``loss(obs, action)``,
``save(dir)`` and :func:`load_policy` ``(dir)``. Observations are vectors ``(B, D)`` or point-cloud dicts
``{"points": (B,N,3), "goal": (B,M,3), "tool": (B,7)}`` (PointNet++ or PointNet encoder), or windows of an
observation/action setting (``policies.setting``, ``policies.processing``) run closed loop by
``policies.runner.PolicyRunner``.
"""

from doughlab.policies.base import (
    CheckpointError,
    Normalizer,
    ObservationError,
    ObsSpec,
    Policy,
    load_policy,
)
from doughlab.policies.diffusion import DiffusionConfig, DiffusionPolicy
from doughlab.policies.encoders import EncoderConfig, PointCloudEncoder, PointNet2Branch, PointNetBranch
from doughlab.policies.explicit import BCConfig, BCPolicy, GaussianBCPolicy
from doughlab.policies.implicit import (
    DFOPolicy,
    DFOPolicyConfig,
    EnergyConfig,
    EnergyMLP,
    LangevinPolicy,
    LangevinPolicyConfig,
    info_nce_loss,
)
from doughlab.policies.presets import KINDS, PRESETS, default_config, encoder_config, make_policy
from doughlab.policies.runner import (
    ClosedLoopEpisodes,
    Execution,
    ExecutionError,
    PolicyRunner,
    closed_loop,
    rollout_scores,
)
from doughlab.policies.samplers import (
    DFOConfig,
    LangevinConfig,
    dfo_optimize,
    gradient_penalty,
    langevin_sample,
    polynomial_schedule,
)
from doughlab.policies.setting import DEFAULT_SETTING, SETTINGS, Setting, SettingError, get_setting
from doughlab.policies.train import ArrayDataset, TrainConfig, TrainDataError, build_policy, train

__all__ = [
    "DEFAULT_SETTING", "SETTINGS", "Execution", "ExecutionError", "PolicyRunner", "Setting", "SettingError",
    "get_setting", "rollout_scores", "closed_loop", "ClosedLoopEpisodes",
    "KINDS", "PRESETS", "ArrayDataset", "BCConfig", "BCPolicy", "CheckpointError", "DFOConfig", "DFOPolicy",
    "DFOPolicyConfig", "DiffusionConfig", "DiffusionPolicy", "EncoderConfig", "EnergyConfig", "EnergyMLP",
    "GaussianBCPolicy", "LangevinConfig",
    "LangevinPolicy", "LangevinPolicyConfig", "Normalizer", "ObsSpec", "ObservationError", "PointCloudEncoder",
    "PointNet2Branch", "PointNetBranch", "Policy", "TrainConfig", "TrainDataError", "build_policy",
    "default_config", "dfo_optimize", "encoder_config", "gradient_penalty", "info_nce_loss", "langevin_sample",
    "load_policy", "make_policy", "polynomial_schedule", "train",
]
