"""PointNet++ building blocks and encoders."""

import torch

from doughlab.policies.encoders import (
    EncoderConfig,
    PointCloudEncoder,
    ball_query,
    farthest_point_sample,
    gather_points,
)
from doughlab.policies.presets import encoder_config


def brute_force_fps(x, s):
    chosen = [0]
    d = ((x - x[0]) ** 2).sum(-1)
    for _ in range(s - 1):
        i = int(d.argmax())
        chosen.append(i)
        d = torch.minimum(d, ((x - x[i]) ** 2).sum(-1))
    return chosen


def test_farthest_point_sampling_matches_brute_force_both_paths():
    g = torch.Generator().manual_seed(0)
    small = torch.rand(2, 50, 3, generator=g)  # pairwise-distance path
    big = torch.rand(2, 1100, 3, generator=g)  # incremental path (B·N² > 2e6)
    for x, s in ((small, 12), (big, 20)):
        idx = farthest_point_sample(x, s)
        assert idx.shape == (2, s)
        for b in range(2):
            assert idx[b].tolist() == brute_force_fps(x[b], s)
    # corners of a cube are found first from a dense cloud containing them
    cube = torch.cat([torch.tensor([[0.0, 0, 0]]), torch.rand(200, 3, generator=g) * 0.5 + 0.25,
                      torch.tensor([[1.0, 1, 1]])])[None]
    assert farthest_point_sample(cube, 2)[0].tolist() == [0, 201]


def test_ball_query_returns_in_radius_neighbours_in_index_order():
    g = torch.Generator().manual_seed(1)
    x = torch.rand(1, 300, 3, generator=g)
    c = x[:, :5]
    idx = ball_query(x, c, radius=0.2, k=8)
    assert idx.shape == (1, 5, 8)
    d = (gather_points(x, idx) - c[:, :, None]).norm(dim=-1)
    assert (d <= 0.2 + 1e-6).all()
    for s in range(5):
        inside = ((x[0] - c[0, s]).norm(dim=-1) <= 0.2).nonzero()[:, 0].tolist()
        expect = inside[:8] + [inside[0]] * max(0, 8 - len(inside))
        assert idx[0, s].tolist() == expect


def test_encoders_give_state_vector_and_pointnet_is_order_invariant():
    g = torch.Generator().manual_seed(2)
    obs = {"points": torch.randn(3, 512, 3, generator=g), "goal": torch.randn(3, 256, 3, generator=g),
           "tool": torch.randn(3, 7, generator=g)}
    pn2 = PointCloudEncoder(EncoderConfig(kind="pointnet2"))
    feat = pn2(obs)
    assert feat.shape == (3, 1024) and torch.isfinite(feat).all()
    feat.sum().backward()
    assert all(p.grad is not None for p in pn2.parameters())
    pn = PointCloudEncoder(encoder_config("quick", "pointnet"))
    perm = torch.randperm(512, generator=g)
    shuffled = dict(obs, points=obs["points"][:, perm])
    assert torch.allclose(pn(obs), pn(shuffled), atol=1e-5)
    # each batch row is encoded independently
    assert torch.allclose(pn2({k: v[1:2] for k, v in obs.items()})[0], pn2(obs)[1], atol=1e-5)
