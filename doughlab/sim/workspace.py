"""The segment workspace: named per-substep buffers of one env step, grouped by what they hold.

Every field is 2-D or more with the substep slot first: particle slots 0..S (S+1), grid slots 0..S−1,
tool-pose slots 0..S. Items are flat over scenes: particle p of scene b is row b·N + p, tool t of scene b
row b·K + t, grid node (i, j, k) of scene b row ((b·nx + i)·ny + j)·nz + k. The same dataclasses hold
the values (torch), their adjoints (torch) and the Warp views of both that the kernels see. An adjoint may have
fewer slots than its value: with the hand-written adjoints the grid's have one and the stored SVD's none
(``MPMSim._alloc``).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, fields
from typing import Any


@dataclass
class ParticleSlots:
    """x, v (S+1, B·N, 3); C, F (S+1, B·N, 3, 3)."""

    x: Any
    v: Any
    C: Any
    F: Any


@dataclass
class GridSlots:
    """Per substep: momentum mv (S, B·cells, 3), mass m (S, B·cells), updated velocity v (S, B·cells, 3)."""

    mv: Any
    m: Any
    v: Any


@dataclass
class StressSlots:
    """Per substep and particle: the P2G affine momentum term A = −dt·V·4/dx²·τ + m·C (S, B·N, 3, 3) and the
    trial deformation gradient's SVD U (S, B·N, 3, 3), sigma (S, B·N, 3), V (S, B·N, 3, 3)."""

    affine: Any
    U: Any
    sigma: Any
    V: Any


@dataclass
class ToolSlots:
    """Tool poses at the substep boundaries: pos (S+1, B·K, 3), quat (S+1, B·K, 4) xyzw."""

    pos: Any
    quat: Any


@dataclass
class Workspace:
    """All buffers of one segment."""

    particles: ParticleSlots
    stress: StressSlots
    grid: GridSlots
    tools: ToolSlots

    def buffers(self) -> Iterator[tuple[str, Any]]:
        """(``group.field``, buffer) for every buffer."""
        for group in fields(self):
            part = getattr(self, group.name)
            for f in fields(part):
                yield f"{group.name}.{f.name}", getattr(part, f.name)

    def map(self, fn) -> Workspace:
        """A workspace of ``fn(name, buffer)`` for every buffer."""
        out = {}
        for group in fields(self):
            part = getattr(self, group.name)
            out[group.name] = type(part)(**{f.name: fn(f"{group.name}.{f.name}", getattr(part, f.name))
                                            for f in fields(part)})
        return Workspace(**out)
