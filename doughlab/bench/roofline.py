"""How fast a policy could possibly run here: its floating-point work counted op by op, against the measured
matrix-multiply rate of this machine (a roofline with the compute roof only).

``count_flops`` counts every ATen op that PyTorch's flop formulas know (matmuls, convolutions, attention: the ops
that do nearly all the arithmetic of these networks), forward and backward, also inside ``torch.autograd.grad``
(Langevin's chains), where :class:`torch.utils.flop_counter.FlopCounterMode` refuses. ``matmul_peak_gflops`` is
the rate of a large float32 matmul on the threads torch uses now: no network with the same arithmetic runs
faster, so ``peak / flops per sample`` bounds its samples/s from above.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import flop_registry

from doughlab.policies.precision import matmul_seconds


class _FlopCounter(TorchDispatchMode):
    def __init__(self) -> None:
        super().__init__()
        self.total = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        formula = flop_registry.get(func._overloadpacket)
        if formula is not None:
            self.total += int(formula(*args, **kwargs, out_val=out))
        return out


def count_flops(fn: Callable[[], Any]) -> int:
    """Floating-point operations (a multiply-add counts 2) of the ops ``fn()`` dispatches."""
    with _FlopCounter() as counter:
        fn()
    return counter.total


def matmul_peak_gflops(n: int = 1024, repeats: int = 10, dtype: torch.dtype = torch.float32,
                       budget_s: float = 2.0) -> float:
    """GFLOP/s of an ``n × n`` matmul in ``dtype`` (best of ``repeats``, after a warm-up) on torch's current
    threads; fewer repeats (at least 2) once ``budget_s`` seconds have gone (an emulated bfloat16 product takes
    ≈ 2 s at n = 1,024)."""
    return 2.0 * n ** 3 / matmul_seconds(n, dtype, repeats=repeats, budget_s=budget_s) / 1e9
