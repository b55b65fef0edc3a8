"""Dataset statistics of a policy (:class:`Normalizer`).

Actions map to [−1, 1] with bounds = data min/max ± 5 % of the range (IBC), computed per env action dimension
over every step of every chunk and tiled H times (a chunk's actions share one scale; previous actions in the
input use the same per-dimension bounds); vector observations are standardized per dimension; point clouds
(observed and goal) and the tool position are centred on the dataset's mean point (in the setting's frame) and
divided by one isotropic scale (geometry is kept), the tool's remaining entries (quaternion or cos/sin of the
yaw) are left as they are.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn


class Normalizer(nn.Module):
    """Dataset statistics (non-persistent buffers: they are saved in ``normalization.json``).

    - ``action_low``/``action_high`` (A,): bounds = min/max ± ``margin``·range; actions ↔ [−1, 1].
    - vector: ``obs_mean``/``obs_std`` (D,).
    - point cloud: ``center`` (3,), ``scale`` () isotropic; ``cloud_radius`` = median per-cloud RMS radius
      after normalization (sets the PointNet++ ball-query radii).
    """

    def __init__(self, stats: dict[str, Any]):
        super().__init__()
        self.kind = stats["kind"]
        for key in ("action_low", "action_high", "obs_mean", "obs_std", "center", "scale"):
            if key in stats:
                self.register_buffer(key, torch.as_tensor(stats[key], dtype=torch.float32), persistent=False)
        self.cloud_radius = float(stats.get("cloud_radius", 1.0))

    # -- construction -----------------------------------------------------------------------------
    @staticmethod
    def compute(actions: Tensor, obs: Tensor | dict[str, Tensor], margin: float = 0.05, chunk: int = 1
                ) -> Normalizer:
        """Statistics from actions ``(N, H·A)`` (``chunk`` = H) and observations ``(N, D)`` or a dict of ``(N, …)``
        arrays (point clouds: in the frame the policy sees them, :func:`processing.stats_view`)."""
        actions = torch.as_tensor(actions, dtype=torch.float64)
        if actions.ndim != 2 or len(actions) == 0 or actions.shape[1] % chunk:
            raise ValueError(f"need a non-empty (N, H·A) action array with H = {chunk}, got shape "
                             f"{tuple(actions.shape)}")
        steps = actions.reshape(-1, actions.shape[1] // chunk)  # (N·H, A)
        lo, hi = steps.amin(0), steps.amax(0)
        half = ((hi - lo) / 2).clamp_min(1e-3)  # a constant action dimension still gets a range
        mid = (hi + lo) / 2
        half = half * (1 + 2 * margin)  # ± margin of the full range on each side
        stats: dict[str, Any] = {"action_low": (mid - half).repeat(chunk).tolist(),
                                 "action_high": (mid + half).repeat(chunk).tolist()}
        if isinstance(obs, dict):
            pts = torch.as_tensor(obs["points"], dtype=torch.float64)  # (N, P, 3)
            center = pts.reshape(-1, 3).mean(0)
            scale = float((pts.reshape(-1, 3) - center).square().sum(-1).mean().sqrt().clamp_min(1e-6))
            own = (pts - pts.mean(1, keepdim=True)).square().sum(-1).mean(1).sqrt() / scale  # (N,)
            stats.update(kind="pointcloud", center=center.tolist(), scale=scale,
                         cloud_radius=float(own.median().clamp_min(1e-3)))
        else:
            obs = torch.as_tensor(obs, dtype=torch.float64)
            stats.update(kind="vector", obs_mean=obs.mean(0).tolist(),
                         obs_std=obs.std(0, unbiased=False).clamp_min(1e-6).tolist())
        return Normalizer(stats)

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"kind": self.kind, "cloud_radius": self.cloud_radius}
        for name, buf in self.named_buffers():
            out[name] = buf.tolist()
        return out

    # -- transforms ---------------------------------------------------------------------------------
    def normalize_action(self, a: Tensor) -> Tensor:
        return 2 * (a - self.action_low) / (self.action_high - self.action_low) - 1

    def unnormalize_action(self, a: Tensor) -> Tensor:
        return (a + 1) / 2 * (self.action_high - self.action_low) + self.action_low

    def normalize_step_action(self, a: Tensor) -> Tensor:
        """Single env actions ``(..., A)`` (e.g. previous actions) with the per-dimension bounds of one step."""
        n = a.shape[-1]
        lo, hi = self.action_low[:n], self.action_high[:n]
        return 2 * (a - lo) / (hi - lo) - 1

    def normalize_obs(self, obs: Tensor | dict[str, Tensor]) -> Tensor | dict[str, Tensor]:
        if self.kind == "vector":
            return (obs - self.obs_mean) / self.obs_std
        tool = obs["tool"]
        tool = torch.cat([(tool[..., :3] - self.center) / self.scale, tool[..., 3:]], dim=-1)
        return {"points": (obs["points"] - self.center) / self.scale,
                "goal": (obs["goal"] - self.center) / self.scale, "tool": tool}
