"""Particles of the dough and of its target, and the target's grid mass and signed-distance field.

All positions are in PL units (N,3) float64 numpy unless stated; sampling is seeded by the
configuration's ``seed`` so a configuration always gives the same particles.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from doughlab.tasks.configs import DISC_THICKNESS, TaskConfig
from doughlab.tasks.presets import SUPPORT_THRESHOLD, Preset, get_preset

FLOOR_CLEARANCE = 1e-4
"""The dough sphere's lowest particle sits this far above the floor."""


def sample_sphere(center: np.ndarray, radius: float, n: int, rng: np.random.Generator) -> np.ndarray:
    """n points uniform in the ball (N,3)."""
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = radius * rng.random(n) ** (1.0 / 3.0)
    return np.asarray(center, dtype=float) + d * r[:, None]


def sample_disc(center_xz: np.ndarray, radius: float, thickness: float, n: int,
                rng: np.random.Generator) -> np.ndarray:
    """n points uniform in the solid cylinder of the given radius lying on the floor (y ∈ [0, thickness])."""
    phi = rng.uniform(0.0, 2.0 * math.pi, n)
    r = radius * np.sqrt(rng.random(n))
    y = thickness * rng.random(n)
    return np.stack([center_xz[0] + r * np.cos(phi), y, center_xz[1] + r * np.sin(phi)], axis=1)


def dough_particles(config: TaskConfig, n: int) -> np.ndarray:
    """Initial dough: n particles uniform in the sphere resting on the floor (N,3)."""
    rng = np.random.default_rng([config.seed, 0])
    c = config.dough_center.copy()
    c[1] += FLOOR_CLEARANCE
    return sample_sphere(c, config.radius, n, rng)


def target_particles(config: TaskConfig, n: int) -> np.ndarray:
    """Target: n particles uniform in the disc of the dough's volume, thickness DISC_THICKNESS (N,3)."""
    rng = np.random.default_rng([config.seed, 1])
    g = config.target_center
    return sample_disc(np.array([g[0], g[2]]), config.disc_radius, DISC_THICKNESS, n, rng)


def disc_sdf(points: np.ndarray, config: TaskConfig) -> np.ndarray:
    """Unsigned distance (≥ 0, 0 inside) from points (...,3) to the target disc solid."""
    g = config.target_center
    p = np.asarray(points, dtype=float)
    r = np.hypot(p[..., 0] - g[0], p[..., 2] - g[2]) - config.disc_radius
    dy = np.maximum(-p[..., 1], p[..., 1] - DISC_THICKNESS)
    return np.hypot(np.maximum(r, 0.0), np.maximum(dy, 0.0))


def grid_node_positions(preset: Preset) -> np.ndarray:
    """World positions of the preset's grid nodes (nx,ny,nz,3)."""
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in preset.grid], indexing="ij"), -1)
    return np.asarray(preset.origin) + idx * preset.dx


@dataclass
class Target:
    """The goal of one configuration at one preset.

    particles (N,3); mass: grid mass of the particles with total mass 1, (nx,ny,nz); sdf: distance
    (PL units) of every grid node to the target's mass support (nodes with more than the preset's
    ``support_threshold`` of the mass), 0 on it (nx,ny,nz) — PlasticineLab's definition, so the target
    itself has zero SDF loss.
    """

    particles: np.ndarray
    mass: np.ndarray
    sdf: np.ndarray


def grid_mass_np(x: np.ndarray, preset: Preset, total_mass: float = 1.0) -> np.ndarray:
    """Grid mass (nx,ny,nz) of particles x (N,3) with total ``total_mass``: the simulator's P2G, as numpy."""
    import torch

    from doughlab.sim import grid_mass

    xt = torch.as_tensor(np.asarray(x, dtype=np.float64))[None]
    return grid_mass(xt, total_mass / len(xt[0]), preset.sim_config(device="cpu", dtype="float64"))[0].numpy()


def support_sdf(mass: np.ndarray, dx: float, threshold: float = SUPPORT_THRESHOLD) -> np.ndarray:
    """Euclidean distance (PL units) from each node to the nearest node with mass > threshold·Σmass."""
    from scipy.ndimage import distance_transform_edt

    support = mass > threshold * mass.sum()
    if not support.any():
        raise ValueError("the target has no grid mass above the support threshold")
    return distance_transform_edt(~support) * dx


def make_target(config: TaskConfig, preset: str | Preset) -> Target:
    """Target particles, grid mass (total 1) and node SDF for a configuration at a preset."""
    p = get_preset(preset)
    particles = target_particles(config, p.n_particles)
    mass = grid_mass_np(particles, p)
    return Target(particles=particles, mass=mass, sdf=support_sdf(mass, p.dx, p.support_threshold))
