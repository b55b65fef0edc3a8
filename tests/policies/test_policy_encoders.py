"""PointNet++ building blocks and encoders."""

import torch

from doughlab.policies.encoders import EncoderConfig, PointCloudEncoder
from doughlab.policies.point_ops import ball_query, farthest_point_sample, gather_points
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


def test_fps_with_duplicate_points_picks_the_brute_force_centroids():
    # the env repeats visible points when too few are visible: ties between exact duplicates may pick
    # either copy, but the centroid coordinates (all the encoder uses) must be the brute-force ones
    g = torch.Generator().manual_seed(3)
    x = torch.rand(3, 120, 3, generator=g)
    x[:, 60:] = x[:, :60]
    idx = farthest_point_sample(x, 25)
    for b in range(3):
        assert torch.equal(x[b, idx[b]], x[b, brute_force_fps(x[b], 25)])


def test_ball_query_far_centroid_gets_nearest_and_boundary_is_exact():
    g = torch.Generator().manual_seed(4)
    x = torch.rand(2, 200, 3, generator=g)
    far = torch.full((2, 1, 3), 5.0)
    near = x[:, 7:8] + torch.tensor([0.1, 0.0, 0.0])
    c = torch.cat([far, near], dim=1)
    # a radius exactly on one point's squared distance: that point is inside (<=), as in the loop below
    r2 = float(((x[0, 3] - c[0, 1]) ** 2).sum())
    idx = ball_query(x, c, radius=r2 ** 0.5, k=6)
    for b in range(2):
        nearest = int(((x[b] - far[b, 0]) ** 2).sum(-1).argmin())
        assert idx[b, 0].tolist() == [nearest] * 6
        d2 = ((x[b] - c[b, 1]) ** 2).sum(-1)
        inside = (d2 <= r2 ** 0.5 * r2 ** 0.5).nonzero()[:, 0].tolist()
        expect = inside[:6] + [inside[0]] * max(0, 6 - len(inside))
        assert idx[b, 1].tolist() == expect


def _naive_set_abstraction(level, xyz, feats):
    """PointNet++ set abstraction written out: MLP on [x_n − c, f_n] per (centroid, neighbour), then max."""
    cidx, nidx = level.group(xyz)
    centroids = gather_points(xyz, cidx)
    grouped = gather_points(xyz, nidx) - centroids.unsqueeze(2)
    if feats is not None:
        grouped = torch.cat([grouped, gather_points(feats, nidx)], dim=-1)
    return centroids, level.mlp(grouped).amax(dim=2)


def test_set_abstraction_equals_the_naive_formula_and_cached_groups_change_nothing():
    from doughlab.policies.encoders import PointNet2Branch, SetAbstraction

    g = torch.Generator().manual_seed(5)
    torch.manual_seed(5)
    xyz = torch.randn(3, 256, 3, generator=g)
    feats = torch.randn(3, 256, 8, generator=g, requires_grad=True)
    level = SetAbstraction(32, 0.6, 8, 8, (16, 24))
    c1, f1 = level(xyz, feats)
    c0, f0 = _naive_set_abstraction(level, xyz, feats)
    assert torch.equal(c1, c0)
    assert torch.allclose(f1, f0, atol=1e-5, rtol=1e-5)
    g1 = torch.autograd.grad(f1.square().sum(), [feats, level.mlp[0].weight])
    g0 = torch.autograd.grad(f0.square().sum(), [feats, level.mlp[0].weight])
    for a, b in zip(g1, g0, strict=True):
        assert torch.allclose(a, b, atol=1e-4, rtol=1e-4)
    # a whole branch: grouping computed once and passed in gives the identical output; repeated calls agree
    branch = PointNet2Branch(encoder_config("tiny"), (32, 8), 1.0)
    groups = branch.group(xyz)
    assert [tuple(c.shape) for c, _ in groups] == [(3, 32), (3, 8)]
    out = branch(xyz)
    assert torch.equal(out, branch(xyz, groups)) and torch.equal(out, branch(xyz))


def test_grouping_cache_hits_only_on_the_same_cloud_and_changes_nothing():
    from doughlab.policies.encoders import GROUPING_CACHE, PointNet2Branch

    g = torch.Generator().manual_seed(6)
    cfg = encoder_config("tiny")
    a, b = PointNet2Branch(cfg, (32, 8), 1.0), PointNet2Branch(cfg, (32, 8), 1.0)  # e.g. actor and critic
    x = torch.randn(2, 128, 3, generator=g)
    GROUPING_CACHE.clear()
    out_a = a(x)
    out_b = b(x.clone())  # same content, another tensor: a hit
    assert (GROUPING_CACHE.hits, GROUPING_CACHE.misses) == (1, 1)
    assert torch.equal(out_b, b(x, b.group(x)))
    y = x.clone()
    y[0, 5, 1] += 1e-3  # one coordinate differs: a miss, and the right grouping
    assert torch.equal(a(y), a(y, a.group(y)))
    assert GROUPING_CACHE.misses == 2
    PointNet2Branch(cfg, (16, 8), 1.0)(x)  # other centroid counts: a miss
    assert GROUPING_CACHE.misses == 3 and torch.equal(out_a, a(x))
    GROUPING_CACHE.size = 0
    try:
        a(x)
        assert GROUPING_CACHE.hits == 2  # unchanged: off
    finally:
        GROUPING_CACHE.size = 4


