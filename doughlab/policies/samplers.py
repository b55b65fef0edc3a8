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
- :func:`grid_argmin`: not a sampler but a diagnostic — the energy's minimum over a regular grid of the box,
  refined once: what a perfect search of the learned energy returns (low-dimensional actions only).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from doughlab.errors import DoughlabError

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
NOISE_MODES = ("paper", "true")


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

    def __post_init__(self) -> None:
        if self.noise_mode not in NOISE_MODES:  # a JSON override ``noise_mode=true`` is the bool True: refused here
            raise ValueError(f"unknown Langevin noise_mode {self.noise_mode!r}; choose one of the strings "
                             f"{list(NOISE_MODES)} (quoted in an override: noise_mode='\"true\"')")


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


# ----------------------------------------------------------------------------------------------------
# exhaustive search (a diagnostic: the energy's own minimum, to the grid's resolution)
# ----------------------------------------------------------------------------------------------------
GRID_MAX_CANDIDATES = 1 << 21
"""The most grid points :func:`grid_argmin` accepts per observation (81³ = 531,441 fits; 41⁴ does not)."""
REFINE_POINTS = 9
"""Points per dimension of the local grid, ±one coarse spacing around the coarse minimum."""


class GridSearchError(DoughlabError, ValueError):
    """A grid too large for the action's dimension (points^A above :data:`GRID_MAX_CANDIDATES`)."""


def check_grid(points: int, action_dim: int | None = None) -> None:
    """Raise :class:`GridSearchError` unless ``points`` is 0 (no grid) or ≥ 2 and, given ``action_dim``,
    ``points``^A ≤ :data:`GRID_MAX_CANDIDATES`."""
    if not isinstance(points, int) or isinstance(points, bool) or points < 0 or points == 1:
        raise GridSearchError(f"inference_grid is 0 (the learner's own sampler) or ≥ 2 points per dimension, "
                              f"got {points!r}")
    if points and action_dim is not None and points ** action_dim > GRID_MAX_CANDIDATES:
        raise GridSearchError(f"a {points}-point grid over {action_dim} action dimensions is {points ** action_dim:,} "
                              f"candidates per observation; at most {GRID_MAX_CANDIDATES:,}")


def _unit_grid(points: int, action_dim: int, device: torch.device | str) -> Tensor:
    """The ``points``^A grid of [0, 1]^A → ``(points^A, A)``."""
    t = torch.linspace(0.0, 1.0, points, device=device)
    return torch.cartesian_prod(*[t] * action_dim).reshape(-1, action_dim)


def _argmin_over(energy_fn: EnergyFn, candidates: Tensor, chunk: int) -> Tensor:
    """The lowest-energy rows ``(B, A)`` of ``candidates (B, K, A)``, energies taken ``chunk`` candidates at a time."""
    best_e = best_a = None
    for c in candidates.split(chunk, dim=1):
        e = energy_fn(c)
        i = e.argmin(-1)
        e_min = e.gather(1, i[:, None])[:, 0]
        a_min = c.gather(1, i[:, None, None].expand(-1, 1, c.shape[-1]))[:, 0]
        if best_e is None:
            best_e, best_a = e_min, a_min
        else:
            better = e_min < best_e
            best_e = torch.where(better, e_min, best_e)
            best_a = torch.where(better[:, None], a_min, best_a)
    return best_a


@torch.no_grad()
def grid_argmin(energy_fn: EnergyFn, batch: int, action_dim: int, points: int,
                device: torch.device | str = "cpu", chunk: int = 1 << 16) -> Tensor:
    """The argmin ``(batch, A)`` of ``energy_fn`` over the regular ``points``^A grid of [−1, 1]^A, refined once by a
    :data:`REFINE_POINTS`^A grid over ± one grid spacing around it (clipped to the box): the learned energy's own
    minimum to ~1/(points·REFINE_POINTS) of the box, whatever a sampler would find. Raises :class:`GridSearchError`
    when ``points``^A exceeds :data:`GRID_MAX_CANDIDATES` (a chunk of H actions is H·A dimensions)."""
    check_grid(points, action_dim)
    coarse_grid = (_unit_grid(points, action_dim, device) * 2 - 1).expand(batch, -1, -1)
    coarse = _argmin_over(energy_fn, coarse_grid, chunk)
    h = 2.0 / (points - 1)
    lo, hi = (coarse - h).clamp(-1, 1), (coarse + h).clamp(-1, 1)
    fine = lo.unsqueeze(1) + (hi - lo).unsqueeze(1) * _unit_grid(REFINE_POINTS, action_dim, device)
    return _argmin_over(energy_fn, torch.cat([coarse.unsqueeze(1), fine], 1), chunk)
