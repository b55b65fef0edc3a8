"""A whole episode as a `torch.autograd.Function`, with checkpointed reverse mode.

Forward runs T env steps without a tape and keeps only the T+1 boundary states. Backward walks the
segments in reverse: reload boundary state t, re-run its S substeps under a fresh `wp.Tape`, seed the
adjoint of the segment's end state with (gradient from the loss at t+1) + (adjoint handed back by
segment t+1), replay the tape, and hand the start state's adjoint to segment t−1. Memory is
O(T·N) for the boundaries plus one segment's workspace, not O(T·S·(N + cells)).
"""

from __future__ import annotations

import torch
import warp as wp

from doughlab.sim.engine import MPMSim, SimState

_STATE = ("x", "v", "C", "F")


class _Episode(torch.autograd.Function):
    @staticmethod
    def forward(ctx, sim: MPMSim, x0, v0, C0, F0, tool_pos, tool_quat):  # noqa: D401
        S, B, N = sim.S, sim.B, sim.N
        T = (tool_pos.shape[0] - 1) // S
        sim.set_state(SimState(x0, v0, C0, F0))
        bounds = {n: [sim.t[n][0].clone()] for n in _STATE}
        for t in range(T):
            if sim.K:
                sim._load_tools(tool_pos[t * S:(t + 1) * S + 1], tool_quat[t * S:(t + 1) * S + 1])
            sim._run_segment()
            sim._check(t)
            for n in _STATE:
                bounds[n].append(sim.t[n][S].clone())
            sim._roll_over()
        sim.steps_taken = T
        ctx.sim, ctx.T = sim, T
        ctx.bounds = {n: torch.stack(v) for n, v in bounds.items()}
        ctx.save_for_backward(tool_pos, tool_quat)
        return ctx.bounds["x"].reshape(T + 1, B, N, 3).clone()

    @staticmethod
    def backward(ctx, grad_xs):
        sim: MPMSim = ctx.sim
        tool_pos, tool_quat = ctx.saved_tensors
        S, B, N, T = sim.S, sim.B, sim.N, ctx.T
        grad_xs = grad_xs.reshape(T + 1, B * N, 3)
        adj = {n: torch.zeros_like(ctx.bounds[n][0]) for n in _STATE}
        g_pos = torch.zeros_like(tool_pos)
        g_quat = torch.zeros_like(tool_quat)
        for t in reversed(range(T)):
            for n in _STATE:
                sim.t[n][0].copy_(ctx.bounds[n][t])
            if sim.K:
                sim._load_tools(tool_pos[t * S:(t + 1) * S + 1], tool_quat[t * S:(t + 1) * S + 1])
            tape = wp.Tape()
            sim._run_segment(tape)
            for g in sim.g.values():
                g.zero_()
            sim.g["x"][S].copy_(adj["x"] + grad_xs[t + 1])
            for n in ("v", "C", "F"):
                sim.g[n][S].copy_(adj[n])
            tape.backward()
            if sim.device.startswith("cuda"):
                wp.synchronize_device(sim.device)
            for n in _STATE:
                adj[n] = sim.g[n][0].clone()
            if sim.K:
                g_pos[t * S:(t + 1) * S + 1] += sim.g["tool_pos"].reshape(S + 1, B, sim.K, 3)
                g_quat[t * S:(t + 1) * S + 1] += sim.g["tool_quat"].reshape(S + 1, B, sim.K, 4)
            tape.reset()
        adj["x"] = adj["x"] + grad_xs[0]
        shapes = {"x": (B, N, 3), "v": (B, N, 3), "C": (B, N, 3, 3), "F": (B, N, 3, 3)}
        return (None, *(adj[n].reshape(shapes[n]) for n in _STATE), g_pos, g_quat)


def simulate(sim: MPMSim, state0: SimState, tool_pos: torch.Tensor, tool_quat: torch.Tensor) -> torch.Tensor:
    """Differentiable episode: positions at every env-step boundary.

    state0: initial state (tensors may require grad). tool_pos (T·S+1,B,K,3) and tool_quat
    (T·S+1,B,K,4, xyzw, normalised here) are the tools' poses at every substep boundary.
    Returns x (T+1,B,N,3); after the call ``sim`` holds the final state.
    """
    if (tool_pos.shape[0] - 1) % sim.S:
        raise ValueError(f"tool poses must cover T·S+1 substep boundaries with S = {sim.S}, got {tool_pos.shape[0]}")
    quat = tool_quat / tool_quat.norm(dim=-1, keepdim=True) if sim.K else tool_quat
    return _Episode.apply(sim, state0.x, state0.v, state0.C, state0.F, tool_pos, quat)
