"""Configuration dataclasses of the MPM engine, with validation at construction.

Units are PlasticineLab's: lengths in domain units (the classic domain is the unit cube), time in
seconds, density 1. All vectors are (x, y, z) with y up.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

SVD_METHODS = ("jacobi-warm", "jacobi", "warp")
"""3×3 SVDs of the return mapping (:mod:`doughlab.sim.svd`)."""


class SimConfigError(ValueError):
    """An invalid simulator parameter (the message names the field)."""


@dataclass(frozen=True)
class Material:
    """Elastoplastic material: fixed-corotated elasticity with von Mises plasticity (PlasticineLab).

    E: Young's modulus; nu: Poisson ratio; yield_stress: von Mises yield stress (``math.inf`` for a
    purely elastic material); density: mass per unit volume.
    """

    E: float = 5000.0
    nu: float = 0.2
    yield_stress: float = 50.0
    density: float = 1.0

    @property
    def mu(self) -> float:
        """Shear modulus μ = E / (2(1+ν))."""
        return self.E / (2.0 * (1.0 + self.nu))

    @property
    def lam(self) -> float:
        """First Lamé parameter λ = Eν / ((1+ν)(1−2ν))."""
        return self.E * self.nu / ((1.0 + self.nu) * (1.0 - 2.0 * self.nu))

    @property
    def wave_speed(self) -> float:
        """P-wave speed √((λ+2μ)/ρ), the speed that bounds the stable time step."""
        return math.sqrt((self.lam + 2.0 * self.mu) / self.density)

    def validate(self) -> None:
        if not self.E > 0 or not math.isfinite(self.E):
            raise SimConfigError(f"material.E must be a positive finite Young's modulus, got {self.E}")
        if not -1.0 < self.nu < 0.5:
            raise SimConfigError(f"material.nu must lie in (-1, 0.5), got {self.nu}")
        if not self.yield_stress > 0:
            raise SimConfigError(f"material.yield_stress must be positive (inf = elastic), got {self.yield_stress}")
        if not self.density > 0 or not math.isfinite(self.density):
            raise SimConfigError(f"material.density must be positive and finite, got {self.density}")


@dataclass(frozen=True)
class ToolSpec:
    """A rigid tool given by a signed-distance function in its local frame.

    shape: ``capsule`` (size = (radius, half_length, _), axis = local x), ``cylinder`` (same size,
    flat caps), ``box`` (size = half extents) or ``sphere`` (size = (radius, _, _)).
    friction: Coulomb coefficient on the tool surface. softness: width parameter of the soft contact
    band (influence = exp(−softness·sdf)); 0 gives hard contact only where sdf ≤ 0.
    """

    shape: Literal["capsule", "cylinder", "box", "sphere"] = "capsule"
    size: tuple[float, float, float] = (0.03, 0.15, 0.0)
    friction: float = 0.9
    softness: float = 0.0

    SHAPES = ("capsule", "cylinder", "box", "sphere")

    @property
    def shape_id(self) -> int:
        return self.SHAPES.index(self.shape)

    def validate(self) -> None:
        if self.shape not in self.SHAPES:
            raise SimConfigError(f"tool.shape must be one of {self.SHAPES}, got {self.shape!r}")
        if len(self.size) != 3:
            raise SimConfigError(f"tool.size must have 3 entries, got {self.size}")
        needed = {"capsule": 2, "cylinder": 2, "box": 3, "sphere": 1}[self.shape]
        if any(not s > 0 for s in self.size[:needed]):
            raise SimConfigError(f"tool.size of a {self.shape} needs {needed} positive entries, got {self.size}")
        if self.friction < 0 or self.softness < 0:
            raise SimConfigError(f"tool.friction and tool.softness must be ≥ 0, got {self.friction}, {self.softness}")


@dataclass(frozen=True)
class SimConfig:
    """MLS-MPM simulation parameters.

    grid: cells (nx, ny, nz); dx: cell size; origin: lower corner of the domain, which spans
    origin + grid·dx. dt: substep (s); substeps: substeps per environment step (the checkpoint
    segment of the gradient). gravity: (m/s²-like PL units). bound: boundary band in cells where walls
    and floor act. floor_friction: Coulomb coefficient of the floor. dtype: ``float32`` or
    ``float64``. device: ``cpu``, ``cuda``/``cuda:N`` or None (CUDA when available, else CPU).
    cfl: the largest accepted dt·c/dx, c the material's wave speed. svd: the 3×3 SVD of the return
    mapping, ``jacobi-warm`` (the fast default: Jacobi warm-started from the previous substep's V),
    ``jacobi`` (Jacobi from the identity every substep) or ``warp`` (Warp's builtin ``wp.svd3``); see
    :mod:`doughlab.sim.svd`. adjoint: the gradient's P2G/G2P adjoints, ``hand`` (written out, the fast
    default) or ``auto`` (Warp's generated ones); see :mod:`doughlab.sim.adjoints`.
    """

    grid: tuple[int, int, int] = (32, 32, 32)
    dx: float = 1.0 / 32
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    dt: float = 1e-4
    substeps: int = 20
    gravity: tuple[float, float, float] = (0.0, -30.0, 0.0)
    bound: int = 3
    floor_friction: float = 1.5
    material: Material = field(default_factory=Material)
    dtype: Literal["float32", "float64"] = "float32"
    device: str | None = None
    cfl: float = 0.5
    svd: Literal["jacobi-warm", "jacobi", "warp"] = "jacobi-warm"
    adjoint: Literal["hand", "auto"] = "hand"

    @property
    def inv_dx(self) -> float:
        return 1.0 / self.dx

    @property
    def n_cells(self) -> int:
        nx, ny, nz = self.grid
        return nx * ny * nz

    @property
    def domain_high(self) -> tuple[float, float, float]:
        return tuple(o + n * self.dx for o, n in zip(self.origin, self.grid, strict=True))

    @property
    def max_dt(self) -> float:
        """CFL bound on dt for this material and grid: cfl · dx / c."""
        return self.cfl * self.dx / self.material.wave_speed

    def validate(self) -> None:
        self.material.validate()
        if len(self.grid) != 3 or any(int(n) != n or n < 2 * self.bound + 3 for n in self.grid):
            raise SimConfigError(
                f"grid must be 3 integers each ≥ 2·bound+3 = {2 * self.bound + 3}, got {self.grid}")
        if not self.dx > 0:
            raise SimConfigError(f"dx must be positive, got {self.dx}")
        if len(self.origin) != 3 or len(self.gravity) != 3:
            raise SimConfigError("origin and gravity must have 3 entries")
        if not self.dt > 0:
            raise SimConfigError(f"dt must be positive, got {self.dt}")
        if self.dt > self.max_dt * (1 + 1e-9):
            raise SimConfigError(
                f"dt = {self.dt:.3g} s exceeds the CFL bound {self.max_dt:.3g} s "
                f"(= {self.cfl} · dx / c with dx = {self.dx:.4g}, wave speed c = {self.material.wave_speed:.3g} "
                f"for E = {self.material.E}, nu = {self.material.nu}); lower dt or E, or raise dx")
        if int(self.substeps) != self.substeps or self.substeps < 1:
            raise SimConfigError(f"substeps must be a positive integer, got {self.substeps}")
        if self.bound < 1:
            raise SimConfigError(f"bound must be ≥ 1 cell, got {self.bound}")
        if self.floor_friction < 0:
            raise SimConfigError(f"floor_friction must be ≥ 0, got {self.floor_friction}")
        if self.dtype not in ("float32", "float64"):
            raise SimConfigError(f"dtype must be 'float32' or 'float64', got {self.dtype!r}")
        if self.svd not in SVD_METHODS:
            raise SimConfigError(f"svd must be one of {', '.join(SVD_METHODS)}, got {self.svd!r}")
        if self.adjoint not in ("hand", "auto"):
            raise SimConfigError(f"adjoint must be 'hand' or 'auto', got {self.adjoint!r}")
