"""An exponential moving average of a policy's weights (diffusion_policy's EMA model; Polyak averaging).

After n updates the average moves towards the raw weights with decay d = min(``decay``, (1+n)/(10+n)):
ema ← d·ema + (1−d)·raw, so the first updates follow the raw weights closely and later ones average over
about 1/(1−``decay``) optimizer steps (200 at 0.995). Any policy kind takes it (its config's ``ema_decay``;
``Policy`` keeps the copy and swaps it in for ``predict``); 0 turns it off.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Iterator, Mapping
from contextlib import contextmanager

import torch
from torch import Tensor, nn


def check_decay(decay: float) -> None:
    """Raise ``ValueError`` unless ``decay`` is a number in [0, 1) (0: no EMA)."""
    if not (isinstance(decay, int | float) and math.isfinite(decay) and 0.0 <= decay < 1.0):
        raise ValueError(f"ema_decay must be in [0, 1) (0 turns the EMA off), got {decay!r}")


def averaged_copy(modules: Mapping[str, nn.Module]) -> nn.ModuleDict:
    """A frozen deep copy of ``modules`` (name → module) that holds the average."""
    ema = copy.deepcopy(nn.ModuleDict(dict(modules)))
    ema.requires_grad_(False)
    return ema


def pairs(modules: Mapping[str, nn.Module], ema: nn.ModuleDict) -> Iterator[tuple[Tensor, Tensor]]:
    """(raw, average) parameter pairs, in the order of ``ema``'s modules."""
    raw = [p for name in ema for p in modules[name].parameters()]
    avg = [p for name in ema for p in ema[name].parameters()]
    return zip(raw, avg, strict=True)


@torch.no_grad()
def update(modules: Mapping[str, nn.Module], ema: nn.ModuleDict, updates: int, decay: float) -> None:
    """One EMA step after ``updates`` earlier ones: ema ← d·ema + (1−d)·raw, d = min(decay, (1+n)/(10+n))."""
    d = min(decay, (1 + updates) / (10 + updates))
    for p, e in pairs(modules, ema):
        e.lerp_(p, 1.0 - d)


@contextmanager
def swapped(modules: Mapping[str, nn.Module], ema: nn.ModuleDict) -> Iterator[None]:
    """Within the block ``modules`` hold the averaged weights (tensors swapped, not copied)."""
    both = list(pairs(modules, ema))
    for p, e in both:
        p.data, e.data = e.data, p.data
    try:
        yield
    finally:
        for p, e in both:
            p.data, e.data = e.data, p.data
