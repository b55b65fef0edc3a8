"""Differentiable episodes of the rolling task: :class:`Rollout` and :func:`rollout_loss`.

A :class:`Rollout` builds the simulator once for a (configuration, preset, softness) and can be called
any number of times with new action sequences (what the trajectory optimiser does). The episode loss
is the task loss (:mod:`doughlab.tasks.losses`) summed over the env steps t = 1..T.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
import torch

from doughlab.tasks.configs import ROLLER_BOUNDS, ROLLER_RADIUS, TaskConfig, load_config
from doughlab.tasks.losses import LOSS_TERMS, TorchTarget, final_emd_term, roller_spec, state_loss
from doughlab.tasks.presets import Preset, get_preset
from doughlab.tasks.scene import dough_particles


def check_actions(actions, horizon: int | None = None) -> None:
    """Raise ValueError unless actions (T,3) (or (3,) for one step) are finite and within [−1, 1]."""
    if isinstance(actions, torch.Tensor):
        a = actions.detach().cpu().numpy()
    else:
        a = np.asarray(actions, dtype=float)
    if a.shape[-1:] != (3,):
        raise ValueError(f"actions must have 3 components (roll, yaw, vertical), got shape {a.shape}")
    if horizon is not None and (a.ndim != 2 or a.shape[0] != horizon):
        raise ValueError(f"actions must have shape ({horizon}, 3) for this preset's horizon, got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError("actions contain NaN or inf")
    if np.abs(a).max(initial=0.0) > 1.0 + 1e-6:
        raise ValueError(f"actions must lie in [-1, 1]; got a component of {a.flat[np.abs(a).argmax()]:.4g}")


def initial_tool_pose(config: TaskConfig) -> tuple[np.ndarray, np.ndarray]:
    """Roller centre (3,) and quaternion xyzw (4,) at the start."""
    half = 0.5 * config.roller_yaw
    return np.asarray(config.roller_pos, dtype=float), np.array([0.0, math.sin(half), 0.0, math.cos(half)])


@dataclass
class RolloutResult:
    """x: positions at every env-step boundary (T+1,N,3); terms: loss terms per step (T+1,) each
    (index 0 = initial state); loss: Σ_{t=1..T} terms['loss'][t]; centers (T+1,3), yaws (T+1,) of the
    roller; tool_pos (T+1,3), tool_quat (T+1,4) at the env-step boundaries."""

    x: torch.Tensor
    terms: dict[str, torch.Tensor]
    loss: torch.Tensor
    centers: torch.Tensor
    yaws: torch.Tensor
    tool_pos: torch.Tensor
    tool_quat: torch.Tensor


class Rollout:
    """A reusable differentiable episode for one configuration at one preset.

    softness: roller contact softness (default: the preset's ``opt_softness``, 666); device: sim device
    (None = CUDA if available else CPU); dtype: ``float32``/``float64`` (default: the preset's).
    """

    def __init__(self, config: TaskConfig | str | dict, preset: str | Preset = "quick",
                 softness: float | None = None, device: str | None = None, dtype: str | None = None):
        from doughlab.sim import MPMSim, SimState, default_device

        self.config = load_config(config)
        self.preset = get_preset(preset)
        p = self.preset
        self.softness = p.opt_softness if softness is None else float(softness)
        auto = default_device()  # also initialises Warp (MPMSim(device='cpu') needs it)
        device = device or auto
        self.sim = MPMSim(p.sim_config(device=device, dtype=dtype), [roller_spec(self.softness)],
                          n_particles=p.n_particles)
        self.device, self.dtype = self.sim.torch_device, self.sim.torch_dtype
        x0 = torch.tensor(dough_particles(self.config, p.n_particles), dtype=self.dtype, device=self.device)
        self.state0 = SimState.at_rest(x0[None])
        self.target = TorchTarget.build(self.config, p, self.dtype, self.device)
        c0, q0 = initial_tool_pose(self.config)
        self.center0 = torch.tensor(c0, dtype=self.dtype, device=self.device)[None]
        self.yaw0 = torch.tensor([self.config.roller_yaw], dtype=self.dtype, device=self.device)
        self.quat0 = torch.tensor(q0, dtype=self.dtype, device=self.device)[None]
        self.horizon = p.horizon
        self._emd_rng = np.random.default_rng(0)  # subsamples of the optional final-EMD loss term

    def poses(self, actions: torch.Tensor):
        """Roller kinematics of actions (T,3): pos (T·S+1,3), quat (T·S+1,4), centers (T+1,3), yaws (T+1,)."""
        from doughlab.sim import rolling_pin_poses

        a = actions.to(self.device, self.dtype)[:, None, :]
        pos, quat, centers, yaws, _ = rolling_pin_poses(self.center0, self.yaw0, a, self.preset.action_scale,
                                                        self.preset.substeps, ROLLER_RADIUS, bounds=ROLLER_BOUNDS)
        return pos[:, 0], quat[:, 0], centers[:, 0], yaws[:, 0]

    def run(self, actions: torch.Tensor) -> RolloutResult:
        """Simulate actions (T,3) (differentiable if they require grad) and evaluate the losses."""
        from doughlab.sim import simulate

        if not isinstance(actions, torch.Tensor):
            actions = torch.as_tensor(np.asarray(actions, dtype=np.float64))
        check_actions(actions, self.horizon)
        pos, quat, centers, yaws = self.poses(actions)
        xs = simulate(self.sim, self.state0, pos[:, None, None], quat[:, None, None])[:, 0]  # (T+1,N,3)
        S = self.preset.substeps
        tp, tq = pos[::S], quat[::S]
        terms = state_loss(xs, tp, tq, self.target, self.preset)
        loss = terms["loss"][1:].sum() + final_emd_term(xs[-1], self.target, self.preset, self._emd_rng)
        return RolloutResult(x=xs, terms=terms, loss=loss, centers=centers, yaws=yaws, tool_pos=tp, tool_quat=tq)

    def loss(self, actions: torch.Tensor) -> torch.Tensor:
        """Σ_{t=1..T} task loss of the episode driven by actions (T,3): a scalar tensor."""
        out = self.run(actions).loss
        return out.to(actions.dtype) if isinstance(actions, torch.Tensor) else out


_CACHE: OrderedDict[tuple, Rollout] = OrderedDict()
_CACHE_SIZE = 4


def get_rollout(config: TaskConfig | str | dict, preset: str | Preset = "quick",
                softness: float | None = None, device: str | None = None,
                dtype: str | None = None) -> Rollout:
    """A cached :class:`Rollout` (the last few (config, preset, softness, device, dtype) are kept)."""
    cfg = load_config(config)
    p = get_preset(preset)
    key = (cfg, p, softness, device, dtype)
    if key in _CACHE:
        _CACHE.move_to_end(key)
        return _CACHE[key]
    r = Rollout(cfg, p, softness=softness, device=device, dtype=dtype)
    _CACHE[key] = r
    while len(_CACHE) > _CACHE_SIZE:
        _CACHE.popitem(last=False)
    return r


def rollout_loss(config: TaskConfig | str | dict, actions: torch.Tensor, preset: str | Preset = "quick",
                 softness: float | None = None, device: str | None = None,
                 dtype: str | None = None) -> torch.Tensor:
    """Summed episode task loss of actions (T,3) ∈ [−1,1] (a torch tensor, may require grad).

    Differentiable through the simulator's autograd Function; the simulator is built once per
    (config, preset, softness, device, dtype) and cached. softness defaults to the preset's
    ``opt_softness`` (666, soft contact for optimisation).
    """
    return get_rollout(config, preset, softness, device, dtype).loss(actions)


__all__ = ["Rollout", "RolloutResult", "rollout_loss", "get_rollout", "check_actions", "initial_tool_pose",
           "LOSS_TERMS"]
