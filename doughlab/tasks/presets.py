"""Resolution presets of the rolling task: ``tiny`` (tests), ``quick`` (CPU default), ``paper`` (PL).

Every preset covers the same task domain (:mod:`doughlab.tasks.configs`): its grid is the domain plus
the simulator's boundary band (``bound`` cells) on every side. The floor stops downward velocity at
the nodes below the band, and resting particles settle half a cell below the first free node layer,
so ``origin = (−bound·dx, −(bound − ½)·dx, −bound·dx)`` puts that resting level at y = 0 (a sphere
placed on y = 0 starts at rest instead of sinking into the band). The action scale is the per-episode
budget divided by the horizon, so an action sequence means the same roller path at every preset.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

from doughlab.errors import UnknownNameError
from doughlab.tasks.configs import (
    DOMAIN_XZ,
    DOMAIN_Y,
    ROLL_PER_EPISODE,
    VERTICAL_PER_EPISODE,
    YAW_PER_EPISODE,
)


@dataclass(frozen=True)
class LossWeights:
    """PlasticineLab's loss weights: 10·Σ|m−m*| + 10·Σ SDF*·m + 1·contact, per env step; ``emd``: weight of the
    final state's EMD to the target (:func:`doughlab.tasks.losses.final_emd_loss`, PL length units), added once per
    episode — not PL's (0, the default, keeps PL's loss)."""

    density: float = 10.0
    sdf: float = 10.0
    contact: float = 1.0
    emd: float = 0.0

    def __post_init__(self) -> None:
        bad = {k: v for k, v in vars(self).items() if not (isinstance(v, int | float) and v >= 0)}
        if bad:
            raise ValueError(f"loss weights must be numbers ≥ 0, got {bad}")


SUPPORT_THRESHOLD = 1e-6
"""Default fraction of the target's grid mass above which a node is in the target's support (SDF = 0).
PL uses an absolute 1e-4 with its total mass ~0.6, i.e. ≈ 1.7e-4 of the mass: a lower threshold leaves
the target's own SDF loss ~1e-7 instead of ~1e-4 (the support is then the B-spline footprint of the
target particles: 326 zero-SDF nodes against 256, mean of ten ``quick`` configurations). ``doughlab bench
departures`` measures both."""


@dataclass(frozen=True)
class Preset:
    """One resolution of the task.

    dx: cell size (PL units); dt: substep (s); substeps: substeps per env step; horizon: env steps T;
    n_particles: dough particles (fixed for every volume, as in PL); n_obs / n_goal: points in the
    observation's partial cloud and goal cloud; emd_samples: subsample size of the EMD metric;
    bound: boundary band (cells); opt_softness / env_softness: roller contact softness for trajectory
    optimisation and for the env; weights: loss weights; roll_per_episode / vertical_per_episode: the
    per-episode roll path and vertical travel (PL units) of full-scale actions; support_threshold: the
    target support's share of the target's grid mass (:data:`SUPPORT_THRESHOLD`). The last three are the
    task's departures from PL that ``doughlab bench departures`` varies; validated on construction.
    """

    name: str
    dx: float
    dt: float
    substeps: int
    horizon: int
    n_particles: int
    n_obs: int
    n_goal: int
    emd_samples: int = 1024
    bound: int = 3
    dtype: str = "float32"
    opt_softness: float = 666.0
    env_softness: float = 0.0
    weights: LossWeights = LossWeights()
    description: str = ""
    roll_per_episode: float = ROLL_PER_EPISODE
    vertical_per_episode: float = VERTICAL_PER_EPISODE
    support_threshold: float = SUPPORT_THRESHOLD

    def __post_init__(self) -> None:
        for name in ("dx", "dt", "roll_per_episode", "vertical_per_episode"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"preset {self.name}: {name} must be a positive number, got {value}")
        if not 0 < self.support_threshold < 1:
            raise ValueError(f"preset {self.name}: support_threshold must lie in (0, 1), got {self.support_threshold}")
        if self.substeps < 1 or self.horizon < 1:
            raise ValueError(f"preset {self.name}: substeps and horizon must be ≥ 1")

    # ------------------------------------------------------------------ derived
    @property
    def grid(self) -> tuple[int, int, int]:
        """Cells (nx, ny, nz): the task domain plus the boundary band on every side."""
        nxz = round(DOMAIN_XZ / self.dx)
        if abs(nxz * self.dx - DOMAIN_XZ) > 1e-9:
            raise ValueError(f"preset {self.name}: dx = {self.dx} does not divide the domain {DOMAIN_XZ}")
        ny = math.ceil(DOMAIN_Y / self.dx - 0.5 - 1e-9)
        b = 2 * self.bound
        return (nxz + b, ny + b, nxz + b)

    @property
    def origin(self) -> tuple[float, float, float]:
        o = -self.bound * self.dx
        return (o, o + 0.5 * self.dx, o)

    @property
    def n_cells(self) -> int:
        nx, ny, nz = self.grid
        return nx * ny * nz

    @property
    def step_time(self) -> float:
        """Simulated seconds per env step."""
        return self.dt * self.substeps

    @property
    def episode_time(self) -> float:
        return self.step_time * self.horizon

    @property
    def action_scale(self) -> tuple[float, float, float]:
        """Per-env-step displacement of an action of 1: (roll length, yaw rad, vertical length)."""
        T = self.horizon
        return (self.roll_per_episode / T, YAW_PER_EPISODE / T, self.vertical_per_episode / T)

    def sim_config(self, device: str | None = None, dtype: str | None = None):
        """The :class:`doughlab.sim.SimConfig` of this preset (physics per DESIGN §3)."""
        from doughlab.sim import SimConfig

        return SimConfig(grid=self.grid, dx=self.dx, origin=self.origin, dt=self.dt, substeps=self.substeps,
                         bound=self.bound, dtype=dtype or self.dtype, device=device)

    def with_(self, **changes: Any) -> Preset:
        return replace(self, **changes)

    def summary(self) -> dict[str, Any]:
        """Table row: sizes, time step and derived numbers (the demonstrations' fingerprint hashes it).

        The per-episode budgets enter through ``action_scale``; ``support_threshold`` appears only when it
        differs from the default, so stores made before it existed keep their fingerprints.
        """
        extra = {} if self.support_threshold == SUPPORT_THRESHOLD else {"support_threshold": self.support_threshold}
        return {**extra, "name": self.name, "grid": list(self.grid), "cells": self.n_cells, "dx": self.dx,
                "particles": self.n_particles, "dt": self.dt, "substeps": self.substeps,
                "horizon": self.horizon, "substeps_per_episode": self.substeps * self.horizon,
                "episode_time_s": self.episode_time, "action_scale": list(self.action_scale),
                "n_obs": self.n_obs, "n_goal": self.n_goal, "emd_samples": self.emd_samples,
                "description": self.description}


PRESETS: dict[str, Preset] = {
    "tiny": Preset(
        name="tiny", dx=DOMAIN_XZ / 16, dt=2.5e-4, substeps=10, horizon=10, n_particles=300,
        n_obs=128, n_goal=128, emd_samples=256,
        description="tests: 22×13×22 cells, 300 particles, 10 steps × 10 substeps (seconds per episode)"),
    "quick": Preset(
        name="quick", dx=1 / 40, dt=1.6e-4, substeps=12, horizon=24, n_particles=2500,
        n_obs=512, n_goal=512, emd_samples=1024,
        description="CPU default: 31×16×31 cells (dx 1/40), 2,500 particles, 24 steps × 12 substeps"),
    "paper": Preset(
        name="paper", dx=1 / 64, dt=1e-4, substeps=20, horizon=50, n_particles=10000,
        n_obs=1024, n_goal=1024, emd_samples=1024,
        description="PlasticineLab resolution: dx 1/64 (46×22×46 cells), 10,000 particles, "
                    "50 steps × 20 substeps, dt 1e-4"),
}


PRESET_NAMES: tuple[str, ...] = tuple(PRESETS)
"""The one list of preset names: every layer's per-preset tables and the CLI's ``--preset`` choices use it."""


def get_preset(preset: str | Preset) -> Preset:
    """A preset by name (``tiny``, ``quick``, ``paper``) or the Preset itself."""
    if isinstance(preset, Preset):
        return preset
    try:
        return PRESETS[preset]
    except KeyError:
        raise UnknownNameError(f"unknown preset {preset!r}; choose one of {sorted(PRESETS)}") from None
