"""A whole episode as a `torch.autograd.Function`, with checkpointed reverse mode.

Forward runs T env steps and keeps only the T+1 boundary states. Backward walks the segments in
reverse: reload boundary state t, re-run its S substeps (refilling the segment's per-substep slots),
seed the adjoint of the segment's end state with (gradient from the loss at t+1) + (adjoint handed back
by segment t+1), replay the segment's adjoint kernels (`MPMSim.backward_segment`), and hand the start
state's adjoint to segment t−1. The last segment is not re-run: the forward pass left its slots in the
workspace (all but the start state, which the boundary copy restores), unless the simulator ran a segment
since. So a gradient costs two forward passes less one segment, plus the adjoint kernels. Memory is
O(T·N) for the boundaries plus one segment's workspace, not O(T·S·(N + cells)).

Memory for speed (``keep_segments``): the forward pass runs env step t in the simulator's workspace t + 1
(:meth:`MPMSim.use_workspace`: T more workspaces, allocated once and reused from one pass to the next), and the
backward pass replays each segment's adjoints in the workspace it ran in instead of re-running its substeps: a
gradient is then one forward pass plus the adjoint kernels, and the same numbers to the bit (a re-run recomputes
exactly what the kept workspace holds). By default (``None``) segments are kept when T workspaces fit
:func:`segment_memory_budget`: ``DOUGHLAB_SEGMENT_MEMORY_MB`` (default 2,048 MB; 0 never keeps them), and never
more than a quarter of the memory available.
"""

from __future__ import annotations

import os

import torch

from doughlab.machine import available_memory
from doughlab.sim.config import SimConfigError
from doughlab.sim.engine import MPMSim
from doughlab.sim.state import STATE_FIELDS, SimState


def _store(bounds: SimState | None, t: int, T: int, state: SimState) -> SimState:
    """Write ``state`` into slot t of the (T+1, ...) boundary stack, allocating it on the first call (one copy of
    the boundaries, not a list of them and then its stack)."""
    if bounds is None:
        bounds = SimState(*(getattr(state, n).new_empty((T + 1, *getattr(state, n).shape)) for n in STATE_FIELDS))
    for n in STATE_FIELDS:
        getattr(bounds, n)[t].copy_(getattr(state, n))
    return bounds


def _at(states: SimState, t: int) -> SimState:
    return SimState(*(getattr(states, n)[t] for n in STATE_FIELDS))


SEGMENT_MEMORY_MB = 2048
"""Default of ``DOUGHLAB_SEGMENT_MEMORY_MB``: the bytes (in MB) a simulator may spend on kept segments."""


