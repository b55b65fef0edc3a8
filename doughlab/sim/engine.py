"""`MPMSim`: B batched MLS-MPM scenes with rigid tools, stepped one environment step at a time.

One environment step = ``config.substeps`` substeps = one *segment*. A segment runs in a
:class:`~doughlab.sim.workspace.Workspace` holding a slot per substep for the particle state (x, v, C, F:
S+1 slots) and the grid (S slots), so the segment's adjoint kernels can be replayed exactly. Across
segments only the boundary state is kept, which is what makes the episode gradient
(:mod:`doughlab.sim.autograd`) checkpointed. The segment operations are public: ``load_tool_poses``,
``run_segment``, ``check_segment``, ``segment_end``, ``roll_over`` and ``backward_segment``; ``step`` is
the first four in a row. ``use_workspace`` runs the next segments in a further workspace, which is how an
episode's segments are kept for its backward pass (:mod:`doughlab.sim.autograd`).

Shapes: B scenes, N particles per scene, K tools per scene, S substeps per env step.
"""

from __future__ import annotations

import time

import numpy as np
import torch
import warp as wp

from doughlab.sim.adjoints import build_adjoint_kernels
from doughlab.sim.config import SimConfig, SimConfigError, ToolSpec
from doughlab.sim.kernels import build_kernels
from doughlab.sim.state import STATE_FIELDS, SimState, SimulationError
from doughlab.sim.workspace import GridSlots, ParticleSlots, StressSlots, ToolSlots, Workspace

