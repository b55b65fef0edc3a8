"""Rigid-tool geometry and kinematics on the torch side (differentiable).

Quaternions are (x, y, z, w), Warp's order. The rolling pin is a horizontal capsule whose axis is the
local x axis; its *heading* (the rolling direction) is the local z axis. Yaw turns it about world y.
"""

from __future__ import annotations

import torch

from doughlab.sim.config import ToolSpec


def quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product of xyzw quaternions (...,4)."""
    ax, ay, az, aw = a.unbind(-1)
    bx, by, bz, bw = b.unbind(-1)
    return torch.stack([aw * bx + ax * bw + ay * bz - az * by,
                        aw * by - ax * bz + ay * bw + az * bx,
                        aw * bz + ax * by - ay * bx + az * bw,
                        aw * bw - ax * bx - ay * by - az * bz], -1)


def quat_rotate(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Rotate vectors v (...,3) by unit quaternions q (...,4)."""
    u, w = q[..., :3], q[..., 3:]
    t = 2.0 * torch.cross(u, v, dim=-1)
    return v + w * t + torch.cross(u, t, dim=-1)


def quat_conj(q: torch.Tensor) -> torch.Tensor:
    return torch.cat([-q[..., :3], q[..., 3:]], -1)


def axis_angle_quat(axis: int, angle: torch.Tensor) -> torch.Tensor:
    """Quaternion (...,4) of a rotation by ``angle`` (...) about a coordinate axis (0=x, 1=y, 2=z)."""
    half = 0.5 * angle
    parts = [torch.zeros_like(half)] * 3
    parts[axis] = torch.sin(half)
    return torch.stack([*parts, torch.cos(half)], -1)


def tool_sdf(points: torch.Tensor, pos: torch.Tensor, quat: torch.Tensor, spec: ToolSpec) -> torch.Tensor:
    """Signed distance (B,P) of points (B,P,3) to a tool at pos (B,3), quat (B,4); negative inside."""
    local = quat_rotate(quat_conj(quat)[:, None, :].expand(*points.shape[:-1], 4), points - pos[:, None, :])
    s = spec.size
    if spec.shape == "capsule":
        along = local[..., 0].clamp(-s[1], s[1])
        q = torch.stack([local[..., 0] - along, local[..., 1], local[..., 2]], -1)
        return q.norm(dim=-1) - s[0]
    if spec.shape == "cylinder":
        r = local[..., 1:].norm(dim=-1) - s[0]
        h = local[..., 0].abs() - s[1]
        outside = torch.stack([r.clamp(min=0), h.clamp(min=0)], -1).norm(dim=-1)
        return outside + torch.maximum(r, h).clamp(max=0)
    if spec.shape == "box":
        q = local.abs() - torch.tensor(s, dtype=local.dtype, device=local.device)
        return q.clamp(min=0).norm(dim=-1) + q.max(-1).values.clamp(max=0)
    return local.norm(dim=-1) - s[0]


def rolling_pin_poses(center0: torch.Tensor, yaw0: torch.Tensor, actions: torch.Tensor,
                      scale: tuple[float, float, float] | torch.Tensor, substeps: int, radius: float,
                      roll0: torch.Tensor | None = None,
                      bounds: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None):
    """Kinematics of a rolling pin driven by actions a = (roll, yaw, vertical) ∈ [−1,1]³ per env step.

    Per env step the pin's centre moves a₀·scale₀ along its heading (rolling without slip, so it turns
    about its own axis by that distance / radius), turns a₁·scale₁ rad about world y and moves
    a₂·scale₂ vertically; within the step the motion is linear over the ``substeps`` substeps.

    center0 (B,3), yaw0 (B,), actions (T,B,3), roll0 (B,) the initial roll angle (default 0).
    bounds: optional (low, high) box for the centre; each env step's move is clipped to it (a clipped
    move rolls only as far as the centre actually travels along the heading).
    Returns pos (T·S+1,B,3), quat (T·S+1,B,4) at every substep boundary, and the per-env-step
    centre (T+1,B,3), yaw (T+1,B), roll (T+1,B).
    """
    T, B, _ = actions.shape
    scale = torch.as_tensor(scale, dtype=actions.dtype, device=actions.device)
    roll0 = torch.zeros_like(yaw0) if roll0 is None else roll0
    centers, yaws, rolls = [center0], [yaw0], [roll0]
    frac = torch.arange(1, substeps + 1, dtype=actions.dtype, device=actions.device) / substeps
    pos_list, yaw_list, roll_list = [center0[None]], [yaw0[None]], [roll0[None]]
    for t in range(T):
        c, y, r = centers[-1], yaws[-1], rolls[-1]
        d = actions[t] * scale
        heading = torch.stack([torch.sin(y), torch.zeros_like(y), torch.cos(y)], -1)
        move = d[:, 0:1] * heading + torch.stack([torch.zeros_like(y), d[:, 2], torch.zeros_like(y)], -1)
        travel = d[:, 0]
        if bounds is not None:
            lo, hi = (torch.as_tensor(b, dtype=actions.dtype, device=actions.device) for b in bounds)
            move = torch.minimum(torch.maximum(c + move, lo), hi) - c
            travel = (move * heading).sum(-1)
        pos_list.append(c[None] + frac[:, None, None] * move[None])
        yaw_list.append(y[None] + frac[:, None] * d[None, :, 1])
        roll_list.append(r[None] + frac[:, None] * (travel[None] / radius))
        centers.append(c + move)
        yaws.append(y + d[:, 1])
        rolls.append(r + travel / radius)
    pos = torch.cat(pos_list)
    quat = quat_mul(axis_angle_quat(1, torch.cat(yaw_list)), axis_angle_quat(0, torch.cat(roll_list)))
    return pos, quat, torch.stack(centers), torch.stack(yaws), torch.stack(rolls)
