"""The stages of ``reproduce``, in order: one module each, run as ``STAGES[name](ctx)``
(:class:`doughlab.evaluation.context.RunContext`). A stage skips what is already complete."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from doughlab.evaluation.context import RunContext
from doughlab.evaluation.stages import demos, evaluate, report, train

STAGES: dict[str, Callable[[RunContext], Any]] = {
    "demos": demos.run,
    "train": train.run,
    "evaluate": evaluate.run,
    "report": report.run,
}
"""Stage name → its function; ``reproduce --stages`` picks from these (in this order for a full run)."""

__all__ = ["STAGES"]
