"""PlasticineLab's task loss on one state, differentiable in torch.

loss = w_d · Σ_nodes |m − m*| + w_s · Σ_nodes SDF*·m + w_c · contact, with PL's weights (10, 10, 1).
m is the dough's grid mass (simulator B-spline P2G) with every particle carrying 1/N, so the total mass
is 1 at every preset and resolution (PL's absolute mass differs by a constant factor). m* is the same
for the target particles; SDF* is the distance (PL units) of each node to the target's grid-mass
support (0 on it; PL's definition, :func:`doughlab.tasks.scene.support_sdf`), so the target particles
themselves have zero loss apart from contact. contact = (min over particles of max(roller SDF, 0))²:
zero once the roller touches the dough, pulling the roller towards it before.

Optionally (``LossWeights.emd`` > 0, not PL's) the episode loss adds the final state's EMD to the target,
:func:`final_emd_loss`: the score's own distance, whose gradient the grid terms only approximate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from doughlab.tasks.configs import ROLLER_HALF_LENGTH, ROLLER_RADIUS, TaskConfig
from doughlab.tasks.presets import LossWeights, Preset, get_preset
from doughlab.tasks.scene import support_sdf, target_particles

LOSS_TERMS = ("loss", "density_loss", "sdf_loss", "contact_loss")


def roller_spec(softness: float = 0.0):
    """The rolling pin: ToolSpec("capsule", (0.03, 0.15, 0)), friction 0.9, given contact softness."""
    from doughlab.sim import ToolSpec

    return ToolSpec("capsule", (ROLLER_RADIUS, ROLLER_HALF_LENGTH, 0.0), friction=0.9,
                    softness=float(softness))


@dataclass
class TorchTarget:
    """Target of a configuration on the sim device: particles (N,3), mass (nx,ny,nz), sdf (nx,ny,nz)."""

    particles: torch.Tensor
    mass: torch.Tensor
    sdf: torch.Tensor

    @classmethod
    def build(cls, config: TaskConfig, preset: str | Preset, dtype: torch.dtype = torch.float32,
              device: torch.device | str = "cpu") -> TorchTarget:
        from doughlab.sim import grid_mass

        p = get_preset(preset)
        particles = torch.tensor(target_particles(config, p.n_particles), dtype=dtype, device=device)
        mass = grid_mass(particles[None].cpu(), 1.0 / p.n_particles, p.sim_config(device="cpu"))[0]
        sdf = torch.tensor(support_sdf(mass.double().numpy(), p.dx, p.support_threshold), dtype=dtype, device=device)
        return cls(particles, mass.to(device), sdf)


def state_loss(x: torch.Tensor, tool_pos: torch.Tensor, tool_quat: torch.Tensor, target: TorchTarget,
               preset: str | Preset, weights: LossWeights | None = None) -> dict[str, torch.Tensor]:
    """Loss terms (each (B,)) of particle positions x (B,N,3) with the roller at pos (B,3), quat (B,4).

    Returns ``loss`` (weighted total), ``density_loss`` Σ|m−m*|, ``sdf_loss`` Σ SDF*·m and
    ``contact_loss`` (min positive roller SDF)², unweighted except ``loss``.
    """
    from doughlab.sim import grid_mass, tool_sdf

    p = get_preset(preset)
    w = weights or p.weights
    m = grid_mass(x, 1.0 / x.shape[1], p.sim_config(device="cpu"))
    density = (m - target.mass).abs().flatten(1).sum(1)
    sdf = (m * target.sdf).flatten(1).sum(1)
    d = tool_sdf(x, tool_pos, tool_quat, roller_spec()).clamp(min=0.0)
    contact = d.min(dim=1).values ** 2
    total = w.density * density + w.sdf * sdf + w.contact * contact
    return {"loss": total, "density_loss": density, "sdf_loss": sdf, "contact_loss": contact}


def final_emd_loss(x: torch.Tensor, target: TorchTarget, n_samples: int,
                   generator: np.random.Generator) -> torch.Tensor:
    """EMD (Euclidean cost, PL units) between a random subsample of ``n_samples`` particles of ``x (N,3)`` and as
    many target particles: a scalar, differentiable in ``x``.

    The exact optimal plan P of the subsample (POT ``ot.emd``, as the metric) is held fixed and the loss is
    Σ P_ij ‖x_i − y_j‖: by the envelope theorem its gradient is the EMD's (almost everywhere). A fresh subsample per
    call (from ``generator``) keeps the optimiser from fitting the metric's own seeded subsample.
    """
    import ot

    y = target.particles
    k = min(int(n_samples), x.shape[0], y.shape[0])
    ix = torch.from_numpy(generator.choice(x.shape[0], size=k, replace=False)).to(x.device)
    iy = torch.from_numpy(generator.choice(y.shape[0], size=k, replace=False)).to(x.device)
    cost = torch.cdist(x[ix], y[iy].to(x.dtype))
    w = np.full(k, 1.0 / k)
    plan = ot.emd(w, w, cost.detach().double().cpu().numpy(), numItermax=1_000_000)
    return (torch.as_tensor(plan, dtype=x.dtype, device=x.device) * cost).sum()


def final_emd_term(x: torch.Tensor, target: TorchTarget, preset: str | Preset,
                   generator: np.random.Generator) -> torch.Tensor | float:
    """The episode loss's optional EMD term of the final state ``x (N,3)``: ``LossWeights.emd`` ×
    :func:`final_emd_loss` (a scalar tensor), or 0.0 when that weight is 0 (PL's loss)."""
    p = get_preset(preset)
    if p.weights.emd <= 0:
        return 0.0
    return p.weights.emd * final_emd_loss(x, target, p.emd_samples, generator)
