"""The arithmetic precision a policy trains or acts in: float32, or bfloat16 autocast (matrix products in bfloat16
with float32 accumulation; weights, optimizer state and normalizers stay float32). README "Precision".

bfloat16 is fast only where the hardware multiplies in it (AVX-512 BF16 or AMX on a CPU, tensor cores on a GPU);
elsewhere torch emulates it and a bfloat16 product can be ~100× slower than float32's. :func:`bfloat16_speedup`
measures that once per process, and :func:`slow_bfloat16_message` is the warning the CLI prints before a run that
asked for bfloat16 on such a machine.
"""

from __future__ import annotations

import math
import time
from functools import cache

import torch

from doughlab.machine import torch_cpu_capability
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


def matmul_seconds(n: int, dtype: torch.dtype = torch.float32, device: str = "cpu", repeats: int = 2,
                   budget_s: float = math.inf) -> float:
    """Seconds of one ``(n, n) @ (n, n)`` product in ``dtype`` on ``device`` and torch's current threads: the best of
    ``repeats`` after a warm-up, fewer (at least 2) once ``budget_s`` seconds of timing have gone."""
    dev = torch.device(device)
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    a, b = torch.randn(n, n, dtype=dtype, device=dev), torch.randn(n, n, dtype=dtype, device=dev)
    a @ b
    sync()
    best, start = math.inf, time.perf_counter()
    for i in range(repeats):
        t = time.perf_counter()
        a @ b
        sync()
        best = min(best, time.perf_counter() - t)
        if i >= 1 and time.perf_counter() - start > budget_s:
            break
    return max(best, 1e-9)


@cache
def bfloat16_speedup(device: str = "cpu", n: int = 512, repeats: int = 2) -> float:
    """How many times faster an ``(n, n) @ (n, n)`` product runs in bfloat16 than in float32 on ``device`` (its
    type: ``cpu`` or ``cuda``), on torch's current threads: the best of ``repeats`` timings each after a warm-up.
    > 1 where the hardware has bfloat16 matrix units, ≈ 0.01 where torch emulates them (measured on an AVX2-only
    AMD EPYC: 0.9 against 79 GFLOP/s at n = 1,024; small products, n ≤ 128, can time either way there). Cached per
    process; ≈ 1 s on such a CPU at the default size, milliseconds where bfloat16 is native."""
    return matmul_seconds(n, torch.float32, device, repeats) / matmul_seconds(n, torch.bfloat16, device, repeats)


def slow_bfloat16_message(precision: str, device: torch.device | str = "cpu") -> str | None:
    """The warning for a run in ``precision`` on ``device`` whose bfloat16 products are slower than float32's
    (:func:`bfloat16_speedup` < 1), else None. float32 runs measure nothing."""
    if check_precision(precision) != "bfloat16":
        return None
    kind = torch.device(device).type
    speedup = bfloat16_speedup(kind)
    if speedup >= 1:
        return None
    where = f"this {kind}"
    if kind == "cpu":
        where = f"this CPU (torch CPU capability {torch_cpu_capability()}: no native bfloat16)"
    return (f"a bfloat16 matrix product runs {1 / speedup:.1f}× slower than float32's on {where}: bfloat16 will be "
            "slower, not faster — use float32")
