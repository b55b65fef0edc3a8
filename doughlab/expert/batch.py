"""The batched expert: B configurations optimised at once in one batched simulation.

One :class:`~doughlab.sim.MPMSim` holds the B scenes (each with its own dough, target and roller), so a
forward/backward pass is one kernel launch per phase for all of them. The loss is the sum of the B
per-scene episode losses; the scenes do not interact, so its gradient with respect to the (B, T, 3)
action tensor is the per-scene gradients side by side, and Adam (element-wise moments) over that tensor
is B independent Adams. Gradient clipping, the finite checks and the best-iterate bookkeeping are per
scene. Plans are scored in a second batched simulation with the env's hard contact (:class:`BatchScorer`),
which gives the same normalised EMD as :func:`~doughlab.expert.optimize.env_score` without the env's
per-step observations.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

import numpy as np
import torch

from doughlab.expert.optimize import (
    ExpertResult,
    ExpertSettings,
    clipped_step,
    env_score,
    expert_settings,
    initial_actions,
    scored_at,
)
from doughlab.tasks import Preset, TaskConfig, TorchTarget, get_preset, load_config, roller_spec, state_loss
from doughlab.tasks.configs import ROLLER_BOUNDS, ROLLER_RADIUS
from doughlab.tasks.losses import final_emd_term
from doughlab.tasks.metric import emd
from doughlab.tasks.rollout import initial_tool_pose
from doughlab.tasks.scene import dough_particles


class _BatchScenes:
    """B configurations' dough, roller start and targets in one batched simulator (softness given)."""

    def __init__(self, configs: Sequence[TaskConfig | str | dict], preset: str | Preset, softness: float,
                 device: str | None = "cpu", dtype: str | None = None):
        from doughlab.sim import MPMSim, SimState, default_device

        if len(configs) < 1:
            raise ValueError("a batch needs at least one configuration")
        self.configs = [load_config(c) for c in configs]
        self.preset = p = get_preset(preset)
        self.B = len(self.configs)
        auto = default_device()  # also initialises Warp
        self.sim = MPMSim(p.sim_config(device=device or auto, dtype=dtype), [roller_spec(softness)],
                          n_particles=p.n_particles, batch=self.B)
        self.device, self.dtype = self.sim.torch_device, self.sim.torch_dtype
        self.x0_np = [dough_particles(c, p.n_particles) for c in self.configs]
        x0 = torch.tensor(np.stack(self.x0_np), dtype=self.dtype, device=self.device)
        self.state0 = SimState.at_rest(x0)
        poses = [initial_tool_pose(c) for c in self.configs]
        self.center0 = torch.tensor(np.stack([c for c, _ in poses]), dtype=self.dtype, device=self.device)
        self.yaw0 = torch.tensor([c.roller_yaw for c in self.configs], dtype=self.dtype, device=self.device)

    def poses(self, actions: torch.Tensor):
        """Roller kinematics of actions (B,T,3): pos (T·S+1,B,3), quat (T·S+1,B,4)."""
        from doughlab.sim import rolling_pin_poses

        a = actions.to(self.device, self.dtype).transpose(0, 1)  # (T,B,3)
        pos, quat, *_ = rolling_pin_poses(self.center0, self.yaw0, a, self.preset.action_scale,
                                          self.preset.substeps, ROLLER_RADIUS, bounds=ROLLER_BOUNDS)
        return pos, quat

    def _check(self, actions: torch.Tensor) -> None:
        if tuple(actions.shape) != (self.B, self.preset.horizon, 3):
            raise ValueError(f"actions must have shape {(self.B, self.preset.horizon, 3)}, got "
                             f"{tuple(actions.shape)}")


class BatchRollout(_BatchScenes):
    """The differentiable episodes of B configurations (soft contact: the preset's ``opt_softness``)."""

    def __init__(self, configs: Sequence[TaskConfig | str | dict], preset: str | Preset = "quick",
                 device: str | None = "cpu", dtype: str | None = None):
        p = get_preset(preset)
        super().__init__(configs, p, p.opt_softness, device, dtype)
        self.targets = [TorchTarget.build(c, p, self.dtype, self.device) for c in self.configs]
        self._emd_rng = np.random.default_rng(0)  # subsamples of the optional final-EMD loss term

    def losses(self, actions: torch.Tensor, timings: dict[str, float] | None = None) -> torch.Tensor:
        """Per-scene episode loss Σ_{t=1..T} L_task (B,) of actions (B,T,3) (differentiable).

        ``timings``: adds the seconds spent in the simulation (``forward``) and the loss (``loss``)."""
        from doughlab.sim import simulate

        self._check(actions)
        t0 = time.perf_counter()
        pos, quat = self.poses(actions)
        xs = simulate(self.sim, self.state0, pos[:, :, None], quat[:, :, None])  # (T+1,B,N,3)
        t1 = time.perf_counter()
        S = self.preset.substeps
        tp, tq = pos[::S], quat[::S]
        out = [state_loss(xs[:, b], tp[:, b], tq[:, b], self.targets[b], self.preset)["loss"][1:].sum()
               + final_emd_term(xs[-1, b], self.targets[b], self.preset, self._emd_rng) for b in range(self.B)]
        if timings is not None:
            timings["forward"] = timings.get("forward", 0.0) + t1 - t0
            timings["loss"] = timings.get("loss", 0.0) + time.perf_counter() - t1
        return torch.stack(out).to(actions.dtype)


