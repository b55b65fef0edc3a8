"""A whole episode as a `torch.autograd.Function`, with checkpointed reverse mode.

Forward runs T env steps and keeps only the T+1 boundary states. Backward walks the segments in
reverse: reload boundary state t, re-run its S substeps (refilling the segment's per-substep slots),
seed the adjoint of the segment's end state with (gradient from the loss at t+1) + (adjoint handed back
by segment t+1), replay the segment's adjoint kernels (`MPMSim.backward_segment`), and hand the start
state's adjoint to segment t−1. The last segment is not re-run: the forward pass left its slots in the
workspace (all but the start state, which the boundary copy restores), unless the simulator ran a segment
since. So a gradient costs two forward passes less one segment, plus the adjoint kernels. Memory is
O(T·N) for the boundaries plus one segment's workspace, not O(T·S·(N + cells)).
"""

from __future__ import annotations

import torch

from doughlab.sim.engine import MPMSim, SimState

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


class _Episode(torch.autograd.Function):
    @staticmethod
    def forward(ctx, sim: MPMSim, x0, v0, C0, F0, tool_pos, tool_quat):  # noqa: D401
        S = sim.S
        T = (tool_pos.shape[0] - 1) // S
        sim.set_state(SimState(x0, v0, C0, F0))
        bounds = _store(None, 0, T, sim.get_state())  # (T+1, B, N, ...)
        for t in range(T):
            if sim.K:
                sim.load_tool_poses(tool_pos[t * S:(t + 1) * S + 1], tool_quat[t * S:(t + 1) * S + 1])
            sim.run_segment()
            sim.check_segment(t)
            _store(bounds, t + 1, T, sim.segment_end())
            sim.roll_over()
        sim.steps_taken = T
        ctx.sim, ctx.T, ctx.last_run = sim, T, sim.segments_run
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
        for t in reversed(range(T)):
            sim.set_state(_at(ctx.bounds, t))  # the last segment's start slot, overwritten by roll_over
            if t < T - 1 or sim.segments_run != ctx.last_run:
                # replay segment t; the last one is still in the workspace unless the sim ran since the forward
                if sim.K:
                    sim.load_tool_poses(tool_pos[t * S:(t + 1) * S + 1], tool_quat[t * S:(t + 1) * S + 1])
                sim.run_segment()
            adj, dpos, dquat = sim.backward_segment(SimState(adj.x + grad_xs[t + 1], adj.v, adj.C, adj.F))
            if sim.K:
                g_pos[t * S:(t + 1) * S + 1] += dpos
                g_quat[t * S:(t + 1) * S + 1] += dquat
        sim.set_state(_at(ctx.bounds, T))  # the replays left the first segment's start there; a later step continues
        return (None, adj.x + grad_xs[0], adj.v, adj.C, adj.F, g_pos, g_quat)


def simulate(sim: MPMSim, state0: SimState, tool_pos: torch.Tensor, tool_quat: torch.Tensor) -> torch.Tensor:
    """Differentiable episode: positions at every env-step boundary.

    state0: initial state (tensors may require grad). tool_pos (T·S+1,B,K,3) and tool_quat
    (T·S+1,B,K,4, xyzw, normalised here) are the tools' poses at every substep boundary.
    Returns x (T+1,B,N,3); after the call, and again after the backward pass, ``sim`` holds the final state.
    """
    if (tool_pos.shape[0] - 1) % sim.S:
        raise ValueError(f"tool poses must cover T·S+1 substep boundaries with S = {sim.S}, got {tool_pos.shape[0]}")
    quat = tool_quat / tool_quat.norm(dim=-1, keepdim=True) if sim.K else tool_quat
    return _Episode.apply(sim, state0.x, state0.v, state0.C, state0.F, tool_pos, quat)
