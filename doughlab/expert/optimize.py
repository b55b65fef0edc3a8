"""The expert: Adam over the action sequence through the differentiable simulator (seed §3.1, PL).

    a ← clip(a − Adam(∇ₐ Σₜ L_task(sₜ) + λ L_contact(sₜ)), −1, 1),   keep the best iterate by loss.

The loss is :func:`doughlab.tasks.rollout_loss` (soft roller contact, softness 666, as PlasticineLab
optimises). The optimisation starts from the scripted press-and-roll plan (``init="scripted"``) or from
zero actions (``init="zero"``, PL's choice). The score of a plan is the normalised EMD of its final
state in the gymnasium env (hard contact), i.e. what a policy is measured by.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from typing import Literal

import numpy as np
import torch

from doughlab.tasks import Preset, TaskConfig, get_preset, get_rollout, load_config, scripted_actions


@dataclass(frozen=True)
class ExpertSettings:
    """Trajectory-optimisation settings.

    iterations: Adam steps; lr: Adam learning rate (actions live in [−1, 1]); init: ``scripted`` warm
    start or ``zero``; score_every: score in the env the plan every this many iterations (0: only at
    the end) for the score curve; select: keep the best iterate by ``loss`` (PlasticineLab) or by env
    ``score`` among the scored iterates (the soft-contact loss and the hard-contact score disagree
    in places; see README "Expert"); grad_clip: max gradient norm (0 = off); emd_weight: weight of the final
    state's EMD to the target added to PlasticineLab's loss (``LossWeights.emd``; 0, the default, is PL's loss;
    README "Expert", "The EMD term"); softness: the roller contact softness of the optimised episodes (None: the
    preset's ``opt_softness``, PlasticineLab's 666; 0: the env's hard contact; README "Expert", "Contact softness");
    reset_at_bounds: after each clipped step, zero Adam's first moment where it points out of [−1, 1] from an action
    at the bound (projected Adam: a component the loss pushes against the bound starts back at once when the
    gradient turns, instead of first unwinding its momentum; README "Expert", "Momentum at the bounds").
    """

    iterations: int = 1000
    lr: float = 0.005
    init: Literal["scripted", "zero"] = "scripted"
    score_every: int = 0
    select: Literal["loss", "score"] = "loss"
    grad_clip: float = 0.0
    emd_weight: float = 0.0
    softness: float | None = None
    reset_at_bounds: bool = False

    def __post_init__(self) -> None:
        if self.iterations < 0 or self.score_every < 0:
            raise ValueError(f"iterations and score_every must be ≥ 0, got {self.iterations} and {self.score_every}")
        if not (self.lr > 0 and np.isfinite(self.lr)):
            raise ValueError(f"lr must be a finite number > 0, got {self.lr}")
        if not (self.grad_clip >= 0 and np.isfinite(self.grad_clip)):
            raise ValueError(f"grad_clip must be a finite number ≥ 0, got {self.grad_clip}")
        if not (self.emd_weight >= 0 and np.isfinite(self.emd_weight)):
            raise ValueError(f"emd_weight must be a finite number ≥ 0, got {self.emd_weight}")
        if self.softness is not None and not (self.softness >= 0 and np.isfinite(self.softness)):
            raise ValueError(f"softness must be a finite number ≥ 0, got {self.softness}")

    def loss_preset(self, preset: Preset) -> Preset:
        """``preset`` with this expert's loss: the EMD term's weight and the contact softness set, the rest the
        preset's (``preset`` itself when neither differs)."""
        out = preset
        if self.emd_weight != preset.weights.emd:
            out = replace(out, weights=replace(out.weights, emd=float(self.emd_weight)))
        if self.softness is not None and self.softness != preset.opt_softness:
            out = replace(out, opt_softness=float(self.softness))
        return out


# The paper's settings at paper scale; cheaper ones, measured, at quick/tiny (see README "Expert").
EXPERT_SETTINGS: dict[str, ExpertSettings] = {
    "paper": ExpertSettings(iterations=1000, lr=0.005),
    # 20: where the held-out score curve flattens (0.75–0.79 from 20 to 60 iterations; README "Expert")
    "quick": ExpertSettings(iterations=20, lr=0.05, score_every=3, select="score"),
    "tiny": ExpertSettings(iterations=12, lr=0.1, score_every=3, select="score"),
}


def expert_settings(preset: str | Preset, **overrides) -> ExpertSettings:
    """The default settings of a preset, with overrides (e.g. ``iterations=100``)."""
    name = get_preset(preset).name
    base = EXPERT_SETTINGS.get(name, EXPERT_SETTINGS["quick"])
    return replace(base, **{k: v for k, v in overrides.items() if v is not None})


@dataclass
class ExpertResult:
    """actions (T,3): best plan; loss_curve: loss per iteration (plan before the update);
    best_loss; best_iteration; score: env normalised EMD of the best plan; score_curve:
    [(iteration, score)]; init_score: env score of the initial plan; seconds: wall time."""

    actions: np.ndarray
    loss_curve: list[float]
    best_loss: float
    best_iteration: int
    score: float
    init_score: float
    score_curve: list[tuple[int, float]] = field(default_factory=list)
    seconds: float = 0.0

    def meta(self) -> dict:
        d = asdict(self)
        d.pop("actions")
        return d


def scored_at(it: int, iterations: int, every: int) -> bool:
    """Whether iteration ``it`` of a run of ``iterations`` is scored in the env at ``score_every`` = ``every``: every
    ``every``-th and the last (none for ``every`` = 0; the warm start, iteration 0, is scored apart)."""
    return bool(every) and it > 0 and (it % every == 0 or it == iterations)


def initial_actions(config: TaskConfig, preset: Preset, init: str) -> np.ndarray:
    if init == "scripted":
        return scripted_actions(config, preset)
    if init == "zero":
        return np.zeros((preset.horizon, 3))
    raise ValueError(f"init must be 'scripted' or 'zero', got {init!r}")


def env_score(config: TaskConfig | str | dict, actions: np.ndarray, preset: str | Preset) -> float:
    """Normalised EMD of the final state when ``actions`` (T,3) are played open loop in the env."""
    from doughlab.tasks.env import RollDoughEnv

    env = RollDoughEnv(preset=preset, config=config)
    env.reset(seed=0)
    info = {}
    for a in np.asarray(actions):
        _, _, terminated, truncated, info = env.step(np.clip(a, -1, 1))
        if terminated or truncated:
            break
    return float(info.get("normalized_emd", np.nan))


def clipped_step(opt: torch.optim.Adam, actions: torch.Tensor, reset_at_bounds: bool = False) -> None:
    """One Adam step on ``actions`` (any shape), then the clip to [−1, 1]; with ``reset_at_bounds`` the first moment of
    each component left at a bound is zeroed where it points outwards (the update is −lr·m̂/(√v̂+ε): outwards is
    m < 0 at +1 and m > 0 at −1)."""
    opt.step()
    with torch.no_grad():
        actions.clamp_(-1.0, 1.0)
        if reset_at_bounds:
            m = opt.state[actions]["exp_avg"]
            m[((actions >= 1.0) & (m < 0)) | ((actions <= -1.0) & (m > 0))] = 0.0


def optimize_actions(config: TaskConfig | str | dict, preset: str | Preset = "quick",
                     settings: ExpertSettings | None = None, device: str | None = "cpu",
                     callback: Callable[[int, float], None] | None = None, final_score: bool = True) -> ExpertResult:
    """Optimise the action sequence of one configuration; returns the best plan and its curves.

    final_score=False skips the final env replay (``score`` is then NaN; callers that replay anyway).
    """
    cfg, p = load_config(config), get_preset(preset)
    s = settings or expert_settings(p)
    t0 = time.perf_counter()
    rollout = get_rollout(cfg, s.loss_preset(p), device=device)
    a0 = initial_actions(cfg, p, s.init)
    actions = torch.tensor(a0, dtype=rollout.dtype, requires_grad=True)
    opt = torch.optim.Adam([actions], lr=s.lr)
    if s.select not in ("loss", "score"):
        raise ValueError(f"select must be 'loss' or 'score', got {s.select!r}")
    best_loss, best_it, best = float("inf"), -1, a0.copy()
    curve: list[float] = []
    init_score = env_score(cfg, a0, p)
    scores: list[tuple[int, float]] = []
    best_score, best_score_it, best_by_score = init_score, 0, a0.copy()
    for it in range(s.iterations + 1):
        opt.zero_grad()
        loss = rollout.loss(actions)
        value = float(loss.detach())
        if not np.isfinite(value):
            raise FloatingPointError(f"expert loss became {value} at iteration {it} for {cfg.name}")
        curve.append(value)
        current = actions.detach().cpu().numpy().copy()
        if value < best_loss:
            best_loss, best_it, best = value, it, current
        if callback:
            callback(it, value)
        if scored_at(it, s.iterations, s.score_every):
            scores.append((it, env_score(cfg, current if s.select == "score" else best, p)))
            if s.select == "score" and scores[-1][1] > best_score:
                best_score, best_score_it, best_by_score = scores[-1][1], it, current
        if it == s.iterations:
            break
        loss.backward()
        if not torch.isfinite(actions.grad).all():
            raise FloatingPointError(f"expert gradient is not finite at iteration {it} for {cfg.name}")
        if s.grad_clip:
            torch.nn.utils.clip_grad_norm_([actions], s.grad_clip)
        clipped_step(opt, actions, s.reset_at_bounds)
    if s.select == "score" and s.score_every:
        best, best_it, score = best_by_score, best_score_it, best_score
        best_loss = curve[best_it]
    else:
        score = env_score(cfg, best, p) if final_score else float("nan")
        if final_score:
            scores.append((s.iterations, score))
    return ExpertResult(actions=best.astype(np.float32), loss_curve=curve, best_loss=best_loss, best_iteration=best_it,
                        score=score, init_score=init_score, score_curve=scores, seconds=time.perf_counter() - t0)
