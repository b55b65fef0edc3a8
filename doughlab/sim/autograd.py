"""A whole episode as a `torch.autograd.Function`, with checkpointed reverse mode.

Forward runs T env steps and keeps only the T+1 boundary states. Backward walks the segments in
reverse: reload boundary state t, re-run its S substeps (refilling the segment's per-substep slots),
seed the adjoint of the segment's end state with (gradient from the loss at t+1) + (adjoint handed back
by segment t+1), replay the segment's adjoint kernels (`MPMSim.backward_segment`), and hand the start
state's adjoint to segment t−1. The last segment is not re-run: the forward pass left its slots in the
workspace (all but the start state, which the boundary copy restores), unless the simulator ran a segment
since. So a gradient costs two forward passes less one segment, plus the adjoint kernels. Memory is
O(T·N) for the boundaries plus one segment's workspace, not O(T·S·(N + cells)).

Memory for speed (``keep_segments``): the forward pass also copies every segment's workspace into a
:class:`SegmentStore` (T copies, reused from one pass to the next), and the backward pass copies them back
instead of re-running the substeps: a gradient is then one forward pass plus the adjoint kernels, and the
same numbers to the bit (the replay recomputes exactly what the copy holds). By default (``None``) segments
are kept when T copies fit :func:`segment_memory_budget`: ``DOUGHLAB_SEGMENT_MEMORY_MB`` (default 2,048 MB;
0 never keeps them), and never more than a quarter of the memory available.
"""

from __future__ import annotations

import os

import torch

from doughlab.machine import available_memory
from doughlab.sim.config import SimConfigError
from doughlab.sim.engine import MPMSim, SimState
from doughlab.sim.workspace import Workspace

_STATE = ("x", "v", "C", "F")


def _store(bounds: SimState | None, t: int, T: int, state: SimState) -> SimState:
    """Write ``state`` into slot t of the (T+1, ...) boundary stack, allocating it on the first call (one copy of
    the boundaries, not a list of them and then its stack)."""
    if bounds is None:
        bounds = SimState(*(getattr(state, n).new_empty((T + 1, *getattr(state, n).shape)) for n in _STATE))
    for n in _STATE:
        getattr(bounds, n)[t].copy_(getattr(state, n))
    return bounds


def _at(states: SimState, t: int) -> SimState:
    return SimState(*(getattr(states, n)[t] for n in _STATE))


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


class SegmentStore:
    """Copies of a simulator's segment workspace (its value buffers), one per env step, allocated on first use
    and reused; ``generation`` counts the passes that wrote it, so a backward pass can tell that a later
    forward pass overwrote its copies."""

    def __init__(self) -> None:
        self.copies: list[Workspace] = []
        self.generation = 0

    @staticmethod
    def bytes_per_segment(sim: MPMSim) -> int:
        return sum(b.numel() * b.element_size() for _, b in sim.workspace.buffers())

    def save(self, sim: MPMSim, t: int) -> None:
        while len(self.copies) <= t:
            self.copies.append(sim.workspace.map(lambda _, b: torch.empty_like(b)))
        for (_, dst), (_, src) in zip(self.copies[t].buffers(), sim.workspace.buffers(), strict=True):
            dst.copy_(src)

    def restore(self, sim: MPMSim, t: int) -> None:
        for (_, dst), (_, src) in zip(sim.workspace.buffers(), self.copies[t].buffers(), strict=True):
            dst.copy_(src)


def keeps_segments(sim: MPMSim, T: int, budget: int | None = None) -> bool:
    """Whether T kept segments of ``sim`` fit ``budget`` bytes (default :func:`segment_memory_budget`). Copies the
    simulator already holds count as fitting (their memory is spent, and they no longer show as available)."""
    budget = segment_memory_budget() if budget is None else budget
    held = len(sim.segment_store.copies) if sim.segment_store is not None else 0
    return budget > 0 and (T * SegmentStore.bytes_per_segment(sim) <= budget or T <= held)


class _Episode(torch.autograd.Function):
    @staticmethod
    def forward(ctx, sim: MPMSim, keep: bool, x0, v0, C0, F0, tool_pos, tool_quat):  # noqa: D401
        S = sim.S
        T = (tool_pos.shape[0] - 1) // S
        store = None
        if keep:
            store = sim.segment_store = sim.segment_store or SegmentStore()
            store.generation += 1
        sim.set_state(SimState(x0, v0, C0, F0))
        bounds = _store(None, 0, T, sim.get_state())  # (T+1, B, N, ...)
        for t in range(T):
            if sim.K:
                sim.load_tool_poses(tool_pos[t * S:(t + 1) * S + 1], tool_quat[t * S:(t + 1) * S + 1])
            sim.run_segment()
            sim.check_segment(t)
            if store is not None:
                store.save(sim, t)
            _store(bounds, t + 1, T, sim.segment_end())
            sim.roll_over()
        sim.steps_taken = T
        ctx.sim, ctx.T, ctx.last_run = sim, T, sim.segments_run
        ctx.store, ctx.generation = store, store.generation if store is not None else 0
        ctx.bounds = bounds
        ctx.save_for_backward(tool_pos, tool_quat)
        return ctx.bounds.x.clone()

    @staticmethod
    def backward(ctx, grad_xs):
        sim: MPMSim = ctx.sim
        tool_pos, tool_quat = ctx.saved_tensors
        S, T = sim.S, ctx.T
        adj = SimState(*(torch.zeros_like(getattr(ctx.bounds, n)[0]) for n in _STATE))
        g_pos = torch.zeros_like(tool_pos)
        g_quat = torch.zeros_like(tool_quat)
        kept = ctx.store is not None and ctx.store.generation == ctx.generation
        for t in reversed(range(T)):
            if t == T - 1 and sim.segments_run == ctx.last_run:
                # the last segment is still in the workspace, but for its start slot, overwritten by roll_over
                sim.set_state(_at(ctx.bounds, t))
            elif kept:
                ctx.store.restore(sim, t)  # the segment's slots as its forward pass left them
            else:  # replay segment t from its boundary state
                sim.set_state(_at(ctx.bounds, t))
                if sim.K:
                    sim.load_tool_poses(tool_pos[t * S:(t + 1) * S + 1], tool_quat[t * S:(t + 1) * S + 1])
                sim.run_segment()
            adj, dpos, dquat = sim.backward_segment(SimState(adj.x + grad_xs[t + 1], adj.v, adj.C, adj.F))
            if sim.K:
                g_pos[t * S:(t + 1) * S + 1] += dpos
                g_quat[t * S:(t + 1) * S + 1] += dquat
        sim.set_state(_at(ctx.bounds, T))  # the replays left the first segment's start there; a later step continues
        return (None, None, adj.x + grad_xs[0], adj.v, adj.C, adj.F, g_pos, g_quat)


def simulate(sim: MPMSim, state0: SimState, tool_pos: torch.Tensor, tool_quat: torch.Tensor,
             keep_segments: bool | None = None) -> torch.Tensor:
    """Differentiable episode: positions at every env-step boundary.

    state0: initial state (tensors may require grad). tool_pos (T·S+1,B,K,3) and tool_quat
    (T·S+1,B,K,4, xyzw, normalised here) are the tools' poses at every substep boundary. keep_segments:
    copy every segment's workspace for the backward pass instead of re-running it (module docstring); None:
    when the copies fit :func:`segment_memory_budget` and a gradient is wanted.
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
