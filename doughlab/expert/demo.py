"""One expert demonstration: optimise a plan, then replay it through the env to record what a policy sees.

:func:`make_demo` returns ``(arrays, meta)``: per-step ``points`` (T,n_obs,3), ``goal`` (T,n_goal,3),
``tool`` (T,7), ``action`` (T,3), ``reward`` (T,) — the observation *before* each action — and JSON meta
(configuration, expert score = normalised EMD at the end of the replay, loss and score curves, the
scripted warm start's score, settings).

A *relabelling* spec (``init_actions`` given: another plan, e.g. what a policy did closed loop) starts the
expert from that plan and keeps its first ``fixed_steps`` actions: the expert re-plans from the state the plan
reached at that step (DAgger's expert label, Ross et al. 2011, for an open-loop optimiser). Its episode adds
``labelled`` (T,) — 0 on the kept steps, whose actions are not the expert's, 1 after — and
``meta["relabel"] = {"from_step": …}``; ``init_score`` is then the given plan's score.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from doughlab.expert.batch import optimize_batch
from doughlab.expert.optimize import ExpertResult, ExpertSettings, initial_actions, optimize_actions
from doughlab.tasks import get_preset, load_config


@dataclass(frozen=True)
class DemoSpec:
    """Everything that determines one demonstration: preset name, configuration (dict), seed, settings; for a
    relabelling spec also the given plan ``init_actions`` (T rows of A) and the kept steps ``fixed_steps``."""

    preset: str
    config: dict
    seed: int
    settings: ExpertSettings
    init_actions: tuple[tuple[float, ...], ...] | None = None
    fixed_steps: int = 0

    @property
    def relabels(self) -> bool:
        """True for a relabelling spec (see the module docstring)."""
        return self.init_actions is not None


def replay(config, actions: np.ndarray, preset: str, seed: int = 0, render: bool = False):
    """Play ``actions`` (T,3) open loop in the env; returns (arrays, final info, frames)."""
    from doughlab.tasks.env import RollDoughEnv

    env = RollDoughEnv(preset=preset, config=config, render_mode="rgb_array" if render else None)
    obs, info = env.reset(seed=seed)
    rec: dict[str, list] = {"points": [], "goal": [], "tool": [], "action": [], "reward": []}
    frames = [env.render()] if render else []
    for a in np.asarray(actions, dtype=np.float32):
        for k in ("points", "goal", "tool"):
            rec[k].append(obs[k])
        obs, reward, terminated, truncated, info = env.step(a)
        rec["action"].append(a)
        rec["reward"].append(np.float32(reward))
        if render:
            frames.append(env.render())
        if terminated:
            raise RuntimeError(f"expert replay of {env.config.name} failed: {info.get('sim_error')}")
    return {k: np.stack(v) for k, v in rec.items()}, info, frames


def _record(spec: DemoSpec, result: ExpertResult, batch: int = 1) -> tuple[dict[str, np.ndarray], dict]:
    cfg = load_config(spec.config)
    arrays, info, _ = replay(cfg, result.actions, spec.preset, seed=spec.seed)
    meta = {"config": cfg.to_dict(), "config_name": cfg.name, "seed": spec.seed, "preset": spec.preset,
            "expert_score": float(info["normalized_emd"]), "init_score": result.init_score,
            "loss_curve": result.loss_curve, "best_loss": result.best_loss, "best_iteration": result.best_iteration,
            "score_curve": [list(p) for p in result.score_curve], "settings": asdict(spec.settings),
            "optimize_seconds": round(result.seconds, 3), "batch": batch}
    return mark_relabelled(spec, arrays, meta)


def mark_relabelled(spec: DemoSpec, arrays: dict[str, np.ndarray], meta: dict) -> tuple[dict[str, np.ndarray], dict]:
    """A relabelling spec's episode gets ``labelled`` (T,) and ``meta["relabel"]`` (module docstring); others
    are returned as they are."""
    if spec.relabels:
        arrays["labelled"] = (np.arange(len(arrays["action"])) >= spec.fixed_steps).astype(np.float32)
        meta["relabel"] = {"from_step": int(spec.fixed_steps)}
    return arrays, meta


def make_demo(spec: DemoSpec) -> tuple[dict[str, np.ndarray], dict]:
    """Optimise and replay one demonstration (a picklable top-level function for the executors)."""
    import torch

    torch.set_num_threads(1)
    if spec.relabels:
        return make_demos([spec])[0]
    return _record(spec, optimize_actions(load_config(spec.config), spec.preset, spec.settings, final_score=False))


def make_demos(specs: list[DemoSpec]) -> list[tuple[dict[str, np.ndarray], dict]]:
    """Optimise B demonstrations at once in one batched simulation (:func:`optimize_batch`), then replay each.

    All specs must share preset and settings. ``meta["optimize_seconds"]`` is the batch's time / B.
    """
    import torch

    torch.set_num_threads(1)
    if not specs:
        return []
    if len({(s.preset, s.settings) for s in specs}) != 1:
        raise ValueError("a batch of demonstrations must share one preset and one set of expert settings")
    cfgs = [load_config(s.config) for s in specs]
    init, fixed = None, None
    if any(s.relabels for s in specs):
        p = get_preset(specs[0].preset)
        init = np.stack([np.asarray(s.init_actions, dtype=np.float64) if s.relabels
                         else initial_actions(c, p, s.settings.init) for s, c in zip(specs, cfgs, strict=True)])
        fixed = [s.fixed_steps for s in specs]
    results = optimize_batch(cfgs, specs[0].preset, specs[0].settings, final_score=False, init_actions=init,
                             fixed_steps=fixed)
    return [_record(s, r, len(specs)) for s, r in zip(specs, results, strict=True)]
