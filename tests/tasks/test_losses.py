"""Task loss terms, rollout_loss gradients against finite differences, scripted press-and-roll."""

import numpy as np
import pytest
import torch

from doughlab.tasks import Rollout, get_rollout, rollout_loss, scripted_actions, state_loss
from doughlab.tasks.configs import train_configs


@pytest.fixture(scope="module")
def cfg():
    return train_configs()[62]


@pytest.fixture(scope="module")
def r64(cfg):
    return Rollout(cfg, "tiny", dtype="float64", device="cpu")


def test_loss_terms_vanish_at_the_target(r64):
    tgt = r64.target
    far = torch.tensor([[0.3, 0.5, 0.3]], dtype=torch.float64)
    q = torch.tensor([[0.0, 0.0, 0.0, 1.0]], dtype=torch.float64)
    at = state_loss(tgt.particles[None], far, q, tgt, "tiny")
    assert float(at["density_loss"]) == pytest.approx(0.0, abs=1e-12)
    assert float(at["sdf_loss"]) < 1e-6
    # contact: squared gap between the roller (axis along x at y = 0.5, radius 0.03) and the nearest particle
    x = tgt.particles.numpy()
    seg = np.clip(x[:, 0] - 0.3, -0.15, 0.15) + 0.3
    gap = (np.sqrt((x[:, 0] - seg) ** 2 + (x[:, 1] - 0.5) ** 2 + (x[:, 2] - 0.3) ** 2) - 0.03).min()
    assert float(at["contact_loss"]) == pytest.approx(gap ** 2, rel=1e-9)
    touching = state_loss(tgt.particles[None], tgt.particles[:1] + torch.tensor([[0.0, 0.02, 0.0]]), q, tgt,
                          "tiny")
    assert float(touching["contact_loss"]) == 0.0
    start = state_loss(r64.state0.x, r64.center0, r64.quat0, tgt, "tiny")
    assert 1.0 < float(start["density_loss"]) <= 2.0  # sphere and disc barely overlap
    assert float(start["loss"]) == pytest.approx(float(10 * start["density_loss"] + 10 * start["sdf_loss"]
                                                       + start["contact_loss"]), rel=1e-9)


def test_rollout_loss_gradient_matches_finite_differences(cfg, r64):
    rng = np.random.default_rng(0)
    a0 = torch.tensor(0.9 * scripted_actions(cfg, "tiny") + rng.uniform(-0.05, 0.05, (10, 3))).clamp(-1, 1)
    a = a0.clone().requires_grad_(True)
    loss = rollout_loss(cfg, a, preset="tiny", dtype="float64", device="cpu")
    loss.backward()
    assert a.grad is not None and a.grad.shape == (10, 3) and a.grad.abs().sum() > 0
    eps = 1e-5
    for _ in range(3):
        v = torch.tensor(rng.normal(size=(10, 3)))
        v /= v.norm()
        with torch.no_grad():
            fd = (r64.loss(a0 + eps * v) - r64.loss(a0 - eps * v)).item() / (2 * eps)
        assert (a.grad * v).sum().item() == pytest.approx(fd, rel=2e-3, abs=1e-4)
    assert loss.item() == pytest.approx(r64.loss(a0).item(), rel=1e-12)


def test_rollout_is_cached(cfg):
    a = get_rollout(cfg, "tiny", device="cpu")
    assert get_rollout(cfg.to_dict(), "tiny", device="cpu") is a


def test_press_and_roll_lowers_loss_and_raises_emd(cfg):
    from doughlab.tasks.metric import normalized_emd

    r = get_rollout(cfg, "tiny", device="cpu")
    with torch.no_grad():
        roll = r.run(torch.tensor(scripted_actions(cfg, "tiny"), dtype=torch.float32))
        noop = r.run(torch.zeros(10, 3))
    tgt = r.target.particles
    assert float(roll.terms["loss"][-1]) < 0.7 * float(roll.terms["loss"][0])
    assert float(roll.loss) < 0.8 * float(noop.loss)
    assert normalized_emd(roll.x[0], roll.x[-1], tgt) > 0.3
    assert abs(normalized_emd(noop.x[0], noop.x[-1], tgt)) < 0.05
    # the roller went down and flattened the dough: 95 % of it below 1.5 disc thicknesses
    assert np.percentile(roll.x[-1, :, 1].numpy(), 95) < 0.075 < np.percentile(roll.x[0, :, 1].numpy(), 95)


def test_bad_actions_are_rejected(cfg):
    r = get_rollout(cfg, "tiny", device="cpu")
    with pytest.raises(ValueError, match=r"\[-1, 1\]"):
        r.loss(torch.full((10, 3), 1.5))
    with pytest.raises(ValueError, match="NaN"):
        r.loss(torch.full((10, 3), float("nan")))
    with pytest.raises(ValueError, match=r"\(10, 3\)"):
        r.loss(torch.zeros(4, 3))


def test_final_emd_loss_is_the_emd_and_its_gradient_points_the_cloud_at_the_target(r64):
    from doughlab.tasks.losses import final_emd_loss
    from doughlab.tasks.metric import emd

    tgt = r64.target
    d = torch.tensor([0.3, 0.0, 0.4], dtype=torch.float64)  # far beyond the cloud's size (0.1)
    x = (tgt.particles + d).requires_grad_(True)
    n = min(256, len(x))
    loss = final_emd_loss(x, tgt, n, np.random.default_rng(0))
    # W1 of a translated cloud is |d|, up to the two independent subsamples' mismatch
    assert loss.item() == pytest.approx(0.5, abs=0.02)
    assert loss.item() == pytest.approx(emd(x.detach(), tgt.particles, n), abs=0.02)
    loss.backward()
    g = x.grad.sum(0)
    assert torch.allclose(g, d / d.norm(), atol=0.02)  # descending it moves every particle towards the target
    assert int((x.grad.abs().sum(1) > 0).sum()) == n  # only the subsample carries gradient


def test_the_emd_weight_adds_the_final_states_emd_to_the_episode_loss(cfg):
    import dataclasses

    from doughlab.tasks import get_preset
    from doughlab.tasks.metric import emd
    from doughlab.tasks.presets import LossWeights

    p = get_preset("tiny")
    with_emd = dataclasses.replace(p, weights=dataclasses.replace(p.weights, emd=100.0))
    a = torch.as_tensor(scripted_actions(cfg, "tiny"), dtype=torch.float64)
    r_emd = Rollout(cfg, with_emd, dtype="float64")
    base, extra = Rollout(cfg, p, dtype="float64").run(a), r_emd.run(a)
    assert torch.equal(base.terms["loss"], extra.terms["loss"])  # the per-step terms are PL's
    added = float(extra.loss - base.loss) / 100.0
    assert added == pytest.approx(emd(base.x[-1], r_emd.target.particles, p.emd_samples), rel=0.15)
    with pytest.raises(ValueError, match="≥ 0"):
        LossWeights(emd=-1.0)
