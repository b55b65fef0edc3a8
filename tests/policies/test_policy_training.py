"""The training loop: learning, checkpoints, best-by-validation, resume, bad data."""

import json

import pytest
import torch

from doughlab.policies import (
    ArrayDataset,
    CheckpointError,
    TrainConfig,
    TrainDataError,
    build_policy,
    load_policy,
    train,
)
from doughlab.policies.train import split_dataset, val_action_mse


def linear_dataset(n=300, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, 2, generator=g) * 2 - 1
    return ArrayDataset(x, torch.stack([0.5 * x[:, 0] - 0.2 * x[:, 1], 0.3 * x[:, 1]], -1))


def quick_cfg(**kw):
    base = dict(steps=60, batch_size=32, lr=3e-3, ckpt_every=20, warmup_steps=5, noise_std=0.0, tensorboard=False,
                progress=False, log_every=10)
    base.update(kw)
    return TrainConfig(**base)


def test_bc_learns_and_writes_checkpoints(tmp_path):
    ds = linear_dataset()
    train_set, val_set = split_dataset(ds, 0.2, seed=0)
    assert len(train_set) == 240 and len(val_set) == 60
    policy = build_policy("bc", train_set, preset="tiny")
    before = val_action_mse(policy, val_set)
    log = train(policy, train_set, val_set, tmp_path, quick_cfg(steps=200, tensorboard=True))
    after = val_action_mse(policy, val_set)
    assert after < 0.1 * before and after < 2e-3
    for d in ("best", "last"):
        assert (tmp_path / d / "model.safetensors").is_file()
    assert (tmp_path / "last" / "train_state.pt").is_file()
    assert any((tmp_path / "tb").iterdir())
    saved = json.loads((tmp_path / "train_log.json").read_text())
    assert saved["kind"] == "bc" and saved["history"][-1]["step"] == 200
    # best/ is the checkpoint with the lowest validation metric
    best = min(saved["val"], key=lambda v: v["metric"])
    assert saved["best"]["step"] == best["step"]
    assert val_action_mse(load_policy(tmp_path / "best"), val_set) == pytest.approx(best["metric"], rel=1e-5)
    assert log["samples_per_s"] > 0


def test_resume_continues_from_last(tmp_path):
    ds = linear_dataset()
    policy = build_policy("ibc-langevin", ds, preset="tiny")
    train(policy, ds, None, tmp_path, quick_cfg(steps=20))
    per_step = 32 * policy.config.n_negatives
    assert policy.replay_count == 20 * per_step
    resumed = load_policy(tmp_path / "last")
    assert resumed.replay_count == 0  # the replay buffer is training state, restored by train()
    log = train(resumed, ds, None, tmp_path, quick_cfg(steps=40))
    assert log["resumed_at"] == [20]
    assert [h["step"] for h in log["history"]] == [10, 20, 30, 40]
    assert resumed.replay_count == 40 * per_step
    # a run of another kind in the same directory is refused
    with pytest.raises(CheckpointError, match="cannot resume it as 'bc'"):
        train(build_policy("bc", ds, preset="tiny"), ds, None, tmp_path, quick_cfg(steps=50))
    # so is one that would go on with other training settings (the budget may change: steps 40 → 50 above is fine)
    with pytest.raises(CheckpointError, match=r"other settings \(lr 0.003 → 0.01, obs_noise_std 0.0 → 0.5\)"):
        train(load_policy(tmp_path / "last"), ds, None, tmp_path, quick_cfg(steps=50, lr=1e-2, obs_noise_std=0.5))
    assert json.loads((tmp_path / "train_log.json").read_text())["history"][-1]["step"] == 40  # nothing written


def test_resume_reproduces_uninterrupted_run(tmp_path):
    ds = linear_dataset()
    torch.manual_seed(0)
    straight = build_policy("ibc-dfo", ds, preset="tiny")
    torch.manual_seed(0)
    split = build_policy("ibc-dfo", ds, preset="tiny")
    train(straight, ds, None, tmp_path / "a", quick_cfg(steps=40))
    train(split, ds, None, tmp_path / "b", quick_cfg(steps=40, stop_after=20))  # interrupted at step 20
    split = load_policy(tmp_path / "b" / "last")
    train(split, ds, None, tmp_path / "b", quick_cfg(steps=40))
    for (name, p), q in zip(straight.state_dict().items(), split.state_dict().values(), strict=True):
        assert torch.allclose(p, q, atol=1e-6), name


