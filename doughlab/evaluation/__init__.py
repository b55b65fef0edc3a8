"""Evaluation: roll policies (and the expert, scripted, no-op and oracle agents) on the task's
configurations, score them by the paper's normalised EMD, aggregate, draw the figures, and reproduce the
whole study (``reproduce``).

::

    from doughlab.evaluation import evaluate, reproduce
    summary = evaluate("runs/ibc-langevin/best", "runs/eval/ibc", preset="quick", split="heldout")
    results = reproduce("runs/quick", preset="quick", seeds=1)
"""

from doughlab.evaluation.agents import SPECIAL_AGENTS, AgentError, AgentSpec, agent_spec, resolve_checkpoint
from doughlab.evaluation.episodes import run_episode
from doughlab.evaluation.evaluate import (
    EvalSpec,
    EvaluationError,
    evaluate,
    load_evaluation,
    pending_configs,
    run_evaluations,
    summarize_records,
)
from doughlab.evaluation.reproduce import (
    METHODS,
    PAPER_RESULTS,
    REPRODUCE_PRESETS,
    STAGES,
    ReproduceError,
    ReproduceSettings,
    reproduce,
    reproduce_settings,
)
from doughlab.evaluation.scoring import score_final
from doughlab.evaluation.stats import aggregate, bootstrap_ci
from doughlab.evaluation.subsets import spread_configs

__all__ = [
    "METHODS", "PAPER_RESULTS", "REPRODUCE_PRESETS", "SPECIAL_AGENTS", "STAGES", "AgentError", "AgentSpec", "EvalSpec",
    "EvaluationError", "ReproduceError", "ReproduceSettings", "agent_spec", "aggregate", "bootstrap_ci", "evaluate",
    "load_evaluation", "pending_configs", "reproduce", "reproduce_settings", "resolve_checkpoint", "run_episode",
    "run_evaluations", "score_final", "spread_configs", "summarize_records",
]
