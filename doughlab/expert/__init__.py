"""Experts by trajectory optimisation through the differentiable simulator (and the scripted warm start)."""

from doughlab.expert.batch import BatchRollout, BatchScorer, optimize_batch
from doughlab.expert.demo import DemoSpec, make_demo, make_demos, replay
from doughlab.expert.optimize import (
    EXPERT_SETTINGS,
    ExpertResult,
    ExpertSettings,
    env_score,
    expert_settings,
    optimize_actions,
)

__all__ = ["EXPERT_SETTINGS", "BatchRollout", "BatchScorer", "DemoSpec", "ExpertResult", "ExpertSettings",
           "env_score", "expert_settings", "make_demo", "make_demos", "optimize_actions", "optimize_batch", "replay"]
