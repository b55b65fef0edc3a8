"""The particle state of a batch of scenes (:class:`SimState`) and the simulator's error.

Shapes: B scenes, N particles per scene.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

STATE_FIELDS = ("x", "v", "C", "F")
"""The fields of a :class:`SimState`, in order."""


class SimulationError(RuntimeError):
    """The simulation diverged (NaN/inf) or particles left the grid; the message says where."""


@dataclass
class SimState:
    """Particle state of all scenes: x, v (B,N,3); C, F (B,N,3,3). Torch tensors on the sim device."""

    x: torch.Tensor
    v: torch.Tensor
    C: torch.Tensor
    F: torch.Tensor

    def clone(self) -> SimState:
        return SimState(self.x.clone(), self.v.clone(), self.C.clone(), self.F.clone())

    def to(self, device: str | torch.device) -> SimState:
        return SimState(self.x.to(device), self.v.to(device), self.C.to(device), self.F.to(device))

    @staticmethod
    def at_rest(x: torch.Tensor) -> SimState:
        """State with positions x (B,N,3), zero velocity and affine field, undeformed F = I."""
        B, N, _ = x.shape
        eye = torch.eye(3, dtype=x.dtype, device=x.device).expand(B, N, 3, 3).clone()
        return SimState(x.clone(), torch.zeros_like(x), torch.zeros(B, N, 3, 3, dtype=x.dtype, device=x.device),
                        eye)