def segment_memory_budget() -> int:
    """Bytes one simulator may spend on kept segments: ``DOUGHLAB_SEGMENT_MEMORY_MB`` (default
    :data:`SEGMENT_MEMORY_MB`), at most a quarter of the available memory (where the OS says)."""
    raw = os.environ.get("DOUGHLAB_SEGMENT_MEMORY_MB", str(SEGMENT_MEMORY_MB))
    try:
        mb = float(raw)
    except ValueError:
        raise SimConfigError(f"DOUGHLAB_SEGMENT_MEMORY_MB must be a number of megabytes, got {raw!r}") from None
    if not mb >= 0:
        raise SimConfigError(f"DOUGHLAB_SEGMENT_MEMORY_MB must be ≥ 0 (megabytes), got {raw!r}")
    budget = int(mb * 2**20)
    available = available_memory()
    return budget if available is None else min(budget, available // 4)


def segment_bytes(sim: MPMSim) -> int:
    """Bytes of one kept segment of ``sim``: one workspace's value buffers."""
    return sum(b.numel() * b.element_size() for _, b in sim.workspace.buffers())


def keeps_segments(sim: MPMSim, T: int, budget: int | None = None) -> bool:
    """Whether T kept segments of ``sim`` fit ``budget`` bytes (default :func:`segment_memory_budget`). Workspaces
    the simulator already holds count as fitting (their memory is spent, and they no longer show as available)."""
    budget = segment_memory_budget() if budget is None else budget
    return budget > 0 and (T * segment_bytes(sim) <= budget or T <= sim.workspaces_held)


class _Episode(torch.autograd.Function):
    @staticmethod
    def forward(ctx, sim: MPMSim, keep: bool, x0, v0, C0, F0, tool_pos, tool_quat):  # noqa: D401
        S = sim.S
        T = (tool_pos.shape[0] - 1) // S
        keep = keep and T > 0
        if keep:  # env step t runs in workspace t + 1; the end state goes back to the simulator's own
            sim.kept_passes += 1
            sim.use_workspace(1)
        try:
            sim.set_state(SimState(x0, v0, C0, F0))
            bounds = _store(None, 0, T, sim.get_state())  # (T+1, B, N, ...)
            for t in range(T):
                if sim.K:
                    sim.load_tool_poses(tool_pos[t * S:(t + 1) * S + 1], tool_quat[t * S:(t + 1) * S + 1])
                sim.run_segment()
                sim.check_segment(t)
                _store(bounds, t + 1, T, sim.segment_end())
                sim.roll_over(into=(t + 2 if t + 1 < T else 0) if keep else None)
        finally:
            if keep:
                sim.use_workspace(0)
        sim.steps_taken = T
        ctx.sim, ctx.T, ctx.last_run = sim, T, sim.segments_run
        ctx.pass_ = sim.kept_passes if keep else None
        ctx.bounds = bounds
        ctx.save_for_backward(tool_pos, tool_quat)
        return ctx.bounds.x.clone()

    @staticmethod
    def backward(ctx, grad_xs):
        sim: MPMSim = ctx.sim
        tool_pos, tool_quat = ctx.saved_tensors
        S, T = sim.S, ctx.T
        adj = SimState(*(torch.zeros_like(getattr(ctx.bounds, n)[0]) for n in STATE_FIELDS))
        g_pos = torch.zeros_like(tool_pos)
        g_quat = torch.zeros_like(tool_quat)
        kept = ctx.pass_ is not None and ctx.pass_ == sim.kept_passes  # no later kept pass overwrote them
        for t in reversed(range(T)):
            if kept:
                sim.use_workspace(t + 1)  # the segment's slots as its forward pass left them
            elif t == T - 1 and sim.segments_run == ctx.last_run:
                # the last segment is still in the workspace, but for its start slot, overwritten by roll_over
                sim.set_state(_at(ctx.bounds, t))
            else:  # replay segment t from its boundary state
                sim.set_state(_at(ctx.bounds, t))
                if sim.K:
                    sim.load_tool_poses(tool_pos[t * S:(t + 1) * S + 1], tool_quat[t * S:(t + 1) * S + 1])
                sim.run_segment()
            adj, dpos, dquat = sim.backward_segment(SimState(adj.x + grad_xs[t + 1], adj.v, adj.C, adj.F))
            if sim.K:
                g_pos[t * S:(t + 1) * S + 1] += dpos
                g_quat[t * S:(t + 1) * S + 1] += dquat
        sim.use_workspace(0)
        sim.set_state(_at(ctx.bounds, T))  # the replays left the first segment's start there; a later step continues
        return (None, None, adj.x + grad_xs[0], adj.v, adj.C, adj.F, g_pos, g_quat)


def simulate(sim: MPMSim, state0: SimState, tool_pos: torch.Tensor, tool_quat: torch.Tensor,
             keep_segments: bool | None = None) -> torch.Tensor:
    """Differentiable episode: positions at every env-step boundary.

    state0: initial state (tensors may require grad). tool_pos (T·S+1,B,K,3) and tool_quat
    (T·S+1,B,K,4, xyzw, normalised here) are the tools' poses at every substep boundary. keep_segments:
    keep every segment in a workspace of its own for the backward pass instead of re-running it (module
    docstring); None: when they fit :func:`segment_memory_budget` and a gradient is wanted.
    Returns x (T+1,B,N,3); after the call, and again after the backward pass, ``sim`` holds the final state.
    """
    if (tool_pos.shape[0] - 1) % sim.S:
        raise ValueError(f"tool poses must cover T·S+1 substep boundaries with S = {sim.S}, got {tool_pos.shape[0]}")
    quat = tool_quat / tool_quat.norm(dim=-1, keepdim=True) if sim.K else tool_quat
    T = (tool_pos.shape[0] - 1) // sim.S
    if keep_segments is None:
        wanted = torch.is_grad_enabled() and any(
            t.requires_grad for t in (state0.x, state0.v, state0.C, state0.F, tool_pos, tool_quat))
        keep_segments = wanted and keeps_segments(sim, T)
    return _Episode.apply(sim, bool(keep_segments), state0.x, state0.v, state0.C, state0.F, tool_pos, quat)
