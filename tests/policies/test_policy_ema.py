"""EMA of the weights for every policy kind (``policies.ema``): the update's arithmetic, predict's weights,
checkpoints, validation, and the defaults (only diffusion keeps one)."""

import dataclasses

import pytest
import torch

from doughlab.policies import ArrayDataset, build_policy, default_config, load_policy
from doughlab.policies.base import override_config
from doughlab.policies.ema import check_decay
from doughlab.policies.overrides import OverrideError
from doughlab.policies.presets import KINDS


def line_dataset(n=128, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, 2, generator=g) * 2 - 1
    return ArrayDataset(x, 0.5 * x[:, :1] - 0.3 * x[:, 1:])


def sgd_steps(policy, ds, steps, lr=0.05, seed=0):
    """Plain SGD steps with the trainer's hook; returns the raw parameters after each step (head only)."""
    opt = torch.optim.SGD([p for p in policy.parameters() if p.requires_grad], lr=lr)
    g = torch.Generator().manual_seed(seed)
    trail = []
    policy.train()
    for _ in range(steps):
        obs, act = ds.take(torch.randint(len(ds), (32,), generator=g))
        loss, _ = policy.loss(obs, act, generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
        policy.on_train_step()
        trail.append([p.detach().clone() for p in policy.head.parameters()])
    return trail


def bc(decay, ds):
    cfg = dataclasses.replace(default_config("bc", "tiny"), hidden=(16,), ema_decay=decay)
    return build_policy("bc", ds, config=cfg)


def test_the_average_follows_its_formula_step_by_step():
    ds = line_dataset()
    policy = bc(0.9, ds)
    start = [p.detach().clone() for p in policy.head.parameters()]
    trail = sgd_steps(policy, ds, 30)
    expect = start
    for n, raw in enumerate(trail):  # d = min(decay, (1+n)/(10+n)); ema ← d·ema + (1−d)·raw
        d = min(0.9, (1 + n) / (10 + n))
        expect = [d * e + (1 - d) * r for e, r in zip(expect, raw, strict=True)]
    got = list(policy.ema["head"].parameters())
    assert int(policy.ema_updates) == 30
    for e, g in zip(expect, got, strict=True):
        assert torch.allclose(e, g, atol=1e-6)
    assert not torch.allclose(got[0], trail[-1][0])  # the average lags the raw weights


def test_predict_uses_the_average_and_swaps_the_raw_weights_back():
    ds = line_dataset()
    policy = bc(0.95, ds)
    sgd_steps(policy, ds, 40)
    raw_w, ema_w = policy.head[0].weight.detach().clone(), policy.ema["head"][0].weight.detach().clone()
    obs = ds.obs[:16]
    with torch.no_grad():
        x, _ = policy.prepare_obs(obs)
        by_raw = policy.normalizer.unnormalize_action(policy.head(policy.encoder(x)))
        with policy.ema_weights():
            assert torch.equal(policy.head[0].weight, ema_w)  # swapped in
            by_ema = policy.normalizer.unnormalize_action(policy.head(policy.encoder(x)))
    assert torch.equal(policy.head[0].weight, raw_w) and torch.equal(policy.ema["head"][0].weight, ema_w)
    pred = policy.predict(obs)
    assert torch.allclose(pred, by_ema) and not torch.allclose(pred, by_raw)


def test_checkpoints_keep_the_average_and_an_ema_free_config_ignores_it(tmp_path):
    ds = line_dataset()
    policy = bc(0.95, ds)
    sgd_steps(policy, ds, 25)
    policy.save(tmp_path / "ckpt")
    loaded = load_policy(tmp_path / "ckpt")
    assert int(loaded.ema_updates) == 25
    assert torch.equal(loaded.predict(ds.obs[:8]), policy.predict(ds.obs[:8]))
    # the same checkpoint read with the EMA turned off predicts with the raw weights
    raw = load_policy(tmp_path / "ckpt", overrides={"ema_decay": 0.0})
    assert not raw.has_ema and "ema_updates" not in raw.state_dict()
    with torch.no_grad():
        x, _ = policy.prepare_obs(ds.obs[:8])
        expect = policy.normalizer.unnormalize_action(policy.head(policy.encoder(x)))
    assert torch.allclose(raw.predict(ds.obs[:8]), expect)


def test_no_average_by_default_except_for_diffusion():
    ds = line_dataset()
    for kind in KINDS:
        cfg = default_config(kind, "tiny")
        policy = build_policy(kind, ds, config=cfg)
        assert policy.has_ema == (kind == "diffusion"), kind
        assert any(k.startswith("ema.") for k in policy.state_dict()) == (kind == "diffusion"), kind
        # and every kind keeps one when asked: an average of each submodule that has weights
        on = build_policy(kind, ds, config=dataclasses.replace(cfg, ema_decay=0.99))
        assert on.has_ema and set(on.ema) == {n for n, m in on.named_children()
                                               if n != "ema" and next(m.parameters(), None) is not None}, kind


@pytest.mark.parametrize("decay", [1.0, -0.1, float("nan"), "0.9"])
def test_a_bad_decay_is_refused_naming_the_field(decay):
    with pytest.raises(ValueError, match="ema_decay"):
        check_decay(decay)
    for kind in KINDS:
        with pytest.raises(OverrideError, match="ema_decay"):
            override_config(default_config(kind, "quick"), {"ema_decay": decay}, kind)
