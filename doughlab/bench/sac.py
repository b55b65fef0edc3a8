"""``doughlab bench sac``: SAC's environment steps per second, where they go, against issue 11's 50 on 2 cores.

A fresh SAC run of ``steps`` environment steps (:func:`doughlab.rl.train_sac`, the preset's settings with the given
ones replaced; held-out evaluations and checkpoints off during training, a final evaluation on ``eval_configs``
held-out configurations after it, not timed) in a temporary directory. ``env_steps_per_s`` is the run's (random
warm-up included); ``learning_env_steps_per_s`` that of the steps after the warm-up, collection and gradient
updates both — the rate a long run settles at, which the target applies to. ``collect_time_s`` /
``update_time_s`` split the run's time; ``seconds_per_update`` is one gradient step at ``batch_size``.
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

from doughlab.bench.results import write_result  # noqa: F401  (the CLI writes through it)

TARGET_ENV_STEPS_PER_S = 50.0
"""Issue 11: SAC at ``quick`` on 2 cores, so that 50,000 steps fit in a study."""


def run_sac_bench(preset: str = "quick", steps: int = 3000, seed: int = 0, eval_configs: int = 2,
                  out: str | Path | None = None, **overrides: Any) -> dict[str, Any]:
    """Run and time SAC (see the module docstring); ``overrides``: :class:`~doughlab.rl.SACConfig` fields
    (``n_envs``, ``env_processes``, ``updates_per_step``, ``batch_size``, ``learning_starts``, ...; None = the
    preset's). ``out``: keep the run there instead of a temporary directory. Returns a JSON-ready dict."""
    import json

    from doughlab.rl import sac_config, train_sac

    if steps < 1:
        raise ValueError(f"steps must be ≥ 1, got {steps}")
    cfg = sac_config(preset, steps=steps, seed=seed, eval_every=0, ckpt_every=0, eval_configs=eval_configs,
                     save_replay_buffer=False, **overrides)
    train_freq, grad_steps = cfg.train_schedule()
    with tempfile.TemporaryDirectory(prefix="bench-sac-") as tmp:
        run = Path(out) if out is not None else Path(tmp) / "run"
        train_sac(config=cfg, out=run, resume=False, progress=False, log=lambda *_: None)
        summary = json.loads((run / "summary.json").read_text())
    learning_steps = max(steps - cfg.learning_starts, 0)
    updates = (learning_steps // (train_freq * cfg.n_envs)) * grad_steps
    rate = summary["learning_env_steps_per_s"]
    return {
        "preset": preset, "steps": steps, "seed": seed, "n_envs": cfg.n_envs, "vec_env": cfg.vec_env,
        "env_processes": cfg.env_processes, "updates_per_step": cfg.updates_per_step,
        "train_freq": train_freq, "gradient_steps": grad_steps, "batch_size": cfg.batch_size,
        "learning_starts": cfg.learning_starts, "obs_points": cfg.obs_points, "obs_goal": cfg.obs_goal,
        "torch_threads": cfg.torch_threads,
        **{k: summary[k] for k in ("learn_time_s", "env_steps_per_s", "learning_env_steps_per_s", "collect_time_s",
                                   "collect_steps_per_s", "update_time_s")},
        "updates": updates, "seconds_per_update": summary["update_time_s"] / updates if updates else None,
        "final_normalized_emd": summary["final_eval"]["normalized_emd"],
        "target_env_steps_per_s": TARGET_ENV_STEPS_PER_S,
        "meets_target": None if rate is None else rate >= TARGET_ENV_STEPS_PER_S,
    }
