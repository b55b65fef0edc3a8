"""InfoNCE, DFO, Langevin and the gradient penalty on energies with known answers."""

import math

import pytest
import torch

from doughlab.policies.implicit import EnergyMLP, info_nce_loss
from doughlab.policies.samplers import (
    DFOConfig,
    LangevinConfig,
    dfo_optimize,
    energy_gradient,
    fit_gmm,
    gradient_penalty,
    langevin_sample,
    polynomial_schedule,
)


def test_info_nce_matches_hand_computed_value():
    # row 1: E = [1, 2, 3], positive first:  1 + log(e^-1 + e^-2 + e^-3)
    # row 2: E = [0.5, -1, 0], positive first: 0.5 + log(e^-0.5 + e^1 + e^0)
    energies = torch.tensor([[1.0, 2.0, 3.0], [0.5, -1.0, 0.0]])
    row1 = 1 + math.log(math.exp(-1) + math.exp(-2) + math.exp(-3))
    row2 = 0.5 + math.log(math.exp(-0.5) + math.exp(1) + math.exp(0))
    assert row1 == pytest.approx(0.407606, abs=1e-6)
    assert float(info_nce_loss(energies)) == pytest.approx((row1 + row2) / 2, abs=1e-6)
    # the positive in another column
    assert float(info_nce_loss(energies[:1], positive_index=2)) == pytest.approx(
        3 + math.log(math.exp(-1) + math.exp(-2) + math.exp(-3)), abs=1e-6)


@pytest.mark.parametrize("proposal", ["resample", "gmm"])
def test_dfo_finds_minimum_of_known_energy(proposal):
    target = torch.tensor([[0.3, -0.55, 0.8], [-0.7, 0.1, 0.0]])  # one minimum per batch row

    def energy(a):  # (B, K, 3) -> (B, K), minimum 0 at target
        return 50 * (a - target[:, None, :]).square().sum(-1)

    cfg = DFOConfig(n_samples=2048, n_iters=5, proposal=proposal)
    best, samples, energies = dfo_optimize(energy, 2, 3, cfg, torch.Generator().manual_seed(0))
    assert best.shape == (2, 3)
    assert (best - target).abs().max() < 0.03
    # the returned action is the argmin over the *final* samples' energies (aligned, not off by one)
    assert torch.allclose(energy(best[:, None, :])[:, 0], energies.min(-1).values)
    assert samples.abs().max() <= 1.0


def test_dfo_multimodal_energy_keeps_a_mode():
    # two equally deep wells at ±0.6: the optimum lands in one of them, not between
    def energy(a):
        return 40 * torch.minimum((a - 0.6).square(), (a + 0.6).square()).sum(-1)

    best, _, _ = dfo_optimize(energy, 64, 1, DFOConfig(n_samples=512), torch.Generator().manual_seed(1))
    assert ((best.abs() - 0.6).abs() < 0.05).all()


def test_gmm_em_recovers_two_weighted_clusters():
    g = torch.Generator().manual_seed(0)
    x = torch.cat([torch.randn(1, 400, 2, generator=g) * 0.05 + 0.5,
                   torch.randn(1, 400, 2, generator=g) * 0.05 - 0.5], 1)
    w = torch.cat([torch.full((1, 400), 3.0), torch.full((1, 400), 1.0)], 1)
    w = w / w.sum()
    pi, mu, var = fit_gmm(x, w, 2, 20, 1e-6, g)
    order = mu[0, :, 0].argsort(descending=True)
    assert torch.allclose(mu[0, order], torch.tensor([[0.5, 0.5], [-0.5, -0.5]]), atol=0.02)
    assert torch.allclose(pi[0, order], torch.tensor([0.75, 0.25]), atol=0.02)
    assert torch.allclose(var[0].sqrt(), torch.full((2, 2), 0.05), atol=0.01)


def test_polynomial_schedule_endpoints():
    assert polynomial_schedule(0, 100, 0.1, 1e-5, 2.0) == pytest.approx(0.1)
    assert polynomial_schedule(99, 100, 0.1, 1e-5, 2.0) == pytest.approx(1e-5)
    assert polynomial_schedule(50, 101, 0.1, 0.0, 2.0) == pytest.approx(0.025)


