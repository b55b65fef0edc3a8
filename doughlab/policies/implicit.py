"""Implicit behavioural cloning (Florence et al. 2021; seed §Energy-based Policy Learning).

The policy is â = argminₐ E_θ(o, a) with E_θ(o, a) = MLP([feature(o), a]) over normalized actions.
The observation is encoded once per batch row and tiled over its candidate actions; the first layer is
split as W·[f, a] = W_f·f + W_a·a so the feature part is also computed once (same function).

Training: InfoNCE — softmax cross-entropy that picks the expert action among N negatives:
    L = mean_i [ E(oᵢ, aᵢ) + log( e^{−E(oᵢ,aᵢ)} + Σⱼ e^{−E(oᵢ,ãᵢʲ)} ) ]
(:func:`info_nce_loss`; temperature 1).

- ``ibc-dfo`` (:class:`DFOPolicy`): uniform negatives (seed: batch 100, 256 negatives); inference by the
  derivative-free optimizer (``samplers.dfo_optimize``; ``dfo.proposal="gmm"`` for the paper's EM mixture).
- ``ibc-langevin`` (:class:`LangevinPolicy`): negatives = final states of Langevin chains started from
  uniform noise or, for a fraction ``replay_fraction``, from a replay buffer of past chain states (seed);
  gradient penalty on the final states; inference = Langevin with ``inference_steps_factor``× the
  training steps from uniform noise, then the lowest-energy chain. The chains' ∇ₐE of a ReLU energy is
  computed by hand (:meth:`EnergyMLP.energy_grad`, equal to autograd's), other activations by autograd.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from doughlab.policies.base import Obs, Policy, register
from doughlab.policies.ema import check_decay
from doughlab.policies.encoders import EncoderConfig, activation_module, mlp
from doughlab.policies.samplers import (
    DFOConfig,
    EnergyFn,
    GradFn,
    LangevinConfig,
    check_grid,
    dfo_optimize,
    gradient_penalty,
    grid_argmin,
    langevin_sample,
    uniform_actions,
)
from doughlab.policies.setting import Setting

CANDIDATE_BUDGET = 1 << 18  # inference: at most this many (observation, candidate) pairs at once


def info_nce_loss(energies: Tensor, positive_index: int = 0, temperature: float = 1.0) -> Tensor:
    """InfoNCE over ``energies (B, 1+N)`` whose column ``positive_index`` is the expert action."""
    target = torch.full((energies.shape[0],), positive_index, dtype=torch.long, device=energies.device)
    return F.cross_entropy(-energies / temperature, target)


class EnergyMLP(nn.Module):
    """E(f, a) = MLP([f, a]) → scalar, with the first layer split into W_f·f (once per row) + W_a·a."""

    def __init__(self, feature_dim: int, action_dim: int, hidden: tuple[int, ...], activation: str):
        super().__init__()
        self.first_f = nn.Linear(feature_dim, hidden[0])
        self.first_a = nn.Linear(action_dim, hidden[0], bias=False)
        self.rest = nn.Sequential(activation_module(activation), *mlp([*hidden, 1], activation))

    def project(self, feats: Tensor) -> Tensor:
        """``feats (B, F)`` → ``(B, H₀)``: the observation's share of the first layer."""
        return self.first_f(feats)

    def energy(self, proj: Tensor, actions: Tensor) -> Tensor:
        """Energies ``(B, K)`` of candidates ``actions (B, K, A)`` given ``proj (B, H₀)``."""
        return self.rest(proj.unsqueeze(1) + self.first_a(actions)).squeeze(-1)

    def forward(self, feats: Tensor, actions: Tensor) -> Tensor:
        return self.energy(self.project(feats), actions)

    @property
    def has_grad_by_hand(self) -> bool:
        """True when every layer after the first is a Linear or a ReLU (the last one is the scalar ``Linear(·, 1)`` by
        construction): :meth:`energy_grad` applies."""
        return all(isinstance(m, (nn.Linear, nn.ReLU)) for m in self.rest)

    @torch.no_grad()
    def energy_grad(self, proj: Tensor, actions: Tensor) -> Tensor:
        """∇ₐE ``(B, K, A)`` of the candidates ``actions (B, K, A)`` given ``proj (B, H₀)``, by hand (ReLU MLPs).

        The backward pass autograd would run — ∇ through each Linear is g·W, through each ReLU
        ``threshold_backward`` on its output — without recording a graph or computing the energies'
        last layer: the same arithmetic in the same order, so the same values to the bit (test), at a
        fraction of the overhead on small chains (Langevin: 30–60 steps per action)."""
        *body, last = self.rest
        h = proj.unsqueeze(1) + self.first_a(actions)
        relu_out = []
        for m in body:
            h = m(h)
            relu_out.append(h if isinstance(m, nn.ReLU) else None)
        g = last.weight.expand(*h.shape[:-1], -1)  # ∂E/∂h of the last hidden layer, (B, K, H)
        for m, out in zip(reversed(body), reversed(relu_out), strict=True):
            g = g @ m.weight if out is None else torch.ops.aten.threshold_backward(g, out, 0)
        return g @ self.first_a.weight


