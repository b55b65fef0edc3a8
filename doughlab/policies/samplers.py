"""Action samplers for energy-based policies, all in normalized action units ([−1, 1]^A).

An ``energy_fn`` maps candidate actions ``(B, K, A)`` to energies ``(B, K)`` (lower = better); the
observation is already folded in (see ``implicit.py``: it is encoded once and tiled over candidates).

- :func:`uniform_actions`: U(−1, 1) candidates (IBC's negatives for the DFO variant).
- :func:`dfo_optimize`: the derivative-free optimizer of the paper's Algorithm 1 / IBC — energies →
  softmax → resample with replacement → add N(0, σ) → clip → σ ← Kσ, repeated; then an argmin over the
  energies of the *current* samples (the official IBC code pairs the last probabilities with the
  perturbed samples, i.e. the wrong ones). ``proposal="gmm"`` replaces resample+noise by the paper's
  Gaussian mixture fitted by weighted EM (:func:`fit_gmm`), with variance floor σ².
- :func:`langevin_sample`: chains aᵏ = clip(aᵏ⁻¹ − Δ), Δ clipped per step; ``noise_mode="paper"``:
  Δ = λₖ(g·∇ₐE + s·ω) (seed/IBC: noise ∝ λ, not a sampler, IBC issue #6); ``noise_mode="true"``:
  Δ = λₖ g ∇ₐE − √(2 λₖ g) s·ω, the unadjusted Langevin algorithm for p ∝ exp(−E) with step η = λₖ g
  (with g = 1 the noise is the textbook √(2λ)); ω ~ N(0, 1). λₖ decays polynomially.
- :func:`gradient_penalty`: IBC's mean(max(0, ‖∇ₐE‖∞ − margin)²).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

EnergyFn = Callable[[Tensor], Tensor]
GradFn = Callable[[Tensor], Tensor]  # actions (B, K, A) → ∇ₐE (B, K, A), e.g. ``EnergyMLP.energy_grad`` by hand


def uniform_actions(batch: int, n: int, action_dim: int, generator: torch.Generator | None = None,
                    device: torch.device | str = "cpu") -> Tensor:
    """``(batch, n, action_dim)`` samples of U(−1, 1)."""
    return torch.rand(batch, n, action_dim, generator=generator, device=device) * 2 - 1


def _randn_like(x: Tensor, generator: torch.Generator | None) -> Tensor:
    return torch.randn(x.shape, generator=generator, device=x.device, dtype=x.dtype)


# ----------------------------------------------------------------------------------------------------
# derivative-free optimizer
# ----------------------------------------------------------------------------------------------------
@dataclass
class DFOConfig:
    """DFO inference. IBC defaults: 16,384 samples, 3 iterations, σ 0.33, shrink 0.5 (``paper`` preset);
    the ``quick`` preset uses fewer samples to fit the CPU latency target."""

    n_samples: int = 16384
    n_iters: int = 3
    sigma_init: float = 0.33
    shrink: float = 0.5
    temperature: float = 1.0
    proposal: str = "resample"  # "resample" (IBC) | "gmm" (seed: Gaussian mixture fitted by EM)
    gmm_components: int = 4
    gmm_em_iters: int = 5


def _resample(samples: Tensor, probs: Tensor, generator: torch.Generator | None) -> Tensor:
    """Multinomial resampling with replacement, ``samples (B,K,A)`` by ``probs (B,K)`` (inverse CDF)."""
    B, K, A = samples.shape
    cdf = probs.cumsum(-1)
    u = torch.rand(B, K, generator=generator, device=samples.device) * cdf[:, -1:]
    idx = torch.searchsorted(cdf, u).clamp_max(K - 1)
    return torch.gather(samples, 1, idx.unsqueeze(-1).expand(-1, -1, A))


def fit_gmm(x: Tensor, w: Tensor, n_components: int, n_iters: int, min_var: float,
            generator: torch.Generator | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """Weighted EM for a diagonal Gaussian mixture per batch row.

    ``x (B,K,A)`` points with weights ``w (B,K)`` (summing to 1) → mixture weights ``(B,M)``, means
    ``(B,M,A)``, variances ``(B,M,A)`` (each ≥ ``min_var``). Means start at weighted picks of ``x``.
    """
    B, K, A = x.shape
    M = n_components
    pick = torch.multinomial(w + 1e-12, M, replacement=K < M, generator=generator)  # (B, M)
    mu = torch.gather(x, 1, pick.unsqueeze(-1).expand(-1, -1, A))
    gvar = (w.unsqueeze(-1) * (x - (w.unsqueeze(-1) * x).sum(1, keepdim=True)).square()).sum(1, keepdim=True)
    var = gvar.expand(B, M, A).clamp_min(min_var).clone()
    pi = torch.full((B, M), 1.0 / M, device=x.device, dtype=x.dtype)
    for _ in range(n_iters):
        # E-step: responsibilities r (B,K,M)
        diff = x.unsqueeze(2) - mu.unsqueeze(1)  # (B,K,M,A)
        logp = -0.5 * (diff.square() / var.unsqueeze(1) + var.unsqueeze(1).log()).sum(-1)
        logp = logp + pi.clamp_min(1e-12).log().unsqueeze(1)
        r = torch.softmax(logp, dim=-1) * w.unsqueeze(-1)  # weighted responsibilities
        # M-step
        nk = r.sum(1).clamp_min(1e-12)  # (B,M)
        pi = nk / nk.sum(-1, keepdim=True)
        mu = torch.einsum("bkm,bka->bma", r, x) / nk.unsqueeze(-1)
        var = torch.einsum("bkm,bkma->bma", r, (x.unsqueeze(2) - mu.unsqueeze(1)).square()) / nk.unsqueeze(-1)
        var = var.clamp_min(min_var)
    return pi, mu, var


def sample_gmm(pi: Tensor, mu: Tensor, var: Tensor, n: int, generator: torch.Generator | None = None) -> Tensor:
    """``n`` samples per batch row ``(B, n, A)`` of the diagonal mixture ``(pi, mu, var)``."""
    comp = torch.multinomial(pi, n, replacement=True, generator=generator)  # (B, n)
    A = mu.shape[-1]
    m = torch.gather(mu, 1, comp.unsqueeze(-1).expand(-1, -1, A))
    s = torch.gather(var, 1, comp.unsqueeze(-1).expand(-1, -1, A)).sqrt()
    return m + s * _randn_like(m, generator)


def dfo_optimize(energy_fn: EnergyFn, batch: int, action_dim: int, cfg: DFOConfig,
                 generator: torch.Generator | None = None, device: torch.device | str = "cpu",
                 init: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """Minimize ``energy_fn`` over [−1, 1]^A → best ``(B, A)``, final samples ``(B,K,A)``, energies ``(B,K)``.

    The returned best action is the argmin over the energies of the returned (final) samples.
    """
    samples = uniform_actions(batch, cfg.n_samples, action_dim, generator, device) if init is None else init
    sigma = cfg.sigma_init
    for _ in range(cfg.n_iters):
        probs = torch.softmax(-energy_fn(samples) / cfg.temperature, dim=-1)
        if cfg.proposal == "resample":
            samples = _resample(samples, probs, generator)
            samples = samples + sigma * _randn_like(samples, generator)
        elif cfg.proposal == "gmm":
            pi, mu, var = fit_gmm(samples, probs, cfg.gmm_components, cfg.gmm_em_iters, sigma**2, generator)
            samples = sample_gmm(pi, mu, var, samples.shape[1], generator)
        else:
            raise ValueError(f"unknown DFO proposal {cfg.proposal!r}; choose 'resample' or 'gmm'")
        samples = samples.clamp(-1.0, 1.0)
        sigma *= cfg.shrink
    energies = energy_fn(samples)
    best = torch.gather(samples, 1, energies.argmin(-1)[:, None, None].expand(-1, 1, action_dim))[:, 0]
    return best, samples, energies


# ----------------------------------------------------------------------------------------------------
# Langevin dynamics
# ----------------------------------------------------------------------------------------------------
@dataclass
class LangevinConfig:
    """Langevin MCMC. IBC defaults: 100 steps (inference: ×2), λ 0.1 → 1e-5 with power 2, noise 1.0,
    gradient scale 0.5, step clip 0.1·(half range) = 0.1 in normalized units."""

    n_steps: int = 100
    step_init: float = 0.1
    step_final: float = 1e-5
    step_power: float = 2.0
    noise_scale: float = 1.0
    gradient_scale: float = 0.5
    delta_clip: float = 0.1  # max |Δ| per step and dimension; <= 0 disables
    noise_mode: str = "paper"  # "paper" (seed/IBC: noise ∝ λ) | "true" (ULA: noise √(2λg))


def polynomial_schedule(k: int, n_steps: int, init: float, final: float, power: float) -> float:
    """λₖ = (init − final)·(1 − k/(n−1))^power + final for k = 0 … n−1 (IBC's PolynomialSchedule)."""
    frac = 1.0 - k / max(n_steps - 1, 1)
    return (init - final) * frac**power + final


def energy_gradient(energy_fn: EnergyFn, a: Tensor, create_graph: bool = False) -> tuple[Tensor, Tensor]:
    """Energies ``(B,K)`` and ∇ₐE ``(B,K,A)`` at ``a``; the graph to parameters is kept if ``create_graph``."""
    # works under no_grad and inference_mode too (a caller's inference tensors are copied out of it)
    with torch.inference_mode(False), torch.enable_grad():
        if not a.requires_grad:
            a = (a.clone() if a.is_inference() else a.detach()).requires_grad_(True)
        e = energy_fn(a)
        (g,) = torch.autograd.grad(e.sum(), a, create_graph=create_graph)
    return e, g


def langevin_sample(energy_fn: EnergyFn, init: Tensor, cfg: LangevinConfig, n_steps: int | None = None,
                    generator: torch.Generator | None = None, grad_fn: GradFn | None = None) -> Tensor:
    """Run Langevin chains from ``init (B,K,A)`` for ``n_steps`` (default ``cfg.n_steps``) → ``(B,K,A)``.

    Chains are detached from the energy's parameters (no gradient flows through the sampler). ``grad_fn``
    gives ∇ₐE directly (the same values as autograd's, without building a graph); None: autograd on
    ``energy_fn``.
    """
    n = cfg.n_steps if n_steps is None else n_steps
    if cfg.noise_mode not in ("paper", "true"):
        raise ValueError(f"unknown Langevin noise_mode {cfg.noise_mode!r}; choose 'paper' or 'true'")
    a = init.detach().clone()
    g_scale = cfg.gradient_scale
    for k in range(n):
        lam = polynomial_schedule(k, n, cfg.step_init, cfg.step_final, cfg.step_power)
        grad = energy_gradient(energy_fn, a)[1] if grad_fn is None else grad_fn(a)
        noise = _randn_like(a, generator) * cfg.noise_scale
        if cfg.noise_mode == "paper":
            delta = lam * (g_scale * grad + noise)
        else:
            delta = lam * g_scale * grad - math.sqrt(2 * lam * g_scale) * noise
        if cfg.delta_clip > 0:
            delta = delta.clamp(-cfg.delta_clip, cfg.delta_clip)
        a = (a - delta.detach()).clamp(-1.0, 1.0)
    return a


def gradient_penalty(energy_fn: EnergyFn, actions: Tensor, margin: float = 1.0) -> Tensor:
    """IBC's gradient penalty mean(max(0, ‖∇ₐE‖∞ − margin)²), differentiable w.r.t. the energy's parameters."""
    _, grad = energy_gradient(energy_fn, actions.detach().requires_grad_(True), create_graph=True)
    return torch.relu(grad.abs().amax(-1) - margin).square().mean()
