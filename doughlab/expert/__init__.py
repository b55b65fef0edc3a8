"""Experts by trajectory optimisation through the differentiable simulator (and the scripted warm start)."""

from doughlab.expert.demo import DemoSpec, make_demo, replay
from doughlab.expert.optimize import (
    EXPERT_SETTINGS,
    ExpertResult,
    ExpertSettings,
    env_score,
    expert_settings,
    optimize_actions,
)

__all__ = ["EXPERT_SETTINGS", "DemoSpec", "ExpertResult", "ExpertSettings", "env_score", "expert_settings",
           "make_demo", "optimize_actions", "replay"]