def _gaussian_energy(mu, s):
    return lambda a: ((a - mu).square() / (2 * s * s)).sum(-1)


def test_langevin_true_scaling_samples_known_gaussian():
    mu, s = 0.2, 0.15
    cfg = LangevinConfig(n_steps=800, step_init=5e-4, step_final=5e-4, gradient_scale=1.0, noise_scale=1.0,
                         delta_clip=0.0, noise_mode="true")
    init = torch.rand(1, 8000, 1, generator=torch.Generator().manual_seed(0)) * 2 - 1
    a = langevin_sample(_gaussian_energy(mu, s), init, cfg, generator=torch.Generator().manual_seed(1))
    # ULA's stationary variance for this step: s²/(1 − η/(2s²)) (1.1 % above s²)
    assert float(a.mean()) == pytest.approx(mu, abs=0.005)
    assert float(a.var()) == pytest.approx(s * s, rel=0.05)


def test_langevin_paper_scaling_is_not_a_sampler():
    # the paper's noise ∝ λ collapses the chains far below the target variance (IBC issue #6)
    mu, s = 0.2, 0.15
    cfg = LangevinConfig(n_steps=800, step_init=5e-4, step_final=5e-4, gradient_scale=1.0, delta_clip=0.0,
                         noise_mode="paper")
    init = torch.rand(1, 8000, 1, generator=torch.Generator().manual_seed(0)) * 2 - 1
    a = langevin_sample(_gaussian_energy(mu, s), init, cfg, generator=torch.Generator().manual_seed(1))
    assert float(a.mean()) == pytest.approx(mu, abs=0.005)
    assert float(a.var()) < 0.05 * s * s


def test_langevin_respects_bounds_and_step_clip():
    cfg = LangevinConfig(n_steps=1, step_init=10.0, step_final=10.0, delta_clip=0.1)
    init = torch.zeros(1, 100, 2)
    a = langevin_sample(lambda x: 100 * x.sum(-1), init, cfg, generator=torch.Generator().manual_seed(0))
    assert a.abs().max() <= 0.1 + 1e-6
    a = langevin_sample(lambda x: 100 * x.sum(-1), init, LangevinConfig(n_steps=50, delta_clip=0.5))
    assert a.min() >= -1.0 and torch.allclose(a, torch.full_like(a, -1.0))


def test_gradient_penalty_zero_for_lipschitz_one_positive_otherwise():
    a = torch.rand(4, 16, 3) * 2 - 1
    w = torch.nn.Parameter(torch.tensor([1.0, -0.5, 0.25]))
    lipschitz_one = gradient_penalty(lambda x: torch.sin(x) @ w.clamp(-1, 1), a)  # |∂E/∂aᵢ| ≤ 1
    assert lipschitz_one.item() == 0.0
    steep = gradient_penalty(lambda x: 3 * x @ w, a)  # ‖∇E‖∞ = 3 everywhere → (3 − 1)² = 4
    assert steep.item() == pytest.approx(4.0)
    steep.backward()  # differentiable w.r.t. the energy's parameters
    assert w.grad is not None and w.grad.abs().sum() > 0


@pytest.mark.parametrize("hidden", [(16,), (32, 16, 8)])
def test_energy_gradient_by_hand_equals_autograd_to_the_bit(hidden):
    torch.manual_seed(0)
    net = EnergyMLP(feature_dim=10, action_dim=3, hidden=hidden, activation="relu")
    proj = net.project(torch.randn(4, 10))
    a = torch.rand(4, 7, 3) * 2 - 1
    a[0, 0] = 0.0  # some pre-activations at exactly 0 too: ReLU's gradient there is 0 in both
    assert net.has_grad_by_hand
    _, auto = energy_gradient(lambda x: net.energy(proj, x), a)
    hand = net.energy_grad(proj, a)
    assert hand.shape == (4, 7, 3) and auto.abs().sum() > 0
    assert torch.equal(hand, auto)
    # the same chains, step for step, with the hand gradient as with autograd
    cfg = LangevinConfig(n_steps=12)
    chains = [langevin_sample(lambda x: net.energy(proj, x), a, cfg, generator=torch.Generator().manual_seed(1),
                              grad_fn=g) for g in (None, lambda x: net.energy_grad(proj, x))]
    assert torch.equal(*chains) and not torch.equal(chains[0], a)


