"""The dough-rolling task: configurations, presets, targets, losses, metric, observations, env, rendering.

Importing this package registers the gymnasium environment ``doughlab/RollDough-v0``::

    import gymnasium as gym, doughlab.tasks
    env = gym.make("doughlab/RollDough-v0", preset="quick", split="train")
"""

import gymnasium as _gym

from doughlab.tasks.camera import Camera, partial_point_cloud, visible_mask
from doughlab.tasks.configs import (
    ConfigError,
    TaskConfig,
    configs_for_split,
    heldout_configs,
    load_config,
    make_config,
    train_configs,
)
from doughlab.tasks.env import EnvState, RollDoughEnv
from doughlab.tasks.losses import TorchTarget, roller_spec, state_loss
from doughlab.tasks.metric import emd, normalized_emd
from doughlab.tasks.presets import PRESETS, LossWeights, Preset, get_preset
from doughlab.tasks.render import render_frame, write_video
from doughlab.tasks.rollout import Rollout, RolloutResult, get_rollout, rollout_loss
from doughlab.tasks.scene import Target, dough_particles, make_target, target_particles
from doughlab.tasks.scripted import scripted_actions
from doughlab.tasks.vector_env import RollDoughVectorEnv
from doughlab.tasks.video import load_actions, record_episode

ENV_ID = "doughlab/RollDough-v0"

if ENV_ID not in _gym.registry:
    _gym.register(id=ENV_ID, entry_point="doughlab.tasks.env:RollDoughEnv",
                  vector_entry_point="doughlab.tasks.vector_env:RollDoughVectorEnv")

__all__ = [
    "ENV_ID", "Camera", "ConfigError", "EnvState", "LossWeights", "PRESETS", "Preset", "RollDoughEnv",
    "RollDoughVectorEnv", "Rollout", "RolloutResult", "Target",
    "TaskConfig", "TorchTarget", "configs_for_split", "dough_particles", "emd", "get_preset", "get_rollout",
    "heldout_configs", "load_config", "make_config", "make_target", "normalized_emd", "partial_point_cloud",
    "render_frame", "roller_spec", "rollout_loss", "scripted_actions", "state_loss", "target_particles",
    "train_configs", "visible_mask", "write_video", "load_actions", "record_episode",
]
