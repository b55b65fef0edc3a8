"""Particle-to-grid mass transfer in torch (differentiable), for losses on grid mass."""

from __future__ import annotations

import torch

from doughlab.sim.config import SimConfig


def grid_mass(x: torch.Tensor, particle_mass: float, config: SimConfig) -> torch.Tensor:
    """Mass on the grid nodes (B,nx,ny,nz) of particles x (B,N,3), with the simulator's quadratic B-spline."""
    B, N, _ = x.shape
    nx, ny, nz = config.grid
    dims = torch.tensor([nx, ny, nz], device=x.device)
    xg = (x - torch.as_tensor(config.origin, dtype=x.dtype, device=x.device)) / config.dx
    base = torch.floor(xg - 0.5).long()
    base = torch.minimum(torch.clamp(base, min=0), dims - 3)
    fx = xg - base.to(x.dtype)
    w = torch.stack([0.5 * (1.5 - fx) ** 2, 0.75 - (fx - 1.0) ** 2, 0.5 * (fx - 0.5) ** 2], -2)  # (B,N,3,3)
    out = torch.zeros(B, nx * ny * nz, dtype=x.dtype, device=x.device)
    for a in range(3):
        for c in range(3):
            for e in range(3):
                weight = w[..., a, 0] * w[..., c, 1] * w[..., e, 2] * particle_mass
                idx = ((base[..., 0] + a) * ny + (base[..., 1] + c)) * nz + (base[..., 2] + e)
                out = out.scatter_add(1, idx, weight)
    return out.reshape(B, nx, ny, nz)
