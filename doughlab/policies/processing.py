"""Processing: raw observation windows → model inputs, for a :class:`~doughlab.policies.setting.Setting`.

A raw point-cloud observation (one dataset item, or a batch with a leading ``B``) holds

- ``points``: ``(k, N, 3)`` the last k observed clouds, oldest first — ``(N, 3)`` when k = 1;
- ``goal``: ``(M, 3)`` the goal cloud (constant within an episode: one copy);
- ``tool``: ``(k, 7)`` roller centre + quaternion xyzw per frame — ``(7,)`` when k = 1;
- ``prev_action``: ``(p, A)`` the actions executed before the current step, oldest first (absent when p = 0).

So with k = 1 and p = 0 (``single-frame``) an observation is exactly the env's. :func:`geometry` puts a window
into the setting's frame and tool features (world units); the policy's :class:`~doughlab.policies.base.Normalizer`
then scales it (its statistics are computed on :func:`geometry` output), and :func:`model_inputs` assembles what
the encoder takes: ``{"points": (B, k, N, 3), "goal": (B, M, 3), "tool": (B, k·T + p·A [+ 3k + 3])}`` with T the
tool feature width (7 ``quat``, 5 ``pose``), the previous actions normalized like the actions and, with the
setting's ``centroids``, the normalized centroids of the k clouds and of the goal.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

from doughlab.policies.setting import Setting

RAW_KEYS = ("points", "goal", "tool")


class WindowError(ValueError):
    """An observation window does not have the shapes its setting implies."""


def yaw_from_quat(q: Tensor) -> Tensor:
    """Yaw (rad, about +y; 0 = capsule axis along +x) of roller quaternions ``q (..., 4)`` xyzw.

    Decoded from the direction of the capsule's axis R(q)·e_x, so it does not depend on the roll about that
    axis: for q = q_yaw(θ) ⊗ q_roll(φ) it returns θ (wrapped to (−π, π]) for every φ.
    """
    x, y, z, w = q.unbind(-1)
    ax = 1 - 2 * (y * y + z * z)  # R(q)·e_x, x component
    az = 2 * (x * z - y * w)  # z component
    return torch.atan2(-az, ax)


def tool_features(tool: Tensor, kind: str) -> Tensor:
    """Tool features ``(..., T)`` of raw tool vectors ``(..., 7)``: ``quat`` = as stored, ``pose`` = centre (3),
    cos yaw, sin yaw."""
    if kind == "quat":
        return tool
    if kind == "pose":
        yaw = yaw_from_quat(tool[..., 3:7])
        return torch.cat([tool[..., :3], torch.cos(yaw)[..., None], torch.sin(yaw)[..., None]], dim=-1)
    raise WindowError(f"unknown tool features {kind!r}")


def goal_center(goal: Tensor) -> Tensor:
    """Horizontal centre ``(B, 3)`` (y = 0) of goal clouds ``(B, M, 3)``: the origin of the ``goal`` frame."""
    c = goal.mean(dim=-2)
    return torch.stack([c[..., 0], torch.zeros_like(c[..., 1]), c[..., 2]], dim=-1)


def as_batch(obs: dict[str, Any], setting: Setting, action_dim: int, device: torch.device | str = "cpu",
             tool_dim: int = 7) -> tuple[dict[str, Tensor], bool]:
    """Raw window (unbatched or batched) → float32 tensors ``points (B,k,N,3)``, ``goal (B,M,3)``,
    ``tool (B,k,tool_dim)``, ``prev_action (B,p,A)``; also says whether it was batched. Raises
    :class:`WindowError`."""
    if setting.tool_features == "pose" and tool_dim < 7:
        raise WindowError(f"tool features 'pose' decode a quaternion: need 7-d tool vectors, got {tool_dim}")
    missing = [k for k in RAW_KEYS if k not in obs]
    if setting.prev_actions > 0 and "prev_action" not in obs:
        missing.append("prev_action")
    if missing:
        raise WindowError(f"observation lacks keys {missing} (setting {setting.name!r})")
    t = {k: torch.as_tensor(np.asarray(v) if not isinstance(v, Tensor) else v, dtype=torch.float32, device=device)
         for k, v in obs.items() if k in (*RAW_KEYS, "prev_action")}
    batched = t["goal"].ndim == 3
    if not batched:
        t = {k: v.unsqueeze(0) for k, v in t.items()}
    k, p = setting.obs_frames, setting.prev_actions
    if k == 1:
        if t["points"].ndim == 3:
            t["points"] = t["points"].unsqueeze(1)
        if t["tool"].ndim == 2:
            t["tool"] = t["tool"].unsqueeze(1)
    B = t["goal"].shape[0]
    shapes = {n: tuple(v.shape) for n, v in t.items()}
    ok = (t["goal"].ndim == 3 and t["goal"].shape[2] == 3 and t["points"].ndim == 4 and t["points"].shape[:2] == (B, k)
          and t["points"].shape[3] == 3 and t["tool"].ndim == 3 and t["tool"].shape[:2] == (B, k)
          and t["tool"].shape[2] == tool_dim)
    if p > 0:
        pa = t["prev_action"]
        ok = ok and pa.ndim == 3 and tuple(pa.shape) == (B, p, action_dim)
    else:
        t.pop("prev_action", None)
    if not ok:
        want = f"points ({k}, N, 3), goal (M, 3), tool ({k}, {tool_dim})" + \
            (f", prev_action ({p}, {action_dim})" if p else "")
        if k == 1:
            want += f" (k = 1: points (N, 3) and tool ({tool_dim},) also accepted)"
        raise WindowError(f"setting {setting.name!r} expects an observation window of {want} (with an optional "
                          f"leading batch dimension); got shapes {shapes}")
    return t, batched


def geometry(batch: dict[str, Tensor], setting: Setting) -> dict[str, Tensor]:
    """A canonical batch (:func:`as_batch`) in the setting's frame, with its tool features (world units):
    ``points (B,k,N,3)``, ``goal (B,M,3)``, ``tool (B,k,T)``; ``prev_action`` passes through."""
    points, goal, tool = batch["points"], batch["goal"], batch["tool"]
    if setting.frame == "goal":
        c = goal_center(goal)  # (B, 3)
        points = points - c[:, None, None, :]
        goal = goal - c[:, None, :]
        tool = torch.cat([tool[..., :3] - c[:, None, :], tool[..., 3:]], dim=-1)
    elif setting.frame == "tool":
        # origin on the floor under the current roller centre, x along its axis: the actions' own frame
        from doughlab.sim.tools import axis_angle_quat, quat_mul, quat_rotate

        cur = tool[:, -1]  # (B, 7)
        c = torch.stack([cur[:, 0], torch.zeros_like(cur[:, 1]), cur[:, 2]], dim=-1)
        unyaw = axis_angle_quat(1, -yaw_from_quat(cur[:, 3:7]))  # (B, 4): the inverse of the current yaw

        def to_tool(v: Tensor) -> Tensor:  # world positions (B, ..., 3) → the tool frame
            q = unyaw.view(-1, *[1] * (v.dim() - 2), 4).expand(*v.shape[:-1], 4)
            return quat_rotate(q, v - c.view(-1, *[1] * (v.dim() - 2), 3))

        points, goal = to_tool(points), to_tool(goal)
        tool = torch.cat([to_tool(tool[..., :3]), quat_mul(unyaw[:, None, :], tool[..., 3:7])], dim=-1)
    out = {"points": points, "goal": goal, "tool": tool_features(tool, setting.tool_features)}
    if "prev_action" in batch:
        out["prev_action"] = batch["prev_action"]
    return out


def model_inputs(normalized: dict[str, Tensor], prev_action: Tensor | None, centroids: bool = False
                 ) -> dict[str, Tensor]:
    """Normalized geometry + normalized previous actions ``(B, p, A)`` → the encoder's input: the tool features
    of the k frames, the previous actions and (``centroids``) the k clouds' and the goal's centroids flattened
    into one tool vector ``(B, k·T + p·A [+ 3k + 3])``."""
    parts = [normalized["tool"].flatten(1)]
    if prev_action is not None:
        parts.append(prev_action.flatten(1))
    if centroids:
        parts += [normalized["points"].mean(dim=2).flatten(1), normalized["goal"].mean(dim=1)]
    return {"points": normalized["points"], "goal": normalized["goal"], "tool": torch.cat(parts, dim=-1)}


def stats_view(geom: dict[str, Tensor]) -> dict[str, Tensor]:
    """What :meth:`Normalizer.compute` takes from a geometry batch: clouds ``(B·k, N, 3)``, tool ``(B·k, T)``."""
    return {"points": geom["points"].flatten(0, 1), "goal": geom["goal"], "tool": geom["tool"].flatten(0, 1)}
