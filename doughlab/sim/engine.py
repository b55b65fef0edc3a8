"""`MPMSim`: B batched MLS-MPM scenes with rigid tools, stepped one environment step at a time.

One environment step = ``config.substeps`` substeps = one *segment*. A segment runs in a workspace
holding a slot per substep for the particle state (x, v, C, F: S+1 slots) and the grid (S slots), so a
Warp tape over the segment can replay its adjoints exactly. Across segments only the boundary state is
kept, which is what makes the episode gradient (:mod:`doughlab.sim.autograd`) checkpointed.

Shapes: B scenes, N particles per scene, K tools per scene, S substeps per env step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import warp as wp

from doughlab.sim.config import SimConfig, SimConfigError, ToolSpec
from doughlab.sim.kernels import build_kernels

wp.config.log_level = wp.LOG_WARNING  # no banner or module-load lines; warnings still print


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


def default_device() -> str:
    """``cuda`` when Warp sees a CUDA device, else ``cpu``."""
    return "cuda:0" if wp.get_cuda_device_count() > 0 else "cpu"


class MPMSim:
    """B independent MLS-MPM scenes of N particles each, K rigid tools each, one kernel launch per phase.

    ``particle_volume`` is the volume each particle represents (default (dx/2)³, eight per cell);
    particle mass = density · volume.
    """

    def __init__(self, config: SimConfig, tools: list[ToolSpec], n_particles: int, batch: int = 1,
                 particle_volume: float | None = None):
        wp.init()
        config.validate()
        for t in tools:
            t.validate()
        if int(n_particles) != n_particles or n_particles < 1:
            raise SimConfigError(f"n_particles must be a positive integer, got {n_particles}")
        if int(batch) != batch or batch < 1:
            raise SimConfigError(f"batch must be a positive integer, got {batch}")
        if particle_volume is not None and not particle_volume > 0:
            raise SimConfigError(f"particle_volume must be positive, got {particle_volume}")
        self.config = config
        self.tools = list(tools)
        self.N, self.B, self.K, self.S = int(n_particles), int(batch), len(tools), int(config.substeps)
        self.device = config.device or default_device()
        self.torch_device = torch.device("cuda", wp.get_device(self.device).ordinal) \
            if self.device.startswith("cuda") else torch.device("cpu")
        self.torch_dtype = torch.float32 if config.dtype == "float32" else torch.float64
        self.k = build_kernels(config.dtype, self.K)
        self.p_vol = particle_volume if particle_volume is not None else (0.5 * config.dx) ** 3
        self.p_mass = self.p_vol * config.material.density
        # grid nodes lighter than this are treated as empty: 1e-6 (float32) / 1e-12 (float64) of a particle
        self.min_node_mass = self.p_mass * (1e-6 if config.dtype == "float32" else 1e-12)
        self._alloc()
        self.steps_taken = 0

    # ------------------------------------------------------------------ buffers
    def _tensor(self, *shape: int) -> torch.Tensor:
        return torch.zeros(*shape, dtype=self.torch_dtype, device=self.torch_device)

    def _wp(self, t: torch.Tensor, dtype) -> wp.array:
        return wp.from_torch(t, dtype=dtype, requires_grad=False)

    def _alloc(self) -> None:
        k, S, BN, BK = self.k, self.S, self.B * self.N, self.B * max(self.K, 1)
        cells = self.B * self.config.n_cells
        # torch-owned storage with Warp views; grads likewise, so both sides can read them
        self.t = {
            "x": self._tensor(S + 1, BN, 3), "v": self._tensor(S + 1, BN, 3),
            "C": self._tensor(S + 1, BN, 3, 3), "F": self._tensor(S + 1, BN, 3, 3),
            "grid_mv": self._tensor(S, cells, 3), "grid_m": self._tensor(S, cells),
            "grid_v": self._tensor(S, cells, 3),
            "tool_pos": self._tensor(S + 1, BK, 3), "tool_quat": self._tensor(S + 1, BK, 4),
        }
        self.t["tool_quat"][..., 3] = 1.0
        types = {"x": k.vec3, "v": k.vec3, "C": k.mat33, "F": k.mat33, "grid_mv": k.vec3, "grid_m": k.dtype,
                 "grid_v": k.vec3, "tool_pos": k.vec3, "tool_quat": k.quat}
        self.g = {name: torch.zeros_like(t) for name, t in self.t.items()}
        self.w = {}
        for name, t in self.t.items():
            arr = self._wp(t, types[name])
            arr.requires_grad = True
            arr.grad = self._wp(self.g[name], types[name])
            self.w[name] = arr
        specs = self.tools or [ToolSpec("sphere", (1e-3, 0, 0))]
        self.w_tool_shape = wp.array([s.shape_id for s in specs], dtype=wp.int32, device=self.device)
        self.w_tool_size = wp.array([s.size for s in specs], dtype=k.vec3, device=self.device)
        self.w_tool_friction = wp.array([s.friction for s in specs], dtype=k.dtype, device=self.device)
        self.w_tool_softness = wp.array([s.softness for s in specs], dtype=k.dtype, device=self.device)
        self.w_out_of_grid = wp.zeros(1, dtype=wp.int32, device=self.device)

    # ------------------------------------------------------------------ state
    def set_state(self, state: SimState) -> None:
        """Load a state: x, v (B,N,3), C, F (B,N,3,3)."""
        B, N = self.B, self.N
        for name, shape in (("x", (B, N, 3)), ("v", (B, N, 3)), ("C", (B, N, 3, 3)), ("F", (B, N, 3, 3))):
            value = getattr(state, name)
            if tuple(value.shape) != shape:
                raise SimConfigError(f"state.{name} must have shape {shape}, got {tuple(value.shape)}")
            if not torch.isfinite(value).all():
                raise SimConfigError(f"state.{name} contains NaN or inf")
            self.t[name][0].copy_(value.detach().reshape(B * N, *shape[2:]))

    def get_state(self) -> SimState:
        """A copy of the current state (slot 0 of the workspace)."""
        B, N = self.B, self.N
        return SimState(*(self.t[n][0].reshape(B, N, *self.t[n].shape[2:]).clone() for n in ("x", "v", "C", "F")))

    def _load_tools(self, pos: torch.Tensor, quat: torch.Tensor) -> None:
        S, B, K = self.S, self.B, self.K
        if K == 0:
            return
        if tuple(pos.shape) != (S + 1, B, K, 3) or tuple(quat.shape) != (S + 1, B, K, 4):
            raise SimConfigError(
                f"tool poses for one env step must have shapes {(S + 1, B, K, 3)} and {(S + 1, B, K, 4)}, "
                f"got {tuple(pos.shape)} and {tuple(quat.shape)}")
        if not (torch.isfinite(pos).all() and torch.isfinite(quat).all()):
            raise SimulationError(f"tool poses for env step {self.steps_taken} contain NaN or inf")
        self.t["tool_pos"].copy_(pos.detach().reshape(S + 1, B * K, 3))
        q = quat.detach().reshape(S + 1, B * K, 4)
        self.t["tool_quat"].copy_(q / q.norm(dim=-1, keepdim=True))

    # ------------------------------------------------------------------ stepping
    def _launch_substep(self, s: int) -> None:
        c, k, w = self.config, self.k, self.w
        nx, ny, nz = c.grid
        mat = c.material
        origin = k.vec3(*c.origin)
        dt, dx = k.dtype(c.dt), k.dtype(c.dx)
        wp.launch(k.p2g, dim=self.B * self.N, device=self.device,
                  inputs=[s, self.N, nx, ny, nz, w["x"], w["v"], w["C"], w["F"], w["grid_mv"], w["grid_m"],
                          origin, dx, dt, k.dtype(self.p_vol), k.dtype(self.p_mass),
                          k.dtype(mat.mu), k.dtype(mat.lam), k.dtype(min(mat.yield_stress, 1e30)),
                          self.w_out_of_grid])
        wp.launch(k.grid_update, dim=self.B * c.n_cells, device=self.device,
                  inputs=[s, nx, ny, nz, c.bound, w["grid_mv"], w["grid_m"], w["grid_v"],
                          w["tool_pos"], w["tool_quat"], self.w_tool_shape, self.w_tool_size,
                          self.w_tool_friction, self.w_tool_softness, origin, dx, dt,
                          k.vec3(*c.gravity), k.dtype(c.floor_friction), k.dtype(self.min_node_mass)])
        wp.launch(k.g2p, dim=self.B * self.N, device=self.device,
                  inputs=[s, self.N, nx, ny, nz, w["x"], w["v"], w["C"], w["grid_v"], origin, dx, dt])

    def _run_segment(self, tape: wp.Tape | None = None) -> None:
        """Run S substeps from slot 0 to slot S (recorded on ``tape`` when given)."""
        self.t["grid_mv"].zero_()
        self.t["grid_m"].zero_()
        self.w_out_of_grid.zero_()
        if tape is None:
            for s in range(self.S):
                self._launch_substep(s)
        else:
            with tape:
                for s in range(self.S):
                    self._launch_substep(s)

    def _check(self, step: int) -> None:
        if self.device.startswith("cuda"):
            wp.synchronize_device(self.device)
        bad = int(self.w_out_of_grid.numpy()[0])
        if bad:
            p = bad - 1
            raise SimulationError(
                f"particle {p % self.N} of scene {p // self.N} left the simulation grid during env step {step} "
                f"(domain {self.config.origin} to {self.config.domain_high}); the step was too violent "
                "or the particles start outside the domain")
        end = self.t["x"][self.S]
        if not torch.isfinite(end).all() or not torch.isfinite(self.t["v"][self.S]).all():
            idx = int((~torch.isfinite(end).all(-1)).nonzero()[0, 0]) if not torch.isfinite(end).all() else -1
            raise SimulationError(
                f"simulation diverged at env step {step}: particle positions/velocities became NaN or inf "
                f"(first bad particle {idx}, scene {idx // self.N if idx >= 0 else '?'}); lower dt or the "
                "tool speed, or check the material parameters")

    def _roll_over(self) -> None:
        for n in ("x", "v", "C", "F"):
            self.t[n][0].copy_(self.t[n][self.S])

    def step(self, tool_pos: torch.Tensor | None = None, tool_quat: torch.Tensor | None = None) -> None:
        """Advance one env step (S substeps) without gradients.

        tool_pos (S+1,B,K,3), tool_quat (S+1,B,K,4) xyzw: tool poses at every substep boundary of the step.
        Raises SimulationError if the step diverges or particles leave the grid.
        """
        if self.K:
            self._load_tools(tool_pos, tool_quat)
        self._run_segment()
        self._check(self.steps_taken)
        self._roll_over()
        self.steps_taken += 1

    def positions(self) -> torch.Tensor:
        """Current particle positions (B,N,3), a copy."""
        return self.t["x"][0].reshape(self.B, self.N, 3).clone()

    def memory_bytes(self) -> int:
        """Bytes held by the segment workspace and its gradient buffers."""
        return sum(t.numel() * t.element_size() for t in self.t.values()) * 2

    def grid_positions(self) -> np.ndarray:
        """World positions of the grid nodes (nx,ny,nz,3)."""
        c = self.config
        idx = np.stack(np.meshgrid(*[np.arange(n) for n in c.grid], indexing="ij"), -1)
        return np.asarray(c.origin) + idx * c.dx
