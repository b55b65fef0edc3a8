"""The dough-rolling task: configurations, presets, targets, losses, metric, observations, env, rendering.

Importing this package registers the gymnasium environment ``doughlab/RollDough-v0``::

    import gymnasium as gym, doughlab.tasks
    env = gym.make("doughlab/RollDough-v0", preset="quick", split="train")
"""

import importlib

import gymnasium as _gym

# public name → submodule; imported on first use (PEP 562), so ``doughlab.tasks.presets`` alone does not pull in
# POT/SciPy (the metric), the env or the renderer — the CLI and the simulator benchmark start ≈ 90 MB lighter
_LAZY = {
    "Camera": "camera", "partial_point_cloud": "camera", "visible_mask": "camera",
    "ConfigError": "configs", "TaskConfig": "configs", "configs_for_split": "configs", "heldout_configs": "configs",
    "load_config": "configs", "make_config": "configs", "train_configs": "configs",
    "EnvState": "env", "RollDoughEnv": "env",
    "TorchTarget": "losses", "roller_spec": "losses", "state_loss": "losses",
    "emd": "metric", "normalized_emd": "metric",
    "PRESETS": "presets", "LossWeights": "presets", "Preset": "presets", "get_preset": "presets",
    "render_frame": "render", "write_video": "render",
    "Rollout": "rollout", "RolloutResult": "rollout", "get_rollout": "rollout", "rollout_loss": "rollout",
    "Target": "scene", "dough_particles": "scene", "make_target": "scene", "target_particles": "scene",
    "scripted_actions": "scripted",
    "RollDoughVectorEnv": "vector_env",
    "load_actions": "video", "record_episode": "video",
}


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


ENV_ID = "doughlab/RollDough-v0"

if ENV_ID not in _gym.registry:
    _gym.register(id=ENV_ID, entry_point="doughlab.tasks.env:RollDoughEnv",
                  vector_entry_point="doughlab.tasks.vector_env:RollDoughVectorEnv")

__all__ = ["ENV_ID", *_LAZY]