def test_tool_skip_appends_the_tool_vector_and_paper_has_none():
    g = torch.Generator().manual_seed(3)
    obs = {"points": torch.randn(2, 64, 3, generator=g), "goal": torch.randn(2, 32, 3, generator=g),
           "tool": torch.randn(2, 7, generator=g)}
    quick = encoder_config("quick")
    assert quick.tool_skip and not encoder_config("paper").tool_skip and not EncoderConfig().tool_skip
    enc = PointCloudEncoder(quick)
    feat = enc(obs)
    assert enc.out_dim == quick.feature_dim + 7 and feat.shape == (2, quick.feature_dim + 7)
    assert torch.equal(feat[:, -7:], obs["tool"])
    # the fused part is the encoder without the skip, with the same weights
    plain = PointCloudEncoder(EncoderConfig(**{**quick.__dict__, "tool_skip": False}))
    plain.load_state_dict(enc.state_dict())
    assert torch.allclose(plain(obs), feat[:, :-7])


def test_stored_groupings_are_used_and_give_the_same_features():
    g = torch.Generator().manual_seed(8)
    obs = {"points": torch.randn(3, 2, 64, 3, generator=g), "goal": torch.randn(3, 32, 3, generator=g),
           "tool": torch.randn(3, 7, generator=g)}
    enc = PointCloudEncoder(encoder_config("tiny"), frames=2)
    groups = enc.group(obs)
    levels = len(enc.points_branch.levels)
    assert len(groups) == 4 * levels
    c0, n0 = groups["group/points/0/centroids"], groups["group/points/0/neighbors"]
    assert c0.shape[:2] == (3, 2) and n0.shape[:3] == c0.shape and groups["group/goal/0/centroids"].shape[0] == 3
    assert torch.equal(enc({**obs, **groups}), enc(obs))
    # the stored indices are what the encoder uses: other neighbours, other features
    wrong = {**groups, "group/points/0/neighbors": torch.zeros_like(n0)}
    assert not torch.allclose(enc({**obs, **wrong}), enc(obs))


def _with_ties(shape, dim, seed):
    """A ReLU-like input with exact ties along ``dim`` (slot 3 repeats slot 1, as padded ball-query slots do)
    and rows that are all zero."""
    g = torch.Generator().manual_seed(seed)
    x = torch.relu(torch.randn(shape, generator=g))
    x.select(dim, 3).copy_(x.select(dim, 1))
    x.select(dim - 1, 0).zero_()
    return x


def test_max_pool_is_torch_max_to_the_bit_values_and_gradients():
    from doughlab.policies.point_ops import LOOP_MAX_NUMEL, max_pool

    for shape, dim in (((4, 64, 8, 64), 2), ((4, 256, 72), 1), ((2, 4, 8, 16), 2)):  # the last below the size line
        x = _with_ties(shape, dim, 0).requires_grad_(True)
        assert (x.numel() >= LOOP_MAX_NUMEL) == (shape[0] == 4)
        grad = torch.randn([s for i, s in enumerate(shape) if i != dim], generator=torch.Generator().manual_seed(1))
        ours, ref = max_pool(x, dim), x.max(dim=dim).values
        assert torch.equal(ours, ref)
        g_ours, = torch.autograd.grad(ours, x, grad)
        g_ref, = torch.autograd.grad(ref, x, grad)
        assert torch.equal(g_ours, g_ref)  # to the first arg-max on ties, once
        assert int((g_ours != 0).sum(dim=dim).max()) == 1
        with torch.no_grad():
            assert torch.equal(max_pool(x, dim), ref)


def test_pool_then_activate_moves_the_last_relu_after_the_max_without_changing_a_bit():
    from doughlab.policies.encoders import mlp
    from doughlab.policies.point_ops import max_pool, pool_then_activate

    torch.manual_seed(3)
    layers = mlp([16, 32, 64], last_activation=True)
    x = torch.randn(4, 64, 8, 16, requires_grad=True)
    ours, ref = pool_then_activate(list(layers), x, 2), max_pool(layers(x), 2)
    assert torch.equal(ours, ref) and bool((ref == 0).any())  # some maxima are ≤ 0 before the ReLU
    grads = [torch.autograd.grad(y.square().sum(), [x, *layers.parameters()]) for y in (ours, ref)]
    for a, b in zip(*grads, strict=True):
        assert torch.equal(a, b)
    silu = mlp([16, 8], activation="silu", last_activation=True)  # not monotone: pooled after it, as written
    assert torch.equal(pool_then_activate(list(silu), x, 2), max_pool(silu(x), 2))


def test_gather_points_is_torch_gather_to_the_bit_values_and_gradients():
    g = torch.Generator().manual_seed(4)
    x = torch.randn(3, 50, 5, generator=g, requires_grad=True)
    idx = torch.randint(0, 50, (3, 7, 6), generator=g)  # repeats: the backward sums them
    ours = gather_points(x, idx)
    ref = torch.gather(x, 1, idx.reshape(3, -1, 1).expand(-1, -1, 5)).reshape(3, 7, 6, 5)
    assert torch.equal(ours, ref)
    w = torch.randn(ref.shape, generator=g)
    assert torch.equal(torch.autograd.grad(ours, x, w)[0], torch.autograd.grad(ref, x, w)[0])
    assert torch.equal(gather_points(x, idx[:, :, 0]), ref[:, :, 0])
