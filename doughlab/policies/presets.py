"""Policy kinds, per-preset default configs and the policy factory.

Presets (DESIGN §4): ``tiny`` (tests: seconds), ``quick`` (CPU default; sized to the latency targets of
``doughlab bench policies``: one observation of 512 + 256 points on one core: 1,024 DFO samples,
30 Langevin steps with 32 negatives), ``paper`` (the paper/IBC hyper-parameters: 256 uniform negatives,
16,384 DFO samples × 3 iterations; Langevin 100 steps, 8 negatives, gradient penalty 1, 512 chains at
inference; meant for a GPU). ``diffusion``: 100 DDPM timesteps, 10 DDIM steps at inference (4 at ``tiny``).
"""

from __future__ import annotations

import dataclasses
from typing import Any

from doughlab.errors import UnknownNameError
from doughlab.policies.base import POLICY_REGISTRY, ObsSpec, Policy
from doughlab.policies.diffusion import DiffusionConfig
from doughlab.policies.encoders import EncoderConfig
from doughlab.policies.explicit import BCConfig
from doughlab.policies.implicit import DFOPolicyConfig, EnergyConfig, LangevinPolicyConfig
from doughlab.policies.normalizer import Normalizer
from doughlab.policies.samplers import DFOConfig, LangevinConfig
from doughlab.tasks.presets import PRESET_NAMES

KINDS = ("bc", "bc-gaussian", "ibc-dfo", "ibc-langevin", "diffusion")
PRESETS = PRESET_NAMES  # the task's preset registry: one source of preset names


def encoder_config(preset: str = "quick", kind: str = "pointnet2") -> EncoderConfig:
    """Point-cloud encoder for a preset (``kind``: ``pointnet2`` or ``pointnet``)."""
    _check_preset(preset)
    if preset == "tiny":
        return EncoderConfig(kind=kind, feature_dim=64, sa_centroids=(32, 8), goal_centroids=(16, 4),
                             sa_neighbors=(8, 8), sa_mlp=((16, 32), (32, 64)), global_mlp=(64,),
                             pointnet_mlp=(32, 64), tool_hidden=16, tool_skip=True)
    if preset == "paper":
        return EncoderConfig(kind=kind, sa_centroids=(256, 64), goal_centroids=(128, 32), sa_neighbors=(32, 32),
                             sa_mlp=((64, 64, 128), (128, 128, 256)), global_mlp=(256, 512, 1024),
                             pointnet_mlp=(64, 128, 1024), tool_hidden=64, tool_skip=False)
    return EncoderConfig(kind=kind, tool_skip=True)


def default_config(kind: str, preset: str = "quick", encoder: str = "pointnet2") -> Any:
    """The config dataclass of policy ``kind`` at ``preset`` (see module docstring)."""
    check_kind(kind)
    enc = encoder_config(preset, encoder)
    if kind in ("bc", "bc-gaussian"):
        hidden = {"tiny": (64, 64), "quick": (256, 256, 256), "paper": (512, 512, 512)}[preset]
        return BCConfig(encoder=enc, hidden=hidden)
    if kind == "diffusion":  # the MLP denoiser has the BC head's widths; DDIM steps sized to the latency target
        hidden = {"tiny": (64, 64), "quick": (256, 256, 256), "paper": (512, 512, 512)}[preset]
        channels = {"tiny": (16, 32), "quick": (64, 128), "paper": (128, 256, 512)}[preset]
        steps = {"tiny": 4, "quick": 10, "paper": 10}[preset]
        return DiffusionConfig(encoder=enc, hidden=hidden, unet_channels=channels, inference_steps=steps)
    energy = {"tiny": EnergyConfig((64, 64)), "quick": EnergyConfig((256, 256, 256)),
              "paper": EnergyConfig((512, 512, 512, 512))}[preset]
    if kind == "ibc-dfo":
        n_samples = {"tiny": 256, "quick": 1024, "paper": 16384}[preset]
        n_neg = {"tiny": 64, "quick": 256, "paper": 256}[preset]
        return DFOPolicyConfig(encoder=enc, energy=energy, n_negatives=n_neg, dfo=DFOConfig(n_samples=n_samples))
    if preset == "paper":  # IBC's Langevin settings
        return LangevinPolicyConfig(encoder=enc, energy=energy, n_negatives=8, grad_penalty_weight=1.0,
                                    langevin=LangevinConfig(n_steps=100), inference_samples=512)
    steps, negatives, chains = {"tiny": (10, 8, 16), "quick": (30, 32, 64)}[preset]
    return LangevinPolicyConfig(encoder=enc, energy=energy, n_negatives=negatives,
                                langevin=LangevinConfig(n_steps=steps), inference_samples=chains)


def make_policy(kind: str, spec: ObsSpec, action_dim: int, normalizer: Normalizer, config: Any = None,
                preset: str = "quick", encoder: str = "pointnet2", **overrides: Any) -> Policy:
    """Build a fresh policy; ``config`` defaults to :func:`default_config`, top-level fields replaced by
    ``overrides`` (e.g. ``n_negatives=64``)."""
    check_kind(kind)
    import doughlab.policies  # noqa: F401  (registers the classes)

    config = default_config(kind, preset, encoder) if config is None else config
    if overrides:
        config = dataclasses.replace(config, **overrides)
    return POLICY_REGISTRY[kind](spec, action_dim, normalizer, config)


def check_kind(kind: str) -> None:
    """:class:`UnknownNameError` naming the kinds unless ``kind`` is one of :data:`KINDS`."""
    if kind not in KINDS:
        raise UnknownNameError(f"unknown policy kind {kind!r}; choose one of {list(KINDS)}")


def _check_preset(preset: str) -> None:
    if preset not in PRESETS:
        raise UnknownNameError(f"unknown preset {preset!r}; choose one of {list(PRESETS)}")
