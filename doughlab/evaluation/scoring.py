"""The one scoring path of every evaluated method: the paper's normalised EMD of a final dough state.

score = (D(P₀, P_g) − D(P_T, P_g)) / D(P₀, P_g) with P₀ the configuration's initial dough particles,
P_g its target particles (as the env holds them: float32) and P_T the final particles; D is the exact
EMD of :func:`doughlab.tasks.emd` on the preset's ``emd_samples`` subsample seeded by the configuration's
seed. This is exactly the env's ``info["normalized_emd"]`` (checked in the tests): 1 for a final state
equal to the target, ≈0 for a dough left alone, negative for one moved away from the target.
"""

from __future__ import annotations

import math

import numpy as np

from doughlab.tasks import Preset, TaskConfig, dough_particles, emd, get_preset, target_particles


def initial_cloud(config: TaskConfig, preset: str | Preset) -> np.ndarray:
    """P₀ (N,3) float64: the dough sphere's particles, as the env starts them."""
    return dough_particles(config, get_preset(preset).n_particles)


def target_cloud(config: TaskConfig, preset: str | Preset) -> np.ndarray:
    """P_g (N,3) float64 holding float32 values: the target disc particles as the env stores them."""
    t = target_particles(config, get_preset(preset).n_particles)
    return t.astype(np.float32).astype(np.float64)


def score_final(config: TaskConfig, preset: str | Preset, final: np.ndarray,
                d0: float | None = None) -> dict[str, float]:
    """Score of final particles (N,3): ``{"score", "emd", "emd_initial"}`` (PL length units for EMDs).

    A final state with NaN/inf particles (a failed simulation) gets ``score = emd = nan``.
    """
    p = get_preset(preset)
    target = target_cloud(config, p)
    if d0 is None:
        d0 = emd(initial_cloud(config, p), target, p.emd_samples, config.seed)
    x = np.asarray(final, dtype=np.float64)
    if x.shape != target.shape:
        raise ValueError(f"final particles must have shape {target.shape} (preset {p.name}), got {x.shape}")
    if not np.isfinite(x).all():
        return {"score": math.nan, "emd": math.nan, "emd_initial": float(d0)}
    d = emd(x, target, p.emd_samples, config.seed)
    return {"score": (d0 - d) / d0, "emd": d, "emd_initial": float(d0)}