@dataclass
class EnergyConfig:
    """Energy MLP widths/activation (IBC: dense MLP, width 256–512, ReLU)."""

    hidden: tuple[int, ...] = (256, 256, 256)
    activation: str = "relu"


class ImplicitPolicy(Policy):
    """Shared parts of the two IBC variants: energy model, InfoNCE."""

    def __init__(self, spec, action_dim, normalizer, config):
        super().__init__(spec, action_dim, normalizer, config)
        self.energy = EnergyMLP(self.feature_dim, action_dim, tuple(config.energy.hidden), config.energy.activation)
        check_grid(config.inference_grid, action_dim)
        self._init_ema()

    def energy_fn(self, feats: Tensor):
        """Closure ``actions (B,K,A) → energies (B,K)`` for features ``(B, F)`` (encoded once)."""
        return self.energy_fns(feats)[0]

    def energy_fns(self, feats: Tensor) -> tuple[EnergyFn, GradFn | None]:
        """The closures ``actions (B,K,A) →`` energies ``(B,K)`` and ``→`` ∇ₐE ``(B,K,A)`` by hand (None where
        the energy MLP is not a ReLU one: autograd then) for features ``(B, F)``, projected once."""
        proj = self.energy.project(feats)
        grad_fn = (lambda actions: self.energy.energy_grad(proj, actions)) if self.energy.has_grad_by_hand else None
        return (lambda actions: self.energy.energy(proj, actions)), grad_fn

    def negatives(self, feats: Tensor, generator) -> Tensor:
        """Negative actions ``(B, N, A)`` for the detached features ``feats (B, F)``."""
        raise NotImplementedError

    def _sample(self, feats: Tensor, generator=None) -> Tensor:
        """The learner's own inference sampler: normalized actions ``(B, A)`` for features ``(B, F)``."""
        raise NotImplementedError

    def _act(self, feats: Tensor, generator=None) -> Tensor:
        points = self.config.inference_grid
        if not points:
            return self._sample(feats, generator)
        out = []  # the diagnostic: the energy's minimum over a grid instead of the sampler's answer
        for f in feats.split(max(1, CANDIDATE_BUDGET // points ** self.action_dim)):
            out.append(grid_argmin(self.energy_fn(f), f.shape[0], self.action_dim, points, f.device,
                                   chunk=max(1, CANDIDATE_BUDGET // f.shape[0])))
        return torch.cat(out)

    def loss(self, obs: Obs, action: Tensor, generator: torch.Generator | None = None):
        x, _ = self.prepare_obs(obs)
        pos = self.prepare_action(action).unsqueeze(1)  # (B, 1, A)
        feats = self.encoder(x)
        negs = self.negatives(feats.detach(), generator)  # (B, N, A)
        e_fn = self.energy_fn(feats)
        candidates = torch.cat([pos, negs], dim=1)  # (B, 1+N, A), the expert action first
        energies = e_fn(candidates)
        loss = info_nce_loss(energies, 0, self.config.temperature)
        metrics = {"info_nce": loss.item(),
                   "acc": (energies.detach().argmin(-1) == 0).float().mean().item()}
        return self.extra_loss(e_fn, candidates, loss, metrics)

    def extra_loss(self, e_fn, candidates: Tensor, loss: Tensor, metrics: dict[str, float]):
        """Hook for additional loss terms on the InfoNCE candidates ``(B, 1+N, A)``."""
        return loss, metrics


# ----------------------------------------------------------------------------------------------------
# DFO variant
# ----------------------------------------------------------------------------------------------------
@dataclass
class DFOPolicyConfig:
    """``ibc-dfo`` hyper-parameters. Seed/IBC: 256 uniform negatives; DFO 16,384 samples × 3 iterations."""

    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    energy: EnergyConfig = field(default_factory=EnergyConfig)
    setting: Setting = field(default_factory=Setting)  # the energy is over the whole flat chunk (H·A)
    n_negatives: int = 256
    temperature: float = 1.0
    dfo: DFOConfig = field(default_factory=DFOConfig)
    ema_decay: float = 0.0  # > 0: predict with an EMA of the weights (``policies.ema``; diffusion's default 0.995)
    inference_grid: int = 0  # > 0: act by the energy's minimum over this many points per dimension (a diagnostic)

    def __post_init__(self) -> None:
        check_decay(self.ema_decay)
        check_grid(self.inference_grid)


@register
class DFOPolicy(ImplicitPolicy):
    """IBC with uniform negatives and derivative-free inference."""

    kind = "ibc-dfo"
    config_cls = DFOPolicyConfig

    def negatives(self, feats: Tensor, generator) -> Tensor:
        return uniform_actions(feats.shape[0], self.config.n_negatives, self.action_dim, generator, self.device)

    def _sample(self, feats: Tensor, generator=None) -> Tensor:
        out = []
        for f in feats.split(max(1, CANDIDATE_BUDGET // self.config.dfo.n_samples)):
            best, _, _ = dfo_optimize(self.energy_fn(f), f.shape[0], self.action_dim, self.config.dfo,
                                      generator, f.device)
            out.append(best)
        return torch.cat(out)


# ----------------------------------------------------------------------------------------------------
# Langevin variant
# ----------------------------------------------------------------------------------------------------
@dataclass
class LangevinPolicyConfig:
    """``ibc-langevin`` hyper-parameters.

    IBC: 8 negatives, 100 chain steps (inference ×2), gradient penalty weight 1 with margin 1 (the
    ``paper`` preset uses these). Seed: a replay buffer of past chain states initialises new chains.
    Defaults here were picked with the toy studies (``doughlab toy``): on the step function 8 negatives
    or the gradient penalty leave the jumps blurred as much as MSE BC's, 32 negatives without penalty
    place them between the two bracketing training samples (README, "Toy studies").
    """

    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    energy: EnergyConfig = field(default_factory=EnergyConfig)
    setting: Setting = field(default_factory=Setting)  # the energy is over the whole flat chunk (H·A)
    n_negatives: int = 32
    temperature: float = 1.0
    langevin: LangevinConfig = field(default_factory=LangevinConfig)
    inference_steps_factor: float = 2.0
    inference_samples: int = 64  # chains at inference; the lowest-energy final state is the action
    grad_penalty_weight: float = 0.0  # IBC: 1.0
    grad_margin: float = 1.0
    replay_size: int = 10000  # 0 disables the replay buffer
    replay_fraction: float = 0.5  # share of training chains started from the buffer
    uniform_negatives: float = 0.0  # share of the negatives left uniform in the box, no chain (DFO's); 0: IBC's
    ema_decay: float = 0.0  # > 0: predict with an EMA of the weights (``policies.ema``; diffusion's default 0.995)
    inference_grid: int = 0  # > 0: act by the energy's minimum over this many points per dimension (a diagnostic)

    def __post_init__(self) -> None:
        check_decay(self.ema_decay)
        check_grid(self.inference_grid)
        if not 0.0 <= self.uniform_negatives < 1.0:  # also refuses NaN
            raise ValueError(f"uniform_negatives is a share of the negatives in [0, 1), got {self.uniform_negatives!r}")


@register
class LangevinPolicy(ImplicitPolicy):
    """IBC with Langevin-MCMC negatives and Langevin inference."""

    kind = "ibc-langevin"
    config_cls = LangevinPolicyConfig

    def __init__(self, spec, action_dim, normalizer, config: LangevinPolicyConfig):
        super().__init__(spec, action_dim, normalizer, config)
        # replay buffer of past chain states (normalized actions); training state, not weights
        self.register_buffer("replay", torch.zeros(config.replay_size, action_dim), persistent=False)
        self.replay_count = 0

    def negatives(self, feats: Tensor, generator) -> Tensor:
        cfg, batch = self.config, feats.shape[0]
        n_uniform = round(cfg.uniform_negatives * cfg.n_negatives)
        chains = self._chain_negatives(feats, cfg.n_negatives - n_uniform, generator)
        if not n_uniform:
            return chains
        return torch.cat([chains, uniform_actions(batch, n_uniform, self.action_dim, generator, self.device)], 1)

    def _chain_negatives(self, feats: Tensor, n: int, generator) -> Tensor:
        """``n`` negatives per row: Langevin chains from uniform noise or the replay buffer."""
        cfg, batch = self.config, feats.shape[0]
        init = uniform_actions(batch, n, self.action_dim, generator, self.device)
        filled = min(self.replay_count, cfg.replay_size)
        if filled > 0 and cfg.replay_fraction > 0:
            use = torch.rand(batch, n, generator=generator, device=self.device) < cfg.replay_fraction
            pick = torch.randint(filled, (batch, n), generator=generator, device=self.device)
            init = torch.where(use.unsqueeze(-1), self.replay[pick], init)
        energy_fn, grad_fn = self.energy_fns(feats)
        negs = langevin_sample(energy_fn, init, cfg.langevin, generator=generator, grad_fn=grad_fn)
        self._push_replay(negs.reshape(-1, self.action_dim))
        return negs

    def _push_replay(self, states: Tensor) -> None:
        size = self.config.replay_size
        if size <= 0:
            return
        states = states[-size:]
        idx = (torch.arange(len(states), device=states.device) + self.replay_count) % size
        self.replay[idx] = states.detach()
        self.replay_count += len(states)

    def extra_loss(self, e_fn, candidates, loss, metrics):
        # IBC: the penalty is taken at the expert action and the final chain states
        if self.config.grad_penalty_weight > 0:
            gp = gradient_penalty(e_fn, candidates, self.config.grad_margin)
            metrics["grad_penalty"] = gp.item()
            loss = loss + self.config.grad_penalty_weight * gp
        return loss, metrics

    def _sample(self, feats: Tensor, generator=None) -> Tensor:
        cfg = self.config
        steps = max(1, round(cfg.langevin.n_steps * cfg.inference_steps_factor))
        out = []
        for f in feats.split(max(1, CANDIDATE_BUDGET // cfg.inference_samples)):
            init = uniform_actions(f.shape[0], cfg.inference_samples, self.action_dim, generator, f.device)
            e_fn, grad_fn = self.energy_fns(f)
            final = langevin_sample(e_fn, init, cfg.langevin, n_steps=steps, generator=generator, grad_fn=grad_fn)
            with torch.no_grad():
                e = e_fn(final)
            out.append(torch.gather(final, 1, e.argmin(-1)[:, None, None].expand(-1, 1, self.action_dim))[:, 0])
        return torch.cat(out)

    # training state kept with "last/" checkpoints
    def train_state(self) -> dict:
        return {"replay": self.replay.cpu().clone(), "replay_count": self.replay_count}

    def load_train_state(self, state: dict) -> None:
        self.replay.copy_(state["replay"].to(self.replay.device))
        self.replay_count = int(state["replay_count"])