@pytest.mark.parametrize("field, value, message", [
    ("batch_size", 0, "batch_size must be ≥ 1"), ("lr", 0.0, "lr must be a finite number > 0"),
    ("lr", float("nan"), "lr must be a finite number > 0"),
    ("noise_std", -1.0, "noise_std must be a finite number ≥ 0"),
    ("obs_noise_std", float("inf"), "obs_noise_std must be a finite number ≥ 0"),
    ("epochs", -2.0, "epochs must be a finite number ≥ 0"), ("ckpt_every", -1, "ckpt_every must be ≥ 1"),
    ("plateau_min_delta", -1.0, "plateau_min_delta must be"), ("lr_schedule", "step", "lr_schedule must be"),
    ("precision", "float16", r"precision must be one of \['float32', 'bfloat16'\]")])
def test_a_bad_train_config_is_refused_on_construction(field, value, message):
    with pytest.raises(TrainDataError, match=message):
        TrainConfig(steps=10, **{field: value})


def test_bad_datasets_fail_before_training(tmp_path):
    ds = linear_dataset()
    policy = build_policy("bc", ds, preset="tiny")
    with pytest.raises(TrainDataError, match="empty"):
        train(policy, ArrayDataset(torch.zeros(0, 2), torch.zeros(0, 2)), None, tmp_path, quick_cfg())
    with pytest.raises(TrainDataError, match="dimension 3 but the policy expects vector observations of dimension 2"):
        train(policy, ArrayDataset(torch.zeros(10, 3), torch.zeros(10, 2)), None, tmp_path, quick_cfg())
    with pytest.raises(TrainDataError, match="3-d actions but the policy outputs 2-d"):
        train(policy, ArrayDataset(torch.zeros(10, 2), torch.zeros(10, 3)), None, tmp_path, quick_cfg())
    clouds = ArrayDataset({"points": torch.zeros(4, 8, 3), "goal": torch.zeros(4, 8, 3), "tool": torch.zeros(4, 7)},
                          torch.zeros(4, 2))
    with pytest.raises(TrainDataError, match="holds point clouds"):
        train(policy, clouds, None, tmp_path, quick_cfg())
    assert not (tmp_path / "last").exists()
    with pytest.raises(TrainDataError, match="empty"):
        build_policy("bc", ArrayDataset(torch.zeros(0, 2), torch.zeros(0, 2)))


def test_point_cloud_policies_train(tmp_path):
    g = torch.Generator().manual_seed(0)
    n = 64
    centre = torch.rand(n, 1, 3, generator=g)
    obs = {"points": centre + 0.05 * torch.randn(n, 48, 3, generator=g), "goal": torch.rand(n, 24, 3, generator=g),
           "tool": torch.rand(n, 7, generator=g)}
    ds = ArrayDataset(obs, centre[:, 0] * 2 - 1)  # action = where the dough is
    for kind in ("bc", "ibc-dfo"):
        policy = build_policy(kind, ds, preset="tiny", encoder="pointnet2")
        log = train(policy, ds, None, tmp_path / kind, quick_cfg(steps=30, batch_size=16))
        first, last = log["history"][0]["loss"], log["history"][-1]["loss"]
        assert last < first, (kind, first, last)


def test_stored_groupings_train_exactly_as_recomputed_ones(tmp_path):
    from doughlab.policies.batches import with_groupings

    g = torch.Generator().manual_seed(1)
    n = 48
    obs = {"points": torch.rand(n, 40, 3, generator=g), "goal": torch.rand(n, 20, 3, generator=g),
           "tool": torch.rand(n, 7, generator=g)}
    ds = ArrayDataset(obs, torch.rand(n, 3, generator=g) * 2 - 1)
    weights = {}
    for cache in (True, False):
        torch.manual_seed(0)
        policy = build_policy("bc", ds, preset="tiny", encoder="pointnet2")
        log = train(policy, ds, None, tmp_path / str(cache), quick_cfg(steps=6, batch_size=16, cache_grouping=cache))
        assert ("grouping_seconds" in log) == cache
        weights[cache] = policy.state_dict()
    assert all(torch.equal(weights[True][k], weights[False][k]) for k in weights[True])
    stored = with_groupings(policy, ds)
    keys = [k for k in stored.obs if k.startswith("group/")]
    assert keys and all(stored.obs[k].dtype == torch.int32 and len(stored.obs[k]) == n for k in keys)
    assert torch.equal(stored.obs["points"], ds.obs["points"])
    # nothing to store: a vector policy, a plain PointNet
    vec = linear_dataset(20)
    assert with_groupings(build_policy("bc", vec, preset="tiny"), vec) is vec
    assert with_groupings(build_policy("bc", ds, preset="tiny", encoder="pointnet"), ds) is ds


