"""Diffusion policy: DDPM training, DDIM sampling on the modes, EMA weights, checkpoints, action chunks."""

import dataclasses

import pytest
import torch

from doughlab.policies import (
    ArrayDataset,
    BCPolicy,
    CheckpointError,
    DiffusionConfig,
    DiffusionPolicy,
    TrainConfig,
    build_policy,
    default_config,
    get_setting,
    load_policy,
    train,
)
from doughlab.policies.diffusion import kde_mode, mean_shift
from doughlab.policies.overrides import OverrideError, apply_overrides, parse_overrides


def bimodal_dataset(n=256, seed=0):
    """x ∈ [−1, 1]; the action is +0.7 or −0.7 at random (two modes, their mean 0 is never valid)."""
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, 1, generator=g) * 2 - 1
    sign = torch.randint(2, (n, 1), generator=g).float() * 2 - 1
    return ArrayDataset(x, 0.7 * sign)


def fit(policy, ds, steps, lr=2e-3, batch=64, seed=0):
    """A bare training loop (AdamW + EMA updates); returns the per-step losses."""
    opt = torch.optim.AdamW([p for p in policy.parameters() if p.requires_grad], lr=lr)
    g = torch.Generator().manual_seed(seed)
    losses = []
    policy.train()
    for _ in range(steps):
        idx = torch.randint(len(ds), (batch,), generator=g)
        obs, act = ds.take(idx)
        loss, _ = policy.loss(obs, act, generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
        policy.on_train_step()
        losses.append(loss.item())
    return losses


@pytest.fixture(scope="module")
def fitted():
    torch.manual_seed(0)
    ds = bimodal_dataset()
    cfg = dataclasses.replace(default_config("diffusion", "quick"), hidden=(128, 128), ema_decay=0.99)
    policy = build_policy("diffusion", ds, config=cfg)
    losses = fit(policy, ds, 900)
    return policy, ds, losses


def test_loss_decreases_on_a_tiny_fit(fitted):
    _, _, losses = fitted
    first, last = sum(losses[:50]) / 50, sum(losses[-50:]) / 50
    assert last < 0.6 * first, (first, last)


def test_ddim_samples_land_on_the_two_modes(fitted):
    policy, _, _ = fitted
    x = torch.linspace(-1, 1, 400)[:, None]
    a = policy.predict(x, generator=torch.Generator().manual_seed(1))[:, 0]
    hit = ((a - 0.7).abs() < 0.1) | ((a + 0.7).abs() < 0.1)
    assert float(hit.float().mean()) >= 0.85, a
    # both modes are sampled (no collapse onto one, no averaging to 0)
    assert 0.2 <= float((a > 0).float().mean()) <= 0.8
    assert float((a.abs() < 0.3).float().mean()) <= 0.08


def test_ema_weights_differ_from_raw_and_are_what_predict_uses(fitted):
    policy, ds, _ = fitted
    assert int(policy.ema_updates) == 900
    raw = dict(policy.denoiser.named_parameters())
    ema = dict(policy.ema["denoiser"].named_parameters())
    assert raw.keys() == ema.keys()
    assert all(not torch.equal(raw[k], ema[k]) for k in raw)
    obs = ds.obs[:32]
    raw_w, ema_w = raw["out.weight"].detach().clone(), ema["out.weight"].detach().clone()
    with torch.no_grad():
        x, _ = policy.prepare_obs(obs)
        by_raw = policy._act(policy.encoder(x), torch.Generator().manual_seed(5))
        with policy.ema_weights():
            assert torch.equal(policy.denoiser.out.weight, ema_w)
            by_ema = policy._act(policy.encoder(x), torch.Generator().manual_seed(5))
    assert torch.equal(policy.denoiser.out.weight, raw_w)  # swapped back
    pred = policy.predict(obs, generator=torch.Generator().manual_seed(5))
    assert torch.allclose(pred, policy.normalizer.unnormalize_action(by_ema))
    assert not torch.allclose(by_ema, by_raw)


def test_save_load_round_trip_keeps_ema_and_predictions(fitted, tmp_path):
    policy, ds, _ = fitted
    policy.save(tmp_path / "ckpt")
    loaded = load_policy(tmp_path / "ckpt")
    assert isinstance(loaded, DiffusionPolicy) and int(loaded.ema_updates) == 900
    a = policy.predict(ds.obs[:16], generator=torch.Generator().manual_seed(2))
    b = loaded.predict(ds.obs[:16], generator=torch.Generator().manual_seed(2))
    assert torch.equal(a, b)
    for k, v in policy.state_dict().items():
        assert torch.equal(v, loaded.state_dict()[k]), k


def test_checkpoint_of_another_kind_is_refused(tmp_path):
    ds = bimodal_dataset(32)
    build_policy("diffusion", ds, preset="tiny").save(tmp_path / "diff")
    build_policy("bc", ds, preset="tiny").save(tmp_path / "bc")
    with pytest.raises(CheckpointError, match="holds a 'bc' policy, not 'diffusion'"):
        DiffusionPolicy.load(tmp_path / "bc")
    with pytest.raises(CheckpointError, match="holds a 'diffusion' policy, not 'bc'"):
        BCPolicy.load(tmp_path / "diff")


def test_chunked_config_trains_and_predicts_flat_chunks(tmp_path):
    H, A, n = 8, 2, 96
    g = torch.Generator().manual_seed(0)
    x = torch.rand(n, 3, generator=g)
    steps = torch.linspace(0, 1, H)
    chunks = torch.stack([x[:, :1] * steps, -x[:, 1:2] * steps], dim=-1).reshape(n, H * A)  # row-major (H, A)
    ds = ArrayDataset(x, chunks)
    torch.manual_seed(0)
    policy = build_policy("diffusion", ds, preset="tiny", setting=get_setting("single-frame", chunk=H, execute=4))
    assert policy.horizon == H and policy.denoiser_kind == "unet"  # auto: the U-Net from 8 steps on
    log = train(policy, ds, None, tmp_path / "run", TrainConfig(steps=6, batch_size=32, warmup_steps=1,
                                                                 ckpt_every=6, tensorboard=False, progress=False))
    assert int(policy.ema_updates) == 6  # the trainer calls on_train_step after every optimizer step
    assert len(log["history"]) >= 1
    out = policy.predict(x[:5], generator=torch.Generator().manual_seed(0))
    assert out.shape == (5, H * A)
    lo, hi = policy.normalizer.action_low, policy.normalizer.action_high
    assert bool(((out.reshape(5, H * A) >= lo - 1e-5) & (out <= hi + 1e-5)).all())  # clipped a₀ stays in bounds
    loaded = load_policy(tmp_path / "run" / "best")
    assert loaded.horizon == H and loaded.denoiser_kind == "unet"
    assert torch.equal(loaded.predict(x[:5], generator=torch.Generator().manual_seed(0)), out)
    short = build_policy("diffusion", ds, preset="tiny", setting=get_setting("single-frame", chunk=2))
    assert short.denoiser_kind == "mlp" and short.horizon == 2
    with pytest.raises(ValueError, match="not chunks of 3"):
        build_policy("diffusion", ds, preset="tiny", setting=get_setting("single-frame", chunk=3))


@pytest.mark.parametrize("bad", [dict(denoiser="transformer"), dict(inference_steps=0), dict(inference_steps=200),
                                 dict(ema_decay=1.0), dict(unet_channels=(12,)), dict(unet_kernel=4),
                                 dict(beta_schedule="cosine"), dict(prediction="v"), dict(samples=0),
                                 dict(mode_bandwidth=0.0), dict(timestep_spacing="uniform"),
                                 dict(mean_shift_steps=-1), dict(mean_shift_bandwidth=0.0)])
def test_bad_configs_fail_clearly(bad):
    with pytest.raises(ValueError):
        DiffusionConfig(**bad)


@pytest.mark.parametrize("spacing, first, last", [("trailing", 99, 9), ("leading", 90, 0), ("linspace", 99, 0)])
def test_timestep_spacing_sets_where_ddim_starts_and_ends(spacing, first, last):
    from doughlab.policies.diffusion import _schedulers

    _, ddim = _schedulers(DiffusionConfig(inference_steps=10, timestep_spacing=spacing))
    steps = ddim.timesteps.tolist()
    assert (steps[0], steps[-1], len(steps)) == (first, last, 10)


def test_spacing_is_an_inference_override_of_a_trained_checkpoint(fitted, tmp_path):
    policy, _, _ = fitted
    policy.save(tmp_path / "ckpt")
    x = torch.linspace(-1, 1, 400)[:, None]
    loaded = load_policy(tmp_path / "ckpt", overrides={"timestep_spacing": "leading"})
    assert loaded.sampler.timesteps[-1] == 0 and policy.sampler.timesteps[-1] > 0
    a = loaded.predict(x, generator=torch.Generator().manual_seed(1))[:, 0]
    b = policy.predict(x, generator=torch.Generator().manual_seed(1))[:, 0]
    assert not torch.equal(a, b)  # another sampler on the same weights
    assert float((((a - 0.7).abs() < 0.1) | ((a + 0.7).abs() < 0.1)).float().mean()) >= 0.85


@pytest.mark.parametrize("horizon", [1, 5, 8])
def test_denoisers_keep_the_chunk_shape_and_use_time_and_features(horizon):
    from doughlab.policies.temporal_unet import MLPDenoiser, TemporalUNet

    torch.manual_seed(0)
    A, F = 3, 6
    for net in (MLPDenoiser(horizon * A, F, (32, 32), time_dim=16),
                TemporalUNet(horizon, A, F, channels=(16, 32, 32), groups=8, time_dim=16)):
        x, f = torch.randn(4, horizon * A), torch.randn(4, F)
        t = torch.tensor([0, 10, 50, 99])
        out = net(x, t, f)
        assert out.shape == (4, horizon * A)
        assert not torch.allclose(out, net(x, t.flip(0), f))  # depends on t
        assert not torch.allclose(out, net(x, t, f.flip(0)))  # and on the features
        assert torch.allclose(out[1:2], net(x[1:2], t[1:2], f[1:2]), atol=1e-5)  # rows are independent


def _train_args(tmp_path) -> tuple[list[str], object]:
    """``doughlab train diffusion`` arguments (without the budget) on a fresh 3-episode synthetic store, and --out."""
    from doughlab.data import DemoStore
    from doughlab.data.synthetic import synthetic_episode, synthetic_jobs

    store = tmp_path / "store"
    with DemoStore(store, mode="w") as s:
        for job in synthetic_jobs(3, seed=1, steps=(5, 8), n_points=48, n_goal=24):
            r = synthetic_episode(job)
            s.append_episode(job.key, r.arrays, r.meta)
    out = tmp_path / "run"
    return ["train", "diffusion", "--data", str(store), "--out", str(out), "--batch-size", "8", "--ckpt-every", "2",
            "--encoder", "pointnet", "--preset", "tiny", "--val-fraction", "0.34"], out


def test_train_cli_on_a_store_resumes_the_ema(tmp_path):
    import json

    from typer.testing import CliRunner

    from doughlab.cli.main import app

    args, out = _train_args(tmp_path)
    res = CliRunner().invoke(app, [*args, "--steps", "4"])
    assert res.exit_code == 0, res.output
    assert int(load_policy(out / "last").ema_updates) == 4
    res = CliRunner().invoke(app, [*args, "--steps", "6"])  # resumes from last/
    assert res.exit_code == 0, res.output
    last = load_policy(out / "last")
    assert isinstance(last, DiffusionPolicy) and int(last.ema_updates) == 6
    log = json.loads((out / "train_log.json").read_text())
    assert log["kind"] == "diffusion" and log["resumed_at"] == [4] and log["history"][-1]["step"] == 6


def test_kde_mode_picks_a_member_of_the_largest_cluster():
    # batch 0: three draws near +0.5, two near −0.5, one between; batch 1: all in one cluster but one outlier
    c = torch.tensor([[[0.0], [0.51], [-0.5], [0.49], [-0.49], [0.5]],
                      [[0.9], [-0.1], [-0.12], [-0.08], [-0.1], [-0.11]]])
    m = kde_mode(c, bandwidth=0.1)
    assert m.shape == (2, 1)
    assert abs(float(m[0, 0]) - 0.5) <= 0.011 and abs(float(m[1, 0]) + 0.1) <= 0.021
    # the RMS distance makes the bandwidth independent of the chunk's size: tiling a chunk 8× keeps the choice
    assert torch.equal(kde_mode(c.repeat(1, 1, 8), 0.1), m.repeat(1, 8))


def test_mean_shift_moves_the_mode_to_its_own_cluster_mean_not_the_global_one():
    # a cluster of four draws around +0.5 (mean 0.5025) and one of two around −0.5 (mean −0.5), started at a draw
    # of the first; then the same draws as 3-D chunks, started in the smaller cluster
    c = torch.tensor([[[0.47], [0.52], [0.50], [0.52], [-0.49], [-0.51]]])
    m = mean_shift(c[:, 0], c, bandwidth=0.05, steps=20)
    assert abs(float(m[0, 0]) - 0.5025) < 0.002  # near its cluster's mean (the global one is 0.168)
    assert torch.allclose(mean_shift(m, c, 0.05, steps=1), m, atol=1e-5)  # a fixed point: converged
    c3 = c.repeat(1, 1, 3)
    m3 = mean_shift(c3[:, 4], c3, bandwidth=0.05, steps=20)
    assert torch.allclose(m3, torch.full((1, 3), -0.5), atol=1e-4)
    assert torch.equal(mean_shift(c[:, 1], c, 0.05, steps=0), c[:, 1])  # 0 steps: the start itself
    # a huge bandwidth weighs every draw alike: the global mean
    assert abs(float(mean_shift(c[:, 0], c, bandwidth=100.0, steps=1)[0, 0]) - float(c.mean())) < 1e-4


def test_mean_shift_is_an_inference_override_that_refines_the_mode(fitted, tmp_path):
    policy, _, _ = fitted
    policy.save(tmp_path / "ckpt")
    x = torch.linspace(-1, 1, 200)[:, None]
    moded = load_policy(tmp_path / "ckpt", overrides={"samples": 16})
    shifted = load_policy(tmp_path / "ckpt", overrides={"samples": 16, "mean_shift_steps": 10})
    a = moded.predict(x, generator=torch.Generator().manual_seed(1))[:, 0]
    b = shifted.predict(x, generator=torch.Generator().manual_seed(1))[:, 0]
    assert not torch.equal(a, b) and float((a - b).abs().max()) < 0.1  # moved, but within its own cluster
    assert torch.equal((a > 0), (b > 0))  # the same side (mode) for every input


def test_mode_of_several_draws_lands_on_a_mode_more_often_than_one_draw(fitted, tmp_path):
    policy, _, _ = fitted
    policy.save(tmp_path / "ckpt")
    x = torch.linspace(-1, 1, 400)[:, None]
    one = policy.predict(x, generator=torch.Generator().manual_seed(1))[:, 0]
    moded = load_policy(tmp_path / "ckpt", overrides={"samples": 16})
    assert moded.config.samples == 16 and policy.config.samples == 1
    a = moded.predict(x, generator=torch.Generator().manual_seed(1))[:, 0]

    def hit(v):
        return float((((v - 0.7).abs() < 0.1) | ((v + 0.7).abs() < 0.1)).float().mean())

    assert hit(a) >= max(hit(one), 0.97), (hit(a), hit(one))
    assert 0.1 <= float((a > 0).float().mean()) <= 0.9  # still both modes across inputs, not one collapsed
    # the same weights: with samples=1 the loaded policy predicts exactly as the saved one
    same = load_policy(tmp_path / "ckpt", overrides={"samples": 1})
    assert torch.equal(same.predict(x, generator=torch.Generator().manual_seed(1))[:, 0], one)


def test_overrides_name_fields_and_refuse_unknown_ones(fitted, tmp_path):
    policy, _, _ = fitted
    policy.save(tmp_path / "ckpt")
    assert parse_overrides(["samples=16", "mode_bandwidth=0.2", "beta_schedule=linear", "hidden=[8, 8]"]) == {
        "samples": 16, "mode_bandwidth": 0.2, "beta_schedule": "linear", "hidden": [8, 8]}
    cfg = dataclasses.asdict(policy.config)
    assert apply_overrides(cfg, {"encoder.feature_dim": 7}, DiffusionConfig)["encoder"]["feature_dim"] == 7
    assert cfg["encoder"]["feature_dim"] != 7  # a copy
    # a checkpoint saved before a field existed lacks its key: the field can still be set
    old = {k: v for k, v in cfg.items() if k not in ("samples", "mode_bandwidth")}
    assert apply_overrides(old, {"samples": 4}, DiffusionConfig)["samples"] == 4
    with pytest.raises(OverrideError, match="not a nested config"):
        apply_overrides(cfg, {"samples.x": 4}, DiffusionConfig)
    with pytest.raises(OverrideError, match="key=value"):
        parse_overrides(["samples"])
    with pytest.raises(OverrideError, match="no field 'sampels'"):
        load_policy(tmp_path / "ckpt", overrides={"sampels": 16})
    with pytest.raises(OverrideError, match="nested config"):
        load_policy(tmp_path / "ckpt", overrides={"encoder": 3})
    with pytest.raises(OverrideError, match="samples ≥ 1"):
        load_policy(tmp_path / "ckpt", overrides={"samples": 0})
    with pytest.raises(CheckpointError, match="weights do not match"):
        load_policy(tmp_path / "ckpt", overrides={"hidden": [8, 8]})


def test_noise_draws_is_the_loss_of_k_noised_copies_of_each_sample():
    """noise_draws = K gives exactly the K = 1 loss on the batch with each sample repeated K times (the same
    generator: each copy its own ε and t), and its gradient is the mean over the K copies."""
    ds = bimodal_dataset(n=16)
    obs, act = ds.take(torch.arange(16))
    torch.manual_seed(0)
    one = build_policy("diffusion", ds, preset="tiny")
    many = build_policy("diffusion", ds, preset="tiny", noise_draws=4)
    many.load_state_dict(one.state_dict())
    k4, _ = many.loss(obs, act, generator=torch.Generator().manual_seed(3))
    rep, _ = one.loss(obs.repeat_interleave(4, 0), act.repeat_interleave(4, 0),
                      generator=torch.Generator().manual_seed(3))
    assert torch.allclose(k4, rep, rtol=1e-6)
    for policy, loss in ((many, k4), (one, rep)):
        policy.zero_grad()
        loss.backward()
    for (name, p), q in zip(many.named_parameters(), one.parameters(), strict=True):
        if p.grad is not None or q.grad is not None:
            assert torch.allclose(p.grad, q.grad, rtol=1e-4, atol=1e-7), name
    k1, _ = one.loss(obs, act, generator=torch.Generator().manual_seed(3))
    assert not torch.allclose(k4, k1)  # other draws: not the same estimate
    with pytest.raises(ValueError, match="noise_draws"):
        DiffusionConfig(noise_draws=0)


def test_train_from_store_sets_config_fields_and_refuses_to_resume_with_others(tmp_path):
    from typer.testing import CliRunner

    from doughlab.cli.main import app

    args, out = _train_args(tmp_path)
    args = [*args, "--steps", "2"]
    res = CliRunner().invoke(app, [*args, "--policy-set", "noise_draws=3", "--policy-set", "time_dim=8"])
    assert res.exit_code == 0, res.output
    trained = load_policy(out / "last")
    assert (trained.config.noise_draws, trained.config.time_dim) == (3, 8)
    import json

    assert json.loads((out / "train_log.json").read_text())["config_overrides"] == {"noise_draws": 3, "time_dim": 8}
    for bad, says in ((["--policy-set", "noise_draws=5", "--policy-set", "time_dim=8"], "other values"),
                      (["--policy-set", "nope=1"], "no field 'nope'"),
                      (["--policy-set", "setting.chunk=2"], "not a config override")):
        res = CliRunner().invoke(app, [*args, *bad])
        assert res.exit_code != 0 and says in res.output and "Traceback" not in res.output, res.output
    assert load_policy(out / "last").config.noise_draws == 3  # nothing written over