class BatchScorer(_BatchScenes):
    """Env score (normalised EMD of the final state, hard contact) of B plans in one batched simulation."""

    def __init__(self, configs: Sequence[TaskConfig | str | dict], preset: str | Preset = "quick",
                 device: str | None = "cpu"):
        p = get_preset(preset)
        super().__init__(configs, p, p.env_softness, device)
        self.targets_np = [TorchTarget.build(c, p, self.dtype, self.device).particles.cpu().numpy()
                           .astype(np.float64) for c in self.configs]
        self.d0 = [emd(x0, t, p.emd_samples, c.seed) for x0, t, c in zip(self.x0_np, self.targets_np,
                                                                         self.configs, strict=True)]

    def scores(self, actions: np.ndarray) -> np.ndarray:
        """Normalised EMD (B,) of plans (B,T,3) played open loop (clipped to [−1, 1], as the env does)."""
        from doughlab.sim import SimulationError

        a = np.clip(np.asarray(actions, dtype=np.float64), -1.0, 1.0)
        self._check(a)
        p, S = self.preset, self.preset.substeps
        with torch.no_grad():
            pos, quat = self.poses(torch.as_tensor(a))
            self.sim.set_state(self.state0)
            self.sim.steps_taken = 0
            try:
                for t in range(p.horizon):
                    self.sim.step(pos[t * S:(t + 1) * S + 1, :, None], quat[t * S:(t + 1) * S + 1, :, None])
            except SimulationError:  # one scene failed: score each in the env (the failed one gets NaN)
                return np.array([env_score(c, a[b], p) for b, c in enumerate(self.configs)])
            x = self.sim.positions().cpu().numpy()
        return np.array([(d0 - emd(x[b], t, p.emd_samples, c.seed)) / d0
                         for b, (d0, t, c) in enumerate(zip(self.d0, self.targets_np, self.configs, strict=True))])


def _clip_per_scene(grad: torch.Tensor, max_norm: float) -> None:
    """Scale each scene's gradient (B,T,3) to norm ≤ max_norm, as clip_grad_norm_ does for one."""
    norm = grad.flatten(1).norm(dim=1)
    grad.mul_((max_norm / (norm + 1e-6)).clamp(max=1.0)[:, None, None])


def _frozen_mask(fixed_steps: Sequence[int] | None, B: int, T: int) -> torch.Tensor | None:
    """(B, T) bool: the steps each scene keeps as given (None when none is kept)."""
    if fixed_steps is None:
        return None
    fixed = np.asarray(fixed_steps)
    if fixed.shape != (B,) or not np.issubdtype(fixed.dtype, np.integer) or (fixed < 0).any() or (fixed >= T).any():
        raise ValueError(f"fixed_steps must be {B} integers in [0, {T - 1}], got {list(fixed_steps)}")
    return torch.as_tensor(np.arange(T)[None] < fixed[:, None]) if fixed.any() else None