wp.config.log_level = wp.LOG_WARNING  # no banner or module-load lines; warnings still print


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
        self.kernels = build_kernels(config.dtype, self.K, config.svd)
        self.hand_adjoints = build_adjoint_kernels(config.dtype, self.K, config.svd) \
            if config.adjoint == "hand" else None
        self.p_vol = particle_volume if particle_volume is not None else (0.5 * config.dx) ** 3
        self.p_mass = self.p_vol * config.material.density
        # grid nodes lighter than this are treated as empty: 1e-6 (float32) / 1e-12 (float64) of a particle
        self.min_node_mass = self.p_mass * (1e-6 if config.dtype == "float32" else 1e-12)
        self._alloc()
        self._params()
        self.steps_taken = 0
        #: segments run so far (:meth:`run_segment` calls): lets a caller tell whether the workspace still holds
        #: the segment it ran last
        self.segments_run = 0
        #: episodes run with kept segments (``simulate(..., keep_segments=True)``), each in workspaces 1 … T
        self.kept_passes = 0

    # ------------------------------------------------------------------ buffers
    def _new_workspace(self) -> Workspace:
        S, BN, BK, cells = self.S, self.B * self.N, self.B * max(self.K, 1), self.B * self.config.n_cells
        zeros = lambda *shape: torch.zeros(*shape, dtype=self.torch_dtype, device=self.torch_device)  # noqa: E731
        ws = Workspace(
            ParticleSlots(x=zeros(S + 1, BN, 3), v=zeros(S + 1, BN, 3), C=zeros(S + 1, BN, 3, 3),
                          F=zeros(S + 1, BN, 3, 3)),
            StressSlots(affine=zeros(S, BN, 3, 3), U=zeros(S, BN, 3, 3), sigma=zeros(S, BN, 3), V=zeros(S, BN, 3, 3)),
            GridSlots(mv=zeros(S, cells, 3), m=zeros(S, cells), v=zeros(S, cells, 3)),
            ToolSlots(pos=zeros(S + 1, BK, 3), quat=zeros(S + 1, BK, 4)))
        ws.tools.quat[..., 3] = 1.0
        return ws

    def _alloc(self) -> None:
        k = self.kernels
        #: values of the segment's buffers (torch-owned; the kernels see Warp views of them)
        self.workspace = self._new_workspace()
        #: adjoints of the same buffers, filled by :meth:`backward_segment`. The hand-written adjoints read the
        #: stored SVD but never differentiate it, so with them its three adjoints are empty (0 slots), and they keep
        #: the grid's adjoints, which live within one substep's backward pass, in one slot (adjoints.py)
        hand = self.config.adjoint == "hand"
        no_adjoint = {"stress.U", "stress.sigma", "stress.V"} if hand else set()
        one_slot = {"grid.mv", "grid.m", "grid.v"} if hand else set()
        self.adjoint = self.workspace.map(
            lambda name, t: t.new_zeros((0 if name in no_adjoint else 1, *t.shape[1:]))
            if name in no_adjoint | one_slot else torch.zeros_like(t))
        types = {"particles.x": k.vec3, "particles.v": k.vec3, "particles.C": k.mat33, "particles.F": k.mat33,
                 "stress.affine": k.mat33, "stress.U": k.mat33, "stress.sigma": k.vec3, "stress.V": k.mat33,
                 "grid.mv": k.vec3, "grid.m": k.dtype, "grid.v": k.vec3, "tools.pos": k.vec3,
                 "tools.quat": k.quat}
        #: Warp views of :attr:`adjoint` (None for an empty buffer), what the hand-written adjoints are given
        self._adjoint_arrays = self.adjoint.map(
            lambda name, t: wp.from_torch(t, dtype=types[name], requires_grad=False) if t.numel() else None)
        grads = dict(self._adjoint_arrays.buffers())

        def view(name: str, t: torch.Tensor) -> wp.array:
            arr = wp.from_torch(t, dtype=types[name], requires_grad=False)
            if name not in no_adjoint | one_slot:  # the slot-for-slot adjoints Warp's generated kernels use
                arr.requires_grad = True
                arr.grad = grads[name]
            return arr

        self._view = view
        self._arrays = self.workspace.map(view)
        #: every workspace with its Warp views and recorded launches (None until its first segment); 0 is the
        #: simulator's own, the others are made by :meth:`use_workspace`
        self._bank = [[self.workspace, self._arrays, None]]
        self._active = 0
        self._out_of_grid = wp.zeros(1, dtype=wp.int32, device=self.device)

    @property
    def workspaces_held(self) -> int:
        """Workspaces held beside the simulator's own (made by :meth:`use_workspace`, kept for its lifetime)."""
        return len(self._bank) - 1

    def use_workspace(self, i: int) -> None:
        """Run the next segments in workspace ``i``: 0 is the simulator's own, 1, 2, … further ones, allocated on
        first use and kept (kept segments: episode step t runs in workspace t + 1, so its backward pass finds every
        segment as the forward pass left it). The state does not move with it: :meth:`roll_over` with ``into``."""
        if i < 0:
            raise ValueError(f"workspace index must be ≥ 0, got {i}")
        while len(self._bank) <= i:
            ws = self._new_workspace()
            self._bank.append([ws, ws.map(self._view), None])
        self.workspace, self._arrays, _ = self._bank[i]
        self._active = i

    def _params(self) -> None:
        c, k = self.config, self.kernels
        mat = c.material
        self._grid_params = k.GridParams()
        self._grid_params.nx, self._grid_params.ny, self._grid_params.nz = c.grid
        self._grid_params.n_per_scene = self.N
        self._grid_params.origin = k.vec3(*c.origin)
        self._grid_params.dx, self._grid_params.dt = k.dtype(c.dx), k.dtype(c.dt)
        self._material_params = k.MaterialParams()
        self._material_params.p_vol, self._material_params.p_mass = k.dtype(self.p_vol), k.dtype(self.p_mass)
        self._material_params.mu, self._material_params.lam = k.dtype(mat.mu), k.dtype(mat.lam)
        self._material_params.yield_stress = k.dtype(min(mat.yield_stress, 1e30))
        self._boundary_params = k.BoundaryParams()
        self._boundary_params.bound = c.bound
        self._boundary_params.gravity = k.vec3(*c.gravity)
        self._boundary_params.floor_friction = k.dtype(c.floor_friction)
        self._boundary_params.min_mass = k.dtype(self.min_node_mass)
        specs = self.tools or [ToolSpec("sphere", (1e-3, 0, 0))]
        self._tool_params = k.ToolParams()
        self._tool_params.shape = wp.array([s.shape_id for s in specs], dtype=wp.int32, device=self.device)
        self._tool_params.size = wp.array([s.size for s in specs], dtype=k.vec3, device=self.device)
        self._tool_params.friction = wp.array([s.friction for s in specs], dtype=k.dtype, device=self.device)
        self._tool_params.softness = wp.array([s.softness for s in specs], dtype=k.dtype, device=self.device)

    # ------------------------------------------------------------------ state
    def set_state(self, state: SimState) -> None:
        """Load a state into the segment's start slot: x, v (B,N,3), C, F (B,N,3,3)."""
        B, N = self.B, self.N
        slots = self.workspace.particles
        for name, shape in (("x", (B, N, 3)), ("v", (B, N, 3)), ("C", (B, N, 3, 3)), ("F", (B, N, 3, 3))):
            value = getattr(state, name)
            if tuple(value.shape) != shape:
                raise SimConfigError(f"state.{name} must have shape {shape}, got {tuple(value.shape)}")
            if not torch.isfinite(value).all():
                raise SimConfigError(f"state.{name} contains NaN or inf")
            getattr(slots, name)[0].copy_(value.detach().reshape(B * N, *shape[2:]))

    def _slot_state(self, buffers: ParticleSlots, slot: int) -> SimState:
        B, N = self.B, self.N
        return SimState(*(getattr(buffers, n)[slot].reshape(B, N, *getattr(buffers, n).shape[2:]).clone()
                          for n in STATE_FIELDS))

    def get_state(self) -> SimState:
        """A copy of the current state (the segment's start slot), shapes as :meth:`set_state`."""
        return self._slot_state(self.workspace.particles, 0)

    def segment_end(self) -> SimState:
        """A copy of the state at the end of the last :meth:`run_segment` (slot S)."""
        return self._slot_state(self.workspace.particles, self.S)

    # ------------------------------------------------------------------ one segment (= one env step)
    def load_tool_poses(self, pos: torch.Tensor, quat: torch.Tensor) -> None:
        """Tool poses at the S+1 substep boundaries of the next segment: pos (S+1,B,K,3), quat (S+1,B,K,4) xyzw.

        Quaternions are normalised here. Raises SimConfigError on wrong shapes, SimulationError on NaN.
        """
        S, B, K = self.S, self.B, self.K
        if K == 0:
            return
        if tuple(pos.shape) != (S + 1, B, K, 3) or tuple(quat.shape) != (S + 1, B, K, 4):
            raise SimConfigError(
                f"tool poses for one env step must have shapes {(S + 1, B, K, 3)} and {(S + 1, B, K, 4)}, "
                f"got {tuple(pos.shape)} and {tuple(quat.shape)}")
        if not (torch.isfinite(pos).all() and torch.isfinite(quat).all()):
            raise SimulationError(f"tool poses for env step {self.steps_taken} contain NaN or inf")
        tools = self.workspace.tools
        tools.pos.copy_(pos.detach().reshape(S + 1, B * K, 3))
        q = quat.detach().reshape(S + 1, B * K, 4)
        tools.quat.copy_(q / q.norm(dim=-1, keepdim=True))

    def _launches(self, s: int) -> list[tuple[str, object, int, list, tuple | None]]:
        """Substep ``s``'s kernels in order: (timing name, kernel, threads, inputs, hand adjoint or None).

        A hand adjoint is (kernel, inputs) launched in place of Warp's generated adjoint of that kernel.
        """
        k, a, h = self.kernels, self._arrays, self.hand_adjoints
        p, st, g, t = a.particles, a.stress, a.grid, a.tools
        d = self._adjoint_arrays
        dp, dst, dg, dtool = d.particles, d.stress, d.grid, d.tools
        BN, gp, mp, bp, tp = self.B * self.N, self._grid_params, self._material_params, self._boundary_params, \
            self._tool_params
        return [
            ("stress", k.p2g_stress, BN, [s, gp, mp, p.C, p.F, st.affine, st.U, st.sigma, st.V],
             h and (h.stress, [s, gp, mp, p.C, p.F, st.U, st.sigma, st.V, dp.F, dst.affine, dp.C])),
            ("p2g", k.p2g, BN, [s, gp, mp, p.x, p.v, st.affine, g.mv, g.m, self._out_of_grid],
             h and (h.p2g, [s, gp, mp, p.x, p.v, st.affine, dg.mv, dg.m, dp.x, dp.v, dst.affine])),
            ("grid", k.grid_update, self.B * self.config.n_cells, [s, gp, bp, tp, g.mv, g.m, g.v, t.pos, t.quat],
             h and (h.grid, [s, gp, bp, tp, g.mv, g.m, t.pos, t.quat, dg.v, dg.mv, dg.m, dtool.pos, dtool.quat])),
            ("g2p", k.g2p, BN, [s, gp, p.x, p.v, p.C, g.v],
             h and (h.g2p, [s, gp, p.x, g.v, dp.x, dp.v, dp.C, dg.v])),
        ]

    @staticmethod
    def _adjoint_of(value):
        # what wp.Tape passes as the adjoint of a kernel argument: the array's grad, a zero struct, a zero scalar
        if isinstance(value, wp.array):
            return value.grad
        if hasattr(value, "_cls"):  # a @wp.struct instance
            return value._cls()
        return type(value)()

    def _commands(self) -> tuple[list, list]:
        """Per substep, the recorded forward and adjoint launches (name, wp.Launch) of its kernels (active workspace).

        The buffers never move (they are only written in place), so each launch is packed once and replayed:
        ``wp.launch`` packs its arguments anew on every call, ~10× the cost of replaying a ``wp.Launch``.
        """
        entry = self._bank[self._active]
        if entry[2] is None:
            fwd, adj = [], []
            for s in range(self.S):
                launches = self._launches(s)
                fwd.append([(name, wp.launch(kernel, dim=dim, inputs=inputs, device=self.device, record_cmd=True))
                            for name, kernel, dim, inputs, _ in launches])
                adj.append([(name, wp.launch(hand[0], dim=dim, inputs=hand[1], device=self.device, record_cmd=True)
                             if hand else
                             wp.launch(kernel, dim=dim, inputs=inputs, adj_inputs=[self._adjoint_of(v) for v in inputs],
                                       adjoint=True, device=self.device, record_cmd=True))
                            for name, kernel, dim, inputs, hand in launches])
            entry[2] = (fwd, adj)
        return entry[2]

    def _clock(self) -> float:
        # CPU seconds of this thread on the CPU device (Warp runs CPU kernels in the calling thread), so a
        # phase split stays meaningful on a loaded machine; wall seconds on CUDA
        return time.perf_counter() if self.device.startswith("cuda") else time.thread_time()

    def _replay(self, cmds: list, timings: dict[str, float] | None) -> None:
        for name, cmd in cmds:
            t0 = self._clock() if timings is not None else 0.0
            cmd.launch()
            if timings is not None:
                if self.device.startswith("cuda"):
                    wp.synchronize_device(self.device)
                timings[name] = timings.get(name, 0.0) + self._clock() - t0

    def run_segment(self, timings: dict[str, float] | None = None) -> None:
        """Run S substeps from slot 0 to slot S with the loaded tool poses.

        Every substep keeps its own slots, so :meth:`backward_segment` can replay the adjoints afterwards.
        timings: when given, seconds are added to its keys ``clear`` (zeroing the grid), ``stress``, ``p2g``,
        ``grid`` and ``g2p`` (the four kernels, summed over the substeps): CPU seconds of the calling thread on the
        CPU device (robust to other processes' load), wall seconds on CUDA.
        """
        t0 = self._clock()
        self.workspace.grid.mv.zero_()
        self.workspace.grid.m.zero_()
        self._out_of_grid.zero_()
        if timings is not None:
            timings["clear"] = timings.get("clear", 0.0) + self._clock() - t0
        fwd, _ = self._commands()
        for s in range(self.S):
            self._replay(fwd[s], timings)
        self.segments_run += 1

    def check_segment(self, step: int) -> None:
        """Raise SimulationError if the last segment (env step ``step``) diverged or lost a particle."""
        if self.device.startswith("cuda"):
            wp.synchronize_device(self.device)
        bad = int(self._out_of_grid.numpy()[0])
        if bad:
            p = bad - 1
            raise SimulationError(
                f"particle {p % self.N} of scene {p // self.N} left the simulation grid during env step {step} "
                f"(domain {self.config.origin} to {self.config.domain_high}); the step was too violent "
                "or the particles start outside the domain")
        end = self.workspace.particles.x[self.S]
        if not torch.isfinite(end).all() or not torch.isfinite(self.workspace.particles.v[self.S]).all():
            idx = int((~torch.isfinite(end).all(-1)).nonzero()[0, 0]) if not torch.isfinite(end).all() else -1
            raise SimulationError(
                f"simulation diverged at env step {step}: particle positions/velocities became NaN or inf "
                f"(first bad particle {idx}, scene {idx // self.N if idx >= 0 else '?'}); lower dt or the "
                "tool speed, or check the material parameters")

    def roll_over(self, into: int | None = None) -> None:
        """Make the segment's end state (slot S) the start state (slot 0) of the next one, in workspace ``into``
        (:meth:`use_workspace`; None: this one)."""
        end = self.workspace.particles
        if into is not None:
            self.use_workspace(into)
        for n in STATE_FIELDS:
            getattr(self.workspace.particles, n)[0].copy_(getattr(end, n)[self.S])

    def backward_segment(self, end_adjoint: SimState,
                         timings: dict[str, float] | None = None) -> tuple[SimState, torch.Tensor, torch.Tensor]:
        """Replay the adjoints of the segment last run by :meth:`run_segment`, substeps in reverse.

        end_adjoint: d loss / d (x, v, C, F) at the segment's end (shapes as :meth:`set_state`). Returns
        d loss / d the start state (a SimState of copies) and / d the tool poses, (S+1,B,K,3) and
        (S+1,B,K,4) (views of :attr:`adjoint`, valid until the next call). The same adjoint kernels in the
        same order as a ``wp.Tape`` over the segment would launch (the hand-written ones of
        :mod:`doughlab.sim.adjoints` in place of Warp's for ``SimConfig(adjoint="hand")``). timings: seconds per
        kernel's adjoint, as in :meth:`run_segment`.
        """
        B, N, K, S = self.B, self.N, self.K, self.S
        # Warp's adjoints accumulate into every buffer; the hand-written ones assign all but these (adjoints.py)
        accumulated = ("grid.v", "tools.pos", "tools.quat") if self.hand_adjoints else None
        for name, g in self.adjoint.buffers():
            if accumulated is None or name in accumulated:
                g.zero_()
        for n in STATE_FIELDS:
            value = getattr(end_adjoint, n)
            getattr(self.adjoint.particles, n)[S].copy_(value.reshape(B * N, *value.shape[2:]))
        _, adj = self._commands()
        for s in reversed(range(S)):
            self._replay(list(reversed(adj[s])), timings)
        if self.device.startswith("cuda"):
            wp.synchronize_device(self.device)
        tools = self.adjoint.tools
        return (self._slot_state(self.adjoint.particles, 0), tools.pos.reshape(S + 1, B, max(K, 1), 3),
                tools.quat.reshape(S + 1, B, max(K, 1), 4))

    def step(self, tool_pos: torch.Tensor | None = None, tool_quat: torch.Tensor | None = None) -> None:
        """Advance one env step (S substeps) without gradients.

        tool_pos (S+1,B,K,3), tool_quat (S+1,B,K,4) xyzw: tool poses at every substep boundary of the step.
        Raises SimulationError if the step diverges or particles leave the grid.
        """
        if self.K:
            self.load_tool_poses(tool_pos, tool_quat)
        self.run_segment()
        self.check_segment(self.steps_taken)
        self.roll_over()
        self.steps_taken += 1

    def positions(self) -> torch.Tensor:
        """Current particle positions (B,N,3), a copy."""
        return self.workspace.particles.x[0].reshape(self.B, self.N, 3).clone()

    def memory_bytes(self) -> int:
        """Bytes held by the segment workspaces (:attr:`workspaces_held` + 1) and their gradient buffers."""
        spaces = [entry[0] for entry in self._bank] + [self.adjoint]
        return sum(t.numel() * t.element_size() for ws in spaces for _, t in ws.buffers())

    def grid_positions(self) -> np.ndarray:
        """World positions of the grid nodes (nx,ny,nz,3)."""
        c = self.config
        idx = np.stack(np.meshgrid(*[np.arange(n) for n in c.grid], indexing="ij"), -1)
        return np.asarray(c.origin) + idx * c.dx
