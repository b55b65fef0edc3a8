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


@cache
def bfloat16_speedup(device: str = "cpu", n: int = 512, repeats: int = 2) -> float:
    """How many times faster an ``(n, n) @ (n, n)`` product runs in bfloat16 than in float32 on ``device`` (its
    type: ``cpu`` or ``cuda``), on torch's current threads: the best of ``repeats`` timings each after a warm-up.
    > 1 where the hardware has bfloat16 matrix units, ≈ 0.01 where torch emulates them (measured on an AVX2-only
    AMD EPYC: 0.9 against 79 GFLOP/s at n = 1,024; small products, n ≤ 128, can time either way there). Cached per
    process; ≈ 1 s on such a CPU at the default size, milliseconds where bfloat16 is native."""
    dev = torch.device(device)
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    a = torch.randn(n, n, device=dev)

    def seconds(x: torch.Tensor) -> float:
        x @ x
        sync()
        best = math.inf
        for _ in range(repeats):
            t = time.perf_counter()
            x @ x
            sync()
            best = min(best, time.perf_counter() - t)
        return max(best, 1e-9)

    return seconds(a) / seconds(a.to(torch.bfloat16))


def cpu_capability() -> str | None:
    """torch's CPU kernel level on this machine (``DEFAULT``, ``AVX2``, ``AVX512``, …; None where unknown)."""
    try:
        return torch.backends.cpu.get_cpu_capability()
    except Exception:  # noqa: BLE001 — an older torch or an unusual build
        return None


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
        where = f"this CPU (torch CPU capability {cpu_capability()}: no native bfloat16)"
    return (f"a bfloat16 matrix product runs {1 / speedup:.1f}× slower than float32's on {where}: bfloat16 will be "
            "slower, not faster — use float32")
