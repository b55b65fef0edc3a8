"""Toy regression tasks where explicit and implicit models differ (IBC §4 / Fig. 2 style).

- ``step``: 1-D observation x ∈ [0, 1], action y = f(x) with f a staircase with jumps at 0.25, 0.5, 0.75.
- ``multimodal``: x ∈ [−1, 1], two valid actions y = ±g(x), g(x) = 0.5 + 0.3 sin(πx); each training
  label picks one of them at random (a multi-valued map; the mean of the two is never valid).
- ``particle``: N-D particle reaching. Observation = (particle position p, goal A, goal B) ∈ [0, 1]^{3N};
  action = the position set-point of the nearer goal, so it jumps where p crosses the bisector plane
  of A and B (discontinuous in the observation).

Each task gives training pairs, test observations, the set of valid actions per test observation (for
the error to the nearest valid action) and each test observation's distance to a discontinuity; for
``step`` also which test inputs lie between the two training inputs that bracket a jump (there no data
tells on which side of the jump an input lies, so those are kept out of ``near_discontinuity_mse``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from doughlab.errors import ArgumentRangeError

TASKS = ("step", "multimodal", "particle")

STEP_EDGES = (0.25, 0.5, 0.75)
STEP_LEVELS = (-0.6, 0.3, -0.2, 0.7)


@dataclass
class ToyData:
    """A toy task instance (float32 tensors).

    ``modes (n_test, M, A)``: the valid actions of each test observation (M = 1 unless multi-valued);
    ``disc_dist (n_test,)``: distance of each test observation to the nearest discontinuity (inf if none).
    """

    name: str
    train_obs: Tensor
    train_actions: Tensor
    test_obs: Tensor
    modes: Tensor
    disc_dist: Tensor
    near_threshold: float  # test observations with disc_dist < this count as "near a discontinuity"
    mode_tolerance: float  # a prediction within this (max-abs) distance of a valid action "hits" it
    bracket: Tensor | None = None  # (n_test,) bool: between the two training inputs that bracket a jump


def step_function(x: Tensor) -> Tensor:
    """Staircase ``(n,) → (n,)``: level k on [edge_{k−1}, edge_k)."""
    k = torch.bucketize(x, torch.tensor(STEP_EDGES, dtype=x.dtype), right=True)
    return torch.tensor(STEP_LEVELS, dtype=x.dtype)[k]


def multimodal_branches(x: Tensor) -> Tensor:
    """``(n,) → (n, 2)``: the two valid actions ±(0.5 + 0.3 sin(πx))."""
    g = 0.5 + 0.3 * torch.sin(math.pi * x)
    return torch.stack([g, -g], dim=-1)


def nearest_goal(obs: Tensor) -> Tensor:
    """Particle task label: ``obs (n, 3N)`` = (p, A, B) → the nearer goal ``(n, N)``."""
    p, a, b = obs.chunk(3, dim=-1)
    near_a = (p - a).square().sum(-1, keepdim=True) <= (p - b).square().sum(-1, keepdim=True)
    return torch.where(near_a, a, b)


def bisector_distance(obs: Tensor) -> Tensor:
    """Particle task: distance of p to the bisector plane of A and B, ``(n,)``."""
    p, a, b = obs.chunk(3, dim=-1)
    num = ((p - b).square().sum(-1) - (p - a).square().sum(-1)).abs()
    return num / (2 * (a - b).norm(dim=-1).clamp_min(1e-6))


def make_task(name: str, n_train: int | None = None, n_test: int | None = None, seed: int = 0,
              dim: int = 2) -> ToyData:
    """Build toy task ``name`` (see module docstring); ``dim`` is the particle task's N."""
    g = torch.Generator().manual_seed(seed)
    if name == "step":
        n_train, n_test = n_train or 200, n_test or 2000
        x = torch.rand(n_train, generator=g)
        xt = torch.linspace(0, 1, n_test)
        edges = torch.tensor(STEP_EDGES)
        dist = (xt[:, None] - edges).abs().amin(-1)
        bracket = torch.zeros(n_test, dtype=torch.bool)
        for e in STEP_EDGES:  # no data says on which side of the jump these test inputs lie
            left, right = x[x < e], x[x >= e]
            lo = left.max() if len(left) else torch.tensor(0.0)
            hi = right.min() if len(right) else torch.tensor(1.0)
            bracket |= (xt > lo) & (xt < hi)
        return ToyData(name, x[:, None], step_function(x)[:, None], xt[:, None], step_function(xt)[:, None, None],
                       dist, near_threshold=0.02, mode_tolerance=0.1, bracket=bracket)
    if name == "multimodal":
        n_train, n_test = n_train or 400, n_test or 1000
        x = torch.rand(n_train, generator=g) * 2 - 1
        branch = torch.randint(2, (n_train,), generator=g)
        y = multimodal_branches(x).gather(1, branch[:, None])
        xt = torch.linspace(-1, 1, n_test)
        return ToyData(name, x[:, None], y, xt[:, None], multimodal_branches(xt)[:, :, None],
                       torch.full((n_test,), math.inf), near_threshold=0.0, mode_tolerance=0.1)
    if name == "particle":
        if dim < 1:
            raise ArgumentRangeError(f"particle task needs dim ≥ 1, got {dim}")
        n_train, n_test = n_train or 2000, n_test or 2000
        obs = torch.rand(n_train, 3 * dim, generator=g)
        test = torch.rand(n_test, 3 * dim, generator=g)
        return ToyData(name, obs, nearest_goal(obs), test, nearest_goal(test)[:, None, :],
                       bisector_distance(test), near_threshold=0.05, mode_tolerance=0.1)
    raise ValueError(f"unknown toy task {name!r}; choose one of {list(TASKS)}")


def evaluate_predictions(data: ToyData, pred: Tensor) -> dict[str, float]:
    """Metrics of predictions ``(n_test, A)``.

    ``test_mse``: mean over test points of the squared error (mean over action dims) to the nearest
    valid action; ``near_discontinuity_mse``: the same over points nearer than ``near_threshold`` to a
    discontinuity — for ``step`` leaving out the points between the two training inputs that bracket
    a jump (no data tells on which side of the jump they lie; ``near_discontinuity_mse_with_bracket``
    keeps them); ``far_mse``: points farther than ``near_threshold``; ``mode_hit_rate``: fraction within
    ``mode_tolerance`` (max-abs) of a valid action; ``between_modes_rate`` (multimodal): fraction closer
    to the mean of the modes than to any mode.
    """
    err = (pred[:, None, :] - data.modes).square().mean(-1)  # (n, M)
    nearest = err.amin(-1)
    out = {"test_mse": float(nearest.mean()),
           "mode_hit_rate": float(((pred[:, None, :] - data.modes).abs().amax(-1).amin(-1)
                                   <= data.mode_tolerance).float().mean())}
    if data.near_threshold > 0:
        near = data.disc_dist < data.near_threshold
        if data.bracket is not None:
            out["near_discontinuity_mse"] = float(nearest[near & ~data.bracket].mean())
            out["near_discontinuity_mse_with_bracket"] = float(nearest[near].mean())
            out["bracket_fraction"] = float(data.bracket.float().mean())
        else:
            out["near_discontinuity_mse"] = float(nearest[near].mean())
        out["far_mse"] = float(nearest[~near].mean())
        out["near_fraction"] = float(near.float().mean())
    if data.modes.shape[1] > 1:
        centre = data.modes.mean(1)
        to_centre = (pred - centre).square().mean(-1)
        out["between_modes_rate"] = float((to_centre < nearest).float().mean())
    return out