def _langevin_policy(activation: str):
    from doughlab.policies import make_policy
    from doughlab.policies.base import Normalizer, ObsSpec
    from doughlab.policies.implicit import EnergyConfig

    g = torch.Generator().manual_seed(0)
    obs, act = torch.rand(16, 4, generator=g), torch.rand(16, 2, generator=g) * 2 - 1
    torch.manual_seed(0)
    policy = make_policy("ibc-langevin", ObsSpec("vector", dim=4), 2, Normalizer.compute(act, obs), preset="tiny",
                         energy=EnergyConfig((8, 8), activation))
    return policy, obs, act


@pytest.mark.parametrize("activation", ["relu", "silu"])
def test_langevin_policy_same_with_and_without_the_hand_gradient(activation, monkeypatch):
    """The hand gradient is used for ReLU energies only, and changes no number: training negatives and loss,
    inference actions."""
    policy, obs, act = _langevin_policy(activation)
    assert policy.energy.has_grad_by_hand == (activation == "relu")
    assert (policy.energy_fns(obs[:3])[1] is None) == (activation == "silu")

    def run():
        policy.replay.zero_()
        policy.replay_count = 0  # the replay buffer starts empty both times
        loss, _ = policy.loss(obs, act, torch.Generator().manual_seed(2))
        return loss.detach(), policy.predict(obs[:5], generator=torch.Generator().manual_seed(3))

    by_default = run()
    monkeypatch.setattr(type(policy.energy), "has_grad_by_hand", property(lambda self: False))
    with_autograd = run()
    assert torch.equal(by_default[0], with_autograd[0]) and torch.equal(by_default[1], with_autograd[1])


def test_langevin_uniform_negatives_are_left_where_drawn():
    from doughlab.policies import ArrayDataset, build_policy
    from doughlab.policies.implicit import LangevinPolicyConfig
    from doughlab.policies.presets import default_config

    g = torch.Generator().manual_seed(0)
    data = ArrayDataset(torch.randn(40, 4, generator=g), torch.rand(40, 3, generator=g) * 2 - 1)
    base = default_config("ibc-langevin", "tiny")
    feats = torch.randn(5, 8)
    mixed = build_policy("ibc-langevin", data, preset="tiny",
                         config=LangevinPolicyConfig(**{**base.__dict__, "uniform_negatives": 0.5}))
    n = base.n_negatives
    proj = torch.nn.Linear(8, mixed.feature_dim)
    with torch.no_grad():
        f = proj(feats)
        negs = mixed.negatives(f, torch.Generator().manual_seed(1))
    assert negs.shape == (5, n, 3) and mixed.replay_count == 5 * (n - n // 2)  # only the chains are replayed
    # the uniform half is the generator's next uniform draw, untouched by a chain
    gen = torch.Generator().manual_seed(1)
    mixed_again = build_policy("ibc-langevin", data, preset="tiny",
                               config=LangevinPolicyConfig(**{**base.__dict__, "uniform_negatives": 0.5}))
    mixed_again.load_state_dict(mixed.state_dict())
    with torch.no_grad():
        mixed_again._chain_negatives(f, n - n // 2, gen)
    assert torch.equal(negs[:, n - n // 2:], torch.rand(5, n // 2, 3, generator=gen) * 2 - 1)
    assert base.uniform_negatives == 0.0  # IBC's: every negative a chain's end
    with pytest.raises(ValueError, match="uniform_negatives"):
        LangevinPolicyConfig(uniform_negatives=1.0)


def test_langevin_noise_mode_is_checked_on_construction():
    # a JSON override `noise_mode=true` arrives as the bool True: one clear error before any training
    for bad in (True, "ULA", None):
        with pytest.raises(ValueError, match="unknown Langevin noise_mode"):
            LangevinConfig(noise_mode=bad)
    from doughlab.policies.base import override_config
    from doughlab.policies.presets import default_config

    cfg = override_config(default_config("ibc-langevin", "tiny"), {"langevin.noise_mode": "true"}, "ibc-langevin")
    assert cfg.langevin.noise_mode == "true"
    with pytest.raises(Exception, match="unknown Langevin noise_mode True"):
        override_config(default_config("ibc-langevin", "tiny"), {"langevin.noise_mode": True}, "ibc-langevin")