def optimize_batch(configs: Sequence[TaskConfig | str | dict], preset: str | Preset = "quick",
                   settings: ExpertSettings | None = None, device: str | None = "cpu",
                   final_score: bool = True,
                   callback: Callable[[int, np.ndarray, np.ndarray | None], None] | None = None,
                   timings: dict[str, float] | None = None, init_actions: np.ndarray | None = None,
                   fixed_steps: Sequence[int] | None = None) -> list[ExpertResult]:
    """Optimise the action sequences of B configurations at once; one :class:`ExpertResult` per configuration.

    The same algorithm as :func:`~doughlab.expert.optimize_actions`, per scene: Adam, clip to [−1, 1],
    best iterate by loss or by env score. ``seconds`` of each result is the batch's wall time / B.
    ``callback(iteration, losses (B,), scores (B,) or None)`` is called after every iteration's bookkeeping.
    ``timings``: a dict that gets the batch's seconds by phase: ``setup`` (building the simulators),
    ``forward`` (simulation), ``loss``, ``backward`` (loss + simulation adjoints), ``score`` (env scoring).
    ``init_actions`` (B,T,3): the plans to start from (default: each configuration's ``settings.init`` plan);
    ``fixed_steps`` (B,): scene b keeps its first ``fixed_steps[b]`` actions as given and optimises the rest
    (their gradient is zeroed before Adam, whose update of a never-nonzero gradient is exactly 0) — the expert
    re-planning from a state another plan reached (``doughlab demos relabel``).
    """
    tm = timings if timings is not None else {}
    p = get_preset(preset)
    s = settings or expert_settings(p)
    if s.select not in ("loss", "score"):
        raise ValueError(f"select must be 'loss' or 'score', got {s.select!r}")
    t0 = time.perf_counter()
    rollout = BatchRollout(configs, s.loss_preset(p), device=device)
    cfgs, B = rollout.configs, rollout.B
    if init_actions is None:
        a0 = np.stack([initial_actions(c, p, s.init) for c in cfgs])  # (B,T,3)
    else:
        a0 = np.clip(np.asarray(init_actions, dtype=np.float64), -1.0, 1.0)
        rollout._check(a0)
    frozen = _frozen_mask(fixed_steps, B, p.horizon)
    scorer = BatchScorer(cfgs, p, device=device)
    actions = torch.tensor(a0, dtype=rollout.dtype, requires_grad=True)
    opt = torch.optim.Adam([actions], lr=s.lr)
    curves: list[list[float]] = [[] for _ in range(B)]
    best_loss, best_it, best = np.full(B, np.inf), np.full(B, -1), a0.copy()
    tm["setup"] = tm.get("setup", 0.0) + time.perf_counter() - t0

    def score(plans: np.ndarray) -> np.ndarray:
        ts = time.perf_counter()
        out = scorer.scores(plans)
        tm["score"] = tm.get("score", 0.0) + time.perf_counter() - ts
        return out

    init_score = score(a0)
    scores: list[list[tuple[int, float]]] = [[] for _ in range(B)]
    best_score, best_score_it, best_by_score = init_score.copy(), np.zeros(B, dtype=int), a0.copy()
    for it in range(s.iterations + 1):
        opt.zero_grad()
        losses = rollout.losses(actions, tm)
        values = losses.detach().cpu().numpy().astype(float)
        bad = ~np.isfinite(values)
        if bad.any():
            raise FloatingPointError(f"expert loss became {values[bad][0]} at iteration {it} for "
                                     f"{cfgs[int(np.argmax(bad))].name}")
        current = actions.detach().cpu().numpy().copy()
        for b in range(B):
            curves[b].append(float(values[b]))
            if values[b] < best_loss[b]:
                best_loss[b], best_it[b], best[b] = values[b], it, current[b]
        sc = None
        if scored_at(it, s.iterations, s.score_every):
            sc = score(current if s.select == "score" else best)
            for b in range(B):
                scores[b].append((it, float(sc[b])))
                if s.select == "score" and sc[b] > best_score[b]:
                    best_score[b], best_score_it[b], best_by_score[b] = sc[b], it, current[b]
        if callback:
            callback(it, values, sc)
        if it == s.iterations:
            break
        tb = time.perf_counter()
        losses.sum().backward()
        tm["backward"] = tm.get("backward", 0.0) + time.perf_counter() - tb
        finite = torch.isfinite(actions.grad).flatten(1).all(1)
        if not finite.all():
            raise FloatingPointError(f"expert gradient is not finite at iteration {it} for "
                                     f"{cfgs[int((~finite).nonzero()[0, 0])].name}")
        if frozen is not None:
            actions.grad[frozen] = 0.0
        if s.grad_clip:
            _clip_per_scene(actions.grad, s.grad_clip)
        clipped_step(opt, actions, s.reset_at_bounds)
    if s.select == "score" and s.score_every:
        best, best_it, final = best_by_score, best_score_it, best_score
        best_loss = np.array([curves[b][best_it[b]] for b in range(B)])
    elif final_score:
        final = score(best)
        for b in range(B):
            scores[b].append((s.iterations, float(final[b])))
    else:
        final = np.full(B, np.nan)
    seconds = (time.perf_counter() - t0) / B
    return [ExpertResult(actions=best[b].astype(np.float32), loss_curve=curves[b], best_loss=float(best_loss[b]),
                         best_iteration=int(best_it[b]), score=float(final[b]), init_score=float(init_score[b]),
                         score_curve=scores[b], seconds=seconds) for b in range(B)]


__all__ = ["BatchRollout", "BatchScorer", "optimize_batch"]
