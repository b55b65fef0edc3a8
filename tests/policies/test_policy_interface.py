"""Policy interface: normalization, predict on vectors and point clouds, checkpoints."""

import json

import numpy as np
import pytest
import torch

from doughlab.policies import (
    KINDS,
    ArrayDataset,
    BCPolicy,
    CheckpointError,
    DFOPolicy,
    Normalizer,
    ObservationError,
    build_policy,
    load_policy,
)


def cloud_dataset(n=40, n_points=64, n_goal=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs = {"points": torch.rand(n, n_points, 3, generator=g) * 0.2 + 0.4,
           "goal": torch.rand(n, n_goal, 3, generator=g) * 0.3 + 0.3,
           "tool": torch.rand(n, 7, generator=g)}
    actions = torch.rand(n, 3, generator=g) * 2 - 1
    return ArrayDataset(obs, actions)


def vector_dataset(n=50, dim=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, dim, generator=g)
    return ArrayDataset(x, torch.tanh(x[:, :2]))


def test_action_bounds_are_data_range_plus_five_percent():
    a = torch.tensor([[0.0, -2.0], [1.0, 2.0], [0.5, 0.0]])
    n = Normalizer.compute(a, torch.zeros(3, 1))
    assert torch.allclose(n.action_low, torch.tensor([-0.05, -2.2]))
    assert torch.allclose(n.action_high, torch.tensor([1.05, 2.2]))
    assert torch.allclose(n.normalize_action(torch.tensor([[1.05, 0.0]])), torch.tensor([[1.0, 0.0]]))
    x = torch.tensor([[0.3, 1.7]])
    assert torch.allclose(n.unnormalize_action(n.normalize_action(x)), x)


def test_pointcloud_normalization_is_isotropic_and_shared_with_tool_position():
    ds = cloud_dataset()
    n = Normalizer.compute(ds.actions, ds.obs)
    obs = n.normalize_obs(ds.obs)
    pts = obs["points"].reshape(-1, 3)
    assert torch.allclose(pts.mean(0), torch.zeros(3), atol=1e-5)
    assert float(pts.square().sum(-1).mean()) == pytest.approx(1.0, rel=1e-4)
    # same affine map on the tool position; quaternion untouched
    assert torch.allclose(obs["tool"][:, :3], (ds.obs["tool"][:, :3] - n.center) / n.scale)
    assert torch.equal(obs["tool"][:, 3:], ds.obs["tool"][:, 3:])


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("obs_kind", ["vector", "pointcloud"])
def test_save_load_gives_identical_predictions(kind, obs_kind, tmp_path):
    ds = vector_dataset() if obs_kind == "vector" else cloud_dataset()
    policy = build_policy(kind, ds, preset="tiny")
    with torch.no_grad():  # make the weights non-trivial
        for p in policy.parameters():
            p.add_(0.1 * torch.randn_like(p))
    obs, _ = ds.take(torch.arange(5))
    policy.save(tmp_path / "ckpt")
    loaded = load_policy(tmp_path / "ckpt")
    assert type(loaded) is type(policy) and loaded.kind == kind
    a = policy.predict(obs, generator=torch.Generator().manual_seed(3))
    b = loaded.predict(obs, generator=torch.Generator().manual_seed(3))
    assert a.shape == (5, ds.actions.shape[1])
    assert torch.equal(a, b)
    files = sorted(p.name for p in (tmp_path / "ckpt").iterdir())
    assert files == ["config.json", "model.safetensors", "normalization.json"]


def test_predict_numpy_batched_and_unbatched():
    ds = cloud_dataset()
    policy = build_policy("bc", ds, preset="tiny")
    obs = {k: v[:3].numpy() for k, v in ds.obs.items()}
    out = policy.predict(obs)
    assert isinstance(out, np.ndarray) and out.shape == (3, 3) and out.dtype == np.float32
    single = policy.predict({k: v[0] for k, v in obs.items()})
    assert single.shape == (3,)
    assert np.allclose(single, out[0], atol=1e-5)
    # clouds of another size than the training data work (encoders take any N)
    rng = np.random.default_rng(0)
    other = {"points": rng.random((2, 100, 3), dtype=np.float32), "goal": rng.random((2, 10, 3), dtype=np.float32),
             "tool": rng.random((2, 7), dtype=np.float32)}
    assert policy.predict(other).shape == (2, 3)


def test_wrong_observations_fail_clearly():
    cloud = build_policy("bc", cloud_dataset(), preset="tiny")
    with pytest.raises(ObservationError, match="lacks keys"):
        cloud.predict({"points": np.zeros((1, 8, 3)), "tool": np.zeros((1, 7))})
    with pytest.raises(ObservationError, match="as a dict"):
        cloud.predict(np.zeros((1, 4)))
    vec = build_policy("ibc-dfo", vector_dataset(), preset="tiny")
    with pytest.raises(ObservationError, match="dimension 4"):
        vec.predict(np.zeros((2, 5)))


def test_loading_other_kind_or_version_fails(tmp_path):
    policy = build_policy("bc", vector_dataset(), preset="tiny")
    policy.save(tmp_path / "bc")
    with pytest.raises(CheckpointError, match="holds a 'bc' policy, not 'ibc-dfo'"):
        DFOPolicy.load(tmp_path / "bc")
    with pytest.raises(CheckpointError, match="not 'ibc-langevin'"):
        load_policy(tmp_path / "bc", kind="ibc-langevin")
    assert isinstance(BCPolicy.load(tmp_path / "bc"), BCPolicy)
    meta = json.loads((tmp_path / "bc" / "config.json").read_text())
    meta["version"] = 99
    (tmp_path / "bc" / "config.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="version 99"):
        load_policy(tmp_path / "bc")
    with pytest.raises(CheckpointError, match="not a policy checkpoint"):
        load_policy(tmp_path / "nowhere")


@pytest.mark.parametrize("kind", KINDS)
def test_predict_under_inference_mode_matches(kind):
    ds = cloud_dataset()
    policy = build_policy(kind, ds, preset="tiny")
    obs, _ = ds.take(torch.arange(3))
    with torch.inference_mode():
        a = policy.predict(obs, generator=torch.Generator().manual_seed(0))
    b = policy.predict(obs, generator=torch.Generator().manual_seed(0))
    assert torch.equal(a, b)
