"""The arithmetic precision a policy trains or acts in: float32, or bfloat16 autocast (matrix products in bfloat16
with float32 accumulation; weights, optimizer state and normalizers stay float32). README "Precision"."""

from __future__ import annotations

import torch

from doughlab.policies.batches import TrainDataError

PRECISIONS = ("float32", "bfloat16")
"""Training (:attr:`doughlab.policies.TrainConfig.precision`) and inference
(:attr:`doughlab.policies.runner.Execution.precision`) precisions."""


def check_precision(precision: str) -> str:
    """``precision`` if it is one of :data:`PRECISIONS`, else :class:`TrainDataError` naming them."""
    if precision not in PRECISIONS:
        raise TrainDataError(f"precision must be one of {list(PRECISIONS)}, got {precision!r}")
    return precision


def autocast(precision: str, device: torch.device | str = "cpu") -> torch.autocast:
    """The context a loss or a query runs in: ``torch.autocast`` to bfloat16, disabled for float32."""
    check_precision(precision)
    return torch.autocast(torch.device(device).type, dtype=torch.bfloat16, enabled=precision == "bfloat16")
