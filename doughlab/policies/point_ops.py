"""PointNet++'s operations on point tensors: farthest-point sampling, ball query, gathering and max-pooling.

Pure functions of ``(B, N, 3)`` clouds and ``(B, …, C)`` features (:mod:`doughlab.policies.encoders` builds the
set-abstraction layers from them). The CPU paths of :func:`gather_points` and :func:`max_pool` give torch's
``gather`` / ``max`` values and gradients to the bit, in the forms this CPU runs fastest (README "Benchmark").
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor, nn
from torch.autograd.function import once_differentiable


def farthest_point_sample(xyz: Tensor, n_samples: int) -> Tensor:
    """Indices ``(B, S)`` of ``S = min(n_samples, N)`` farthest-point-sampled points of ``xyz (B, N, 3)``.

    Deterministic: starts from point 0, then repeatedly takes the point farthest (squared distance,
    float32) from those chosen, the lowest index on ties. On the CPU each cloud goes through ``fpsample``'s
    native vanilla FPS (the same algorithm, ~5× faster than a torch loop over centroids); on other devices
    a torch loop over the centroids, all clouds at once.
    """
    B, N, _ = xyz.shape
    S = min(n_samples, N)
    if xyz.device.type == "cpu" and S >= 1:
        import fpsample

        pts = xyz.detach().to(torch.float32).numpy()
        out = np.empty((B, S), dtype=np.int64)
        for b in range(B):
            out[b] = fpsample.fps_sampling(pts[b], S, start_idx=0)
        return torch.from_numpy(out)
    return _farthest_point_sample_torch(xyz, S)


def _farthest_point_sample_torch(xyz: Tensor, S: int) -> Tensor:
    B, N, _ = xyz.shape
    idx = torch.zeros(B, S, dtype=torch.long, device=xyz.device)
    dist = torch.full((B, N), float("inf"), device=xyz.device, dtype=xyz.dtype)
    farthest = torch.zeros(B, dtype=torch.long, device=xyz.device)
    rows = torch.arange(B, device=xyz.device)
    for i in range(S):
        idx[:, i] = farthest
        centroid = xyz[rows, farthest].unsqueeze(1)  # (B, 1, 3)
        torch.minimum(dist, (xyz - centroid).square().sum(-1), out=dist)
        farthest = dist.argmax(-1)
    return idx


def ball_query(xyz: Tensor, centroids: Tensor, radius: float, k: int) -> Tensor:
    """Indices ``(B, S, k)`` of up to ``k`` points of ``xyz (B,N,3)`` within ``radius`` of each centroid.

    PointNet++ semantics: the first ``k`` in-radius points in index order; slots left over repeat the
    first one found (a centroid taken from ``xyz`` always finds itself); a centroid with no point in range
    gets its nearest point in every slot. The fast matmul ``cdist`` only proposes candidates (with a
    float-rounding margin); membership is decided by the exact squared distance Σ(c − x)² of each
    candidate, and the slots come from the candidates' order, so no ``(B, S, N)`` sort.
    """
    B, N, _ = xyz.shape
    S = centroids.shape[1]
    k = min(k, N)
    r2 = float(radius) * float(radius)
    approx = torch.cdist(centroids, xyz).square_()  # (B, S, N); may use |c|² + |x|² − 2c·x
    scale = float(xyz.square().sum(-1).amax() + centroids.square().sum(-1).amax()) if N and S else 0.0
    margin = 64 * torch.finfo(approx.dtype).eps * (scale + r2)
    b, s, n = (approx <= r2 + margin).nonzero(as_tuple=True)  # row-major: n ascending within a (b, s) row
    exact = (xyz[b, n] - centroids[b, s]).square().sum(-1)
    inside = exact <= r2
    b, s, n = b[inside], s[inside], n[inside]
    row = b * S + s
    count = torch.bincount(row, minlength=B * S)
    rank = torch.arange(len(row), device=xyz.device) - (count.cumsum(0) - count)[row]
    keep = rank < k
    idx = torch.full((B * S, k), N, dtype=torch.long, device=xyz.device)
    idx[row[keep], rank[keep]] = n[keep]
    idx = idx.view(B, S, k)
    first = idx[..., :1]
    empty = (count == 0).view(B, S, 1)
    if bool(empty.any()):
        first = torch.where(empty, approx.argmin(-1, keepdim=True), first)
    return torch.where(idx == N, first, idx)


class _FirstMax(torch.autograd.Function):
    """``x.max(dim).values`` with torch's gradient of it, to the bit, in elementwise passes over the k slices along
    ``dim``: a running maximum and the index of the first slice that holds it (torch.max's arg-max on ties), then
    the backward's scatter of the gradient to that index, as torch's. On this CPU torch's index-tracking max
    reduction is the slow part: a (64, 64, 8, 64) input's forward and backward take 6.7 ms against 9.7."""

    @staticmethod
    def forward(ctx, x: Tensor, dim: int) -> Tensor:
        y = x.select(dim, 0).clone()
        index = torch.zeros(y.shape, dtype=torch.uint8)
        greater = torch.empty(y.shape, dtype=torch.bool)
        for j in range(1, x.shape[dim]):
            xj = x.select(dim, j)
            torch.gt(xj, y, out=greater)
            torch.maximum(y, xj, out=y)
            index.mul_(~greater).add_(greater, alpha=j)
        ctx.save_for_backward(index)
        ctx.dim, ctx.shape = dim, x.shape
        return y

    @staticmethod
    @once_differentiable
    def backward(ctx, grad: Tensor) -> tuple[Tensor, None]:
        (index,) = ctx.saved_tensors
        out = grad.new_zeros(ctx.shape)
        return out.scatter_(ctx.dim, index.long().unsqueeze(ctx.dim), grad.unsqueeze(ctx.dim)), None


def _running_max(x: Tensor, dim: int) -> Tensor:
    y = x.select(dim, 0).clone()
    for j in range(1, x.shape[dim]):
        torch.maximum(y, x.select(dim, j), out=y)
    return y


LOOP_MAX_NUMEL = 1 << 16
"""Inputs of at least this many elements are max-pooled on the CPU by elementwise passes (below it torch.max's
per-call cost is smaller than the passes')."""


def max_pool(x: Tensor, dim: int) -> Tensor:
    """Max over ``dim`` (PointNet's symmetric pooling). ``max`` rather than ``amax``: the same values, but the
    backward pass routes each gradient to one arg-max instead of building an equality mask over the whole input
    and sharing it among ties (≈ 40% of a PointNet++ training step on the CPU). On exact ties (padded
    ball-query slots repeat one point) the gradient reaches that point once. Large CPU inputs go through
    elementwise passes (:class:`_FirstMax`; without a gradient, the running maximum alone: 0.7 ms against
    6.7 for the input above), with ``x.max(dim)``'s values and gradients to the bit."""
    if not x.is_cpu or x.numel() < LOOP_MAX_NUMEL or x.shape[dim] > 255:
        return x.max(dim=dim).values
    if torch.is_grad_enabled() and x.requires_grad:
        return _FirstMax.apply(x, dim)
    return _running_max(x, dim)


def pool_then_activate(layers: Sequence[nn.Module], x: Tensor, dim: int) -> Tensor:
    """``max_pool(layers(x), dim)`` with a last ReLU moved after the pooling: max(ReLU(z)) = ReLU(max(z)) for a
    non-decreasing activation, and the gradients are equal to the bit (both reach the first arg-max of z, and
    only where that maximum is positive), on k× fewer elements."""
    modules = list(layers)
    last = modules.pop() if modules and isinstance(modules[-1], nn.ReLU) else None
    for m in modules:
        x = m(x)
    x = max_pool(x, dim)
    return last(x) if last is not None else x


def gather_points(x: Tensor, idx: Tensor) -> Tensor:
    """``x (B, N, C)`` gathered at ``idx (B, *I)`` → ``(B, *I, C)``: one ``index_select`` of whole rows of the
    flattened ``(B·N, C)`` (≈ 4× faster forward and backward on the CPU than ``gather`` with the index expanded
    over C; the same values and gradients)."""
    B, N, C = x.shape
    rows = idx.reshape(B, -1) + torch.arange(B, device=x.device).unsqueeze(1) * N
    return x.reshape(B * N, C).index_select(0, rows.reshape(-1)).reshape(*idx.shape, C)
