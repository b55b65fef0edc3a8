"""Which configurations an evaluation runs: all of a split, or a documented spread of ``n`` of them.

Training split (125 = 5 radii × 5 target distances × 5 roller starts): the spread of 25 takes one
configuration per (radius, distance) cell — the roller start ``(i + 2j) mod 5`` (a Latin square: every
radius, distance and roller start appears 5 times), or, when ``prefer`` names configurations (e.g. the
ones with a demonstration), the first preferred one in cyclic roller order from it. This covers the
heatmap's dough size × target distance plane evenly. Fewer than 25: evenly spaced among those 25;
more: those 25, then evenly spaced among the other 100. Held-out split (10): evenly spaced indices.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from doughlab.tasks import TaskConfig, configs_for_split, load_config
from doughlab.tasks.configs import ROLLER_STARTS, TRAIN_DISTANCES, TRAIN_RADII


def _even(items: list, n: int) -> list:
    if n >= len(items):
        return list(items)
    idx = np.unique(np.round(np.linspace(0, len(items) - 1, n)).astype(int))
    return [items[i] for i in idx]


def train_grid_spread(prefer: Iterable[str] | None = None) -> list[TaskConfig]:
    """The 25 training configurations of the spread (one per radius × distance cell), in index order."""
    cfgs = configs_for_split("train")
    pref = set(prefer or ())
    nd, nk = len(TRAIN_DISTANCES), len(ROLLER_STARTS)
    out = []
    for i in range(len(TRAIN_RADII)):
        for j in range(nd):
            k0 = (i + 2 * j) % nk
            choice = cfgs[(i * nd + j) * nk + k0]
            for dk in range(nk):
                c = cfgs[(i * nd + j) * nk + (k0 + dk) % nk]
                if c.name in pref:
                    choice = c
                    break
            out.append(choice)
    return out


def spread_configs(split: str, n: int | None = None, prefer: Iterable[str] | None = None) -> list[TaskConfig]:
    """``n`` configurations of ``split`` spread over it (all when ``n`` is None or ≥ the split's size)."""
    cfgs = configs_for_split(split)  # type: ignore[arg-type]
    if n is not None and n < 1:
        raise ValueError(f"the number of configurations must be ≥ 1, got {n}")
    if n is None or n >= len(cfgs):
        return cfgs
    if split == "heldout":
        return _even(cfgs, n)
    grid = train_grid_spread(prefer)
    if n <= len(grid):
        return _even(grid, n)
    names = {c.name for c in grid}
    rest = [c for c in cfgs if c.name not in names]
    return sorted(grid + _even(rest, n - len(grid)), key=lambda c: c.extras["index"])


def resolve_configs(split: str, n: int | None = None, names: Iterable[str] | None = None) -> list[TaskConfig]:
    """Explicit configuration names (canonical names like ``heldout-03``) or the spread of ``n``."""
    if names:
        cfgs = [load_config(name) for name in names]
        for c in cfgs:
            if not c.name.startswith(split + "-"):
                raise ValueError(f"configuration {c.name!r} is not in the {split} split")
        return cfgs
    return spread_configs(split, n)