def test_bfloat16_autocast_trains_the_float32_weights_like_float32(tmp_path):
    """Under bfloat16 autocast the loss and every gradient are float32 tensors, the weights stay float32, and a run
    learns what the float32 run learns, to bfloat16's rounding."""
    from doughlab.policies.precision import autocast

    g = torch.Generator().manual_seed(2)
    n = 64
    centre = torch.rand(n, 1, 3, generator=g)
    obs = {"points": centre + 0.05 * torch.randn(n, 48, 3, generator=g), "goal": torch.rand(n, 24, 3, generator=g),
           "tool": torch.rand(n, 7, generator=g)}
    ds = ArrayDataset(obs, centre[:, 0] * 2 - 1)
    losses = {}
    for precision in ("float32", "bfloat16"):
        torch.manual_seed(0)
        policy = build_policy("bc", ds, preset="tiny", encoder="pointnet2")
        batch_obs, batch_act = ds.take(torch.arange(16))
        with autocast(precision):
            loss, _ = policy.loss(batch_obs, batch_act)
        assert loss.dtype == torch.float32
        log = train(policy, ds, None, tmp_path / precision, quick_cfg(steps=40, batch_size=16, precision=precision))
        assert log["train_config"]["precision"] == precision
        assert all(p.dtype == torch.float32 for p in policy.parameters())
        losses[precision] = [h["loss"] for h in log["history"]]
    f32, bf16 = losses["float32"], losses["bfloat16"]
    assert bf16[-1] < 0.5 * bf16[0]  # it learns
    assert bf16[0] == pytest.approx(f32[0], rel=2e-2)  # the same first step, to bfloat16's ~3 digits
    assert bf16[-1] == pytest.approx(f32[-1], rel=0.25, abs=2e-3)
    assert bf16 != f32  # and the matrix products did run in bfloat16
    with autocast("bfloat16"):
        assert (torch.randn(4, 5) @ torch.randn(5, 3)).dtype == torch.bfloat16


def test_cloud_jitter_is_fresh_gaussian_noise_on_the_clouds_alone(tmp_path):
    """``obs_noise_std``: every coordinate of the observed and goal clouds gets N(0, σ) noise, new in each batch;
    the tool vector, the stored observations and a vector observation are left as they were; and a run with it
    trains on other inputs than one without (different losses) from the same seed."""
    from doughlab.policies.train import jitter_clouds

    g = torch.Generator().manual_seed(3)
    obs = {"points": torch.rand(32, 2, 64, 3, generator=g), "goal": torch.rand(32, 48, 3, generator=g),
           "tool": torch.rand(32, 2, 9, generator=g)}
    kept = {k: v.clone() for k, v in obs.items()}
    gen = torch.Generator().manual_seed(0)
    a, b = jitter_clouds(obs, 0.01, gen), jitter_clouds(obs, 0.01, gen)
    assert all(torch.equal(obs[k], kept[k]) for k in obs)  # not in place
    assert torch.equal(a["tool"], obs["tool"])
    for k in ("points", "goal"):
        d = (a[k] - obs[k]).flatten()
        assert d.abs().mean() > 0 and abs(d.mean().item()) < 1e-3 and d.std().item() == pytest.approx(0.01, rel=0.05)
        assert not torch.equal(a[k], b[k])  # drawn afresh for every batch
    vec = torch.rand(4, 2)
    assert jitter_clouds(vec, 0.01, gen) is vec
    one_frame = {k: v[:, 0] if k != "goal" else v for k, v in kept.items()}
    ds = ArrayDataset(one_frame, torch.rand(32, 3, generator=g) * 2 - 1)
    losses = {}
    for std in (0.0, 0.01):
        torch.manual_seed(0)
        policy = build_policy("bc", ds, preset="tiny", encoder="pointnet2")
        log = train(policy, ds, None, tmp_path / str(std), quick_cfg(steps=20, batch_size=16, obs_noise_std=std))
        assert log["train_config"]["obs_noise_std"] == std
        losses[std] = [h["loss"] for h in log["history"]]
    assert losses[0.0][0] != losses[0.01][0]
    assert torch.equal(ds.obs["points"], kept["points"][:, 0])
