"""Observation encoders: vector identity, plain PointNet and PointNet++ (pure torch).

Every encoder maps a *normalized* observation batch to a feature batch ``(B, out_dim)``:

- vector observations ``(B, D)`` go through :class:`VectorEncoder` (identity, ``out_dim = D``);
- point-cloud observations ``{"points": (B,N,3), "goal": (B,M,3), "tool": (B,T)}`` go through
  :class:`PointCloudEncoder`: the observed cloud and the goal cloud each through their own PointNet++
  (or PointNet) branch, the tool pose through a small MLP, all three fused by one linear layer into the
  paper's 1024-d state vector.

PointNet++ (Qi et al. 2017) set abstraction = farthest-point sampling of centroids, ball query of up to
``k`` neighbours within a radius, a shared MLP on ``[relative xyz, features]`` and a max over the
neighbours (these operations: :mod:`doughlab.policies.point_ops`); a final "group all" layer pools
everything into one vector. The grouping (FPS and ball-query indices) depends on the cloud only:
:meth:`PointNet2Branch.group` computes it, ``forward(xyz, groups)`` reuses it; by default it is computed on
every call. :meth:`PointCloudEncoder.group` gives a whole
observation's grouping as ``group/…`` index tensors that a dataset can store beside each observation and pass
back in with its batches (``policies.batches.with_groupings``): training then never recomputes it.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from doughlab.policies.point_ops import ball_query, farthest_point_sample, gather_points, pool_then_activate


@dataclass
class EncoderConfig:
    """Point-cloud encoder hyper-parameters (ignored for vector observations).

    Radii are in units of the dataset's median cloud radius (``Normalizer.cloud_radius``), so they keep
    their meaning whatever the scene's scale. Defaults are the ``quick`` preset's PointNet++ (without its
    tool skip); the ``paper`` preset has 4× the centroid counts, 32 neighbours and the paper's widths.
    """

    kind: str = "pointnet2"  # "pointnet2" | "pointnet"
    feature_dim: int = 1024  # seed: 1024-d state vector
    # PointNet++ branch for the observed cloud: one entry per set-abstraction level
    # quick: half the centroids and neighbours of the first version (128/32 centroids, 16 neighbours): 2× the
    # training samples/s at the same held-out score (README "Encoder at quick", bench/results/policies_quick.json)
    sa_centroids: tuple[int, ...] = (64, 16)
    sa_radius: tuple[float, ...] = (0.3, 0.7)
    sa_neighbors: tuple[int, ...] = (8, 8)
    sa_mlp: tuple[tuple[int, ...], ...] = ((32, 32, 64), (64, 64, 128))
    global_mlp: tuple[int, ...] = (128, 256)
    # the goal cloud uses the same widths with these centroid counts
    goal_centroids: tuple[int, ...] = (32, 8)
    # plain PointNet branch (kind == "pointnet"): shared per-point MLP then max-pool
    pointnet_mlp: tuple[int, ...] = (64, 128, 256)
    tool_hidden: int = 64
    # the normalized tool vector also goes straight to the output, beside the fused features (on at ``tiny`` and
    # ``quick``, :func:`doughlab.policies.presets.encoder_config`; off here so that a checkpoint saved before the
    # field existed loads as it was built): through the fusion layer alone, BC's yaw turn at quick had R² 0.01
    # after 4 epochs, with the skip 0.86 (README "Encoder at quick"); the paper's encoder has none
    tool_skip: bool = False


ACTIVATIONS = {"relu": nn.ReLU, "silu": nn.SiLU, "elu": nn.ELU, "tanh": nn.Tanh, "gelu": nn.GELU}


def activation_module(name: str) -> nn.Module:
    """A fresh activation layer by name (relu, silu, elu, tanh, gelu)."""
    if name not in ACTIVATIONS:
        raise ValueError(f"unknown activation {name!r}; choose one of {sorted(ACTIVATIONS)}")
    return ACTIVATIONS[name]()


def mlp(sizes: list[int] | tuple[int, ...], activation: str = "relu", last_activation: bool = False) -> nn.Sequential:
    """Linear layers ``sizes[0] → … → sizes[-1]`` with an activation between (and after, if asked)."""
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2 or last_activation:
            layers.append(activation_module(activation))
    return nn.Sequential(*layers)


class SetAbstraction(nn.Module):
    """One PointNet++ set-abstraction level: FPS → ball query → shared MLP on [rel xyz, feat] → max."""

    def __init__(self, n_centroids: int, radius: float, k: int, in_features: int, widths: tuple[int, ...]):
        super().__init__()
        self.n_centroids, self.radius, self.k = n_centroids, radius, k
        self.mlp = mlp([in_features + 3, *widths], last_activation=True)
        self.out_features = widths[-1]

    @torch.no_grad()
    def group(self, xyz: Tensor) -> tuple[Tensor, Tensor]:
        """Centroid indices ``(B, S)`` (FPS) and neighbour indices ``(B, S, k)`` (ball query) of ``xyz (B,N,3)``:
        they depend on the cloud only, so they may be computed once and passed to :meth:`forward`."""
        cidx = farthest_point_sample(xyz, self.n_centroids)
        nidx = ball_query(xyz, gather_points(xyz, cidx), self.radius, self.k)
        return cidx, nidx

    def forward(self, xyz: Tensor, feats: Tensor | None,
                group: tuple[Tensor, Tensor] | None = None) -> tuple[Tensor, Tensor]:
        """``xyz (B,N,3)``, ``feats (B,N,C)|None`` → centroids ``(B,S,3)``, features ``(B,S,C')``.

        group: ``(cidx, nidx)`` from :meth:`group` on this ``xyz`` (computed here when None)."""
        cidx, nidx = self.group(xyz) if group is None else group
        cidx, nidx = cidx.to(xyz.device, torch.long), nidx.to(xyz.device, torch.long)
        centroids = gather_points(xyz, cidx)
        # first layer W·[x_n − c, f_n] + b = (W_x·x_n + W_f·f_n) − (W_x·c − b): computed once per point and
        # once per centroid, then gathered, instead of once per (centroid, neighbour) pair
        first = self.mlp[0]
        w_xyz = first.weight[:, :3]
        per_point = xyz @ w_xyz.T
        if feats is not None:
            per_point = per_point + feats @ first.weight[:, 3:].T
        per_centroid = centroids @ w_xyz.T - first.bias
        hidden = gather_points(per_point, nidx) - per_centroid.unsqueeze(2)  # (B, S, k, C1)
        return centroids, pool_then_activate(list(self.mlp)[1:], hidden, dim=2)


class PointNet2Branch(nn.Module):
    """PointNet++ for one cloud ``(B, N, 3)`` → ``(B, global_mlp[-1])``."""

    def __init__(self, cfg: EncoderConfig, centroids: tuple[int, ...], radius_scale: float):
        super().__init__()
        n = len(centroids)
        if not (len(cfg.sa_radius) == len(cfg.sa_neighbors) == len(cfg.sa_mlp) == n):
            raise ValueError("EncoderConfig: sa_centroids/goal_centroids, sa_radius, sa_neighbors and sa_mlp "
                             f"must have one entry per level (got {n} levels)")
        levels, c_in = [], 0
        for s, r, k, w in zip(centroids, cfg.sa_radius, cfg.sa_neighbors, cfg.sa_mlp, strict=True):
            levels.append(SetAbstraction(s, r * radius_scale, k, c_in, tuple(w)))
            c_in = w[-1]
        self.levels = nn.ModuleList(levels)
        self.global_mlp = mlp([c_in + 3, *cfg.global_mlp], last_activation=True)
        self.out_features = cfg.global_mlp[-1]

    @torch.no_grad()
    def group(self, xyz: Tensor) -> list[tuple[Tensor, Tensor]]:
        """Every level's ``(cidx, nidx)`` for the cloud ``xyz (B,N,3)``: the whole grouping depends on the
        cloud only (each level's centroids are a subset of the previous level's), so it can be cached."""
        groups = []
        for level in self.levels:
            g = level.group(xyz)
            groups.append(g)
            xyz = gather_points(xyz, g[0].to(xyz.device, torch.long))
        return groups

    def forward(self, xyz: Tensor, groups: list[tuple[Tensor, Tensor]] | None = None) -> Tensor:
        """``xyz (B,N,3)`` → ``(B, out_features)``; groups: :meth:`group` of this ``xyz`` (None: looked up in
        :data:`GROUPING_CACHE` or computed)."""
        if groups is None:
            groups = GROUPING_CACHE.get(self, xyz)
        feats = None
        for i, level in enumerate(self.levels):
            xyz, feats = level(xyz, feats, None if groups is None else groups[i])
        return pool_then_activate(self.global_mlp, torch.cat([xyz, feats], dim=-1), dim=1)  # group all


class GroupingCache:
    """The last few groupings (:meth:`PointNet2Branch.group`), keyed by the branch's levels (centroids, radius,
    neighbours) and the cloud's exact content.

    A grouping is a pure function of the cloud, so a hit is exact. It pays where the same batch is encoded
    several times: one SAC update runs the actor's and the critics' encoders five times on two batches
    (observations, next observations), which are grouped twice instead of five times. ``size = 0`` turns
    it off. A lookup compares the cloud with at most ``size`` stored ones (``torch.equal``).
    """

    def __init__(self, size: int = 4):
        self.size = int(size)
        self.entries: list[tuple[tuple, Tensor, list[tuple[Tensor, Tensor]]]] = []
        self.hits = self.misses = 0

    def get(self, branch: PointNet2Branch, xyz: Tensor) -> list[tuple[Tensor, Tensor]]:
        if self.size <= 0:
            return branch.group(xyz)
        key = (tuple((lv.n_centroids, lv.radius, lv.k) for lv in branch.levels), tuple(xyz.shape), xyz.dtype,
               xyz.device)
        for i, (k, cloud, groups) in enumerate(self.entries):
            if k == key and torch.equal(cloud, xyz):
                self.hits += 1
                self.entries.insert(0, self.entries.pop(i))
                return groups
        self.misses += 1
        groups = branch.group(xyz)
        self.entries.insert(0, (key, xyz.detach().clone(), groups))
        del self.entries[self.size:]
        return groups

    def clear(self) -> None:
        self.entries.clear()
        self.hits = self.misses = 0


GROUPING_CACHE = GroupingCache()

GROUP_PREFIX = "group/"
"""Key prefix of precomputed groupings in an encoder input (:meth:`PointCloudEncoder.group`)."""


class PointNetBranch(nn.Module):
    """Plain PointNet for one cloud: shared per-point MLP on xyz, max-pool → ``(B, pointnet_mlp[-1])``."""

    def __init__(self, cfg: EncoderConfig):
        super().__init__()
        self.mlp = mlp([3, *cfg.pointnet_mlp], last_activation=True)
        self.out_features = cfg.pointnet_mlp[-1]

    def forward(self, xyz: Tensor) -> Tensor:
        # amax kept here: max's equal values but differently rounded tie gradients change the short SAC run
        # of tests/rl/test_rl_train.py (seed-sensitive) enough to miss its threshold
        return self.mlp(xyz).amax(dim=1)


class PointCloudEncoder(nn.Module):
    """``{"points": (B,k,N,3) or (B,N,3), "goal": (B,M,3), "tool": (B,tool_dim)}`` (normalized) → feature
    ``(B, cfg.feature_dim)``.

    Each of the ``frames`` = k observed clouds goes through one shared branch (PointNet++ or PointNet) and
    their features are concatenated, oldest first; the goal cloud has its own branch; the tool vector (the
    k frames' tool features and any previous actions, ``policies.processing``) a small MLP; a linear layer +
    ReLU fuses them into the state vector; with ``cfg.tool_skip`` the tool vector is appended to it
    (``out_dim = feature_dim + tool_dim``). With k = 1 and no skip this is the paper's encoder.
    """

    def __init__(self, cfg: EncoderConfig, tool_dim: int = 7, radius_scale: float = 1.0, frames: int = 1):
        super().__init__()
        if frames < 1:
            raise ValueError(f"frames must be ≥ 1, got {frames}")
        self.frames = frames
        if cfg.kind == "pointnet2":
            self.points_branch = PointNet2Branch(cfg, tuple(cfg.sa_centroids), radius_scale)
            self.goal_branch = PointNet2Branch(cfg, tuple(cfg.goal_centroids), radius_scale)
        elif cfg.kind == "pointnet":
            self.points_branch = PointNetBranch(cfg)
            self.goal_branch = PointNetBranch(cfg)
        else:
            raise ValueError(f"unknown encoder kind {cfg.kind!r}; choose 'pointnet2' or 'pointnet'")
        self.tool_mlp = mlp([tool_dim, cfg.tool_hidden, cfg.tool_hidden], last_activation=True)
        fused = frames * self.points_branch.out_features + self.goal_branch.out_features + cfg.tool_hidden
        self.fuse = nn.Sequential(nn.Linear(fused, cfg.feature_dim), nn.ReLU())
        self.tool_skip = cfg.tool_skip
        self.out_dim = cfg.feature_dim + (tool_dim if cfg.tool_skip else 0)

    @torch.no_grad()
    def group(self, obs: dict[str, Tensor]) -> dict[str, Tensor]:
        """The PointNet++ groupings of an input batch (as :meth:`forward` takes it) as int32 index tensors with
        the batch first: ``group/points/{level}/centroids (B,k,S)`` and ``…/neighbors (B,k,S,K)`` for the k
        observed clouds, ``group/goal/{level}/…`` ``(B,S)``, ``(B,S,K)`` for the goal; {} for plain PointNet.
        Passed back in with the same batch, :meth:`forward` uses them instead of grouping again."""
        if not isinstance(self.points_branch, PointNet2Branch):
            return {}
        pts = self._frames(obs)
        out = {}
        for name, branch, xyz, lead in (("points", self.points_branch, pts.flatten(0, 1), pts.shape[:2]),
                                        ("goal", self.goal_branch, obs["goal"], obs["goal"].shape[:1])):
            for i, (cidx, nidx) in enumerate(branch.group(xyz)):
                out[f"{GROUP_PREFIX}{name}/{i}/centroids"] = cidx.reshape(*lead, -1).to(torch.int32)
                out[f"{GROUP_PREFIX}{name}/{i}/neighbors"] = nidx.reshape(*lead, *nidx.shape[1:]).to(torch.int32)
        return out

    def _frames(self, obs: dict[str, Tensor]) -> Tensor:
        pts = obs["points"]
        if pts.ndim == 3:
            pts = pts.unsqueeze(1)
        if pts.shape[1] != self.frames:
            raise ValueError(f"encoder built for {self.frames} frames got {pts.shape[1]}")
        return pts

    def _encode(self, branch: nn.Module, name: str, xyz: Tensor, obs: dict[str, Tensor]) -> Tensor:
        """One branch on clouds ``xyz (B', N, 3)``, with the stored grouping ``group/{name}/…`` if ``obs`` has it."""
        if not isinstance(branch, PointNet2Branch) or f"{GROUP_PREFIX}{name}/0/centroids" not in obs:
            return branch(xyz)
        groups = []
        for i in range(len(branch.levels)):
            cidx, nidx = obs[f"{GROUP_PREFIX}{name}/{i}/centroids"], obs[f"{GROUP_PREFIX}{name}/{i}/neighbors"]
            groups.append((cidx.reshape(len(xyz), -1), nidx.reshape(len(xyz), cidx.shape[-1], nidx.shape[-1])))
        return branch(xyz, groups)

    def forward(self, obs: dict[str, Tensor]) -> Tensor:
        pts = self._frames(obs)
        B = pts.shape[0]
        frames = self._encode(self.points_branch, "points", pts.flatten(0, 1), obs).reshape(B, -1)  # oldest first
        parts = [frames, self._encode(self.goal_branch, "goal", obs["goal"], obs), self.tool_mlp(obs["tool"])]
        fused = self.fuse(torch.cat(parts, dim=-1))
        return torch.cat([fused, obs["tool"]], dim=-1) if self.tool_skip else fused


class VectorEncoder(nn.Module):
    """Identity on a normalized vector observation ``(B, D)``; ``out_dim = D``."""

    def __init__(self, dim: int):
        super().__init__()
        self.out_dim = dim

    def forward(self, obs: Tensor) -> Tensor:
        return obs
