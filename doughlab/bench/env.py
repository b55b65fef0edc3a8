"""``doughlab bench env``: environment steps/s of the vector env and where a step's time goes.

B scenes of ``doughlab/RollDough-v0`` in one batched simulator (:class:`doughlab.tasks.vector_env.RollDoughVectorEnv`)
take ``steps`` vectorised steps of seeded uniform random actions from a reset (default: one episode, so
the end-of-episode EMD is included in proportion). ``env_steps_per_s`` counts the steps of all scenes
together; ``per_step_ms`` splits one vectorised step into ``simulation`` (the MPM substeps),
``observation`` (z-buffer partial clouds), ``loss`` (task loss terms for the reward), ``emd`` (exact EMD
at the episode's end), ``reset`` (autoresets) and ``other`` (roller kinematics, infos); ``per_scene_step_ms``
is the total divided by B. With ``baseline`` the same steps at B = 1 run in the same process first and
``speedup_vs_batch1`` compares the two.
"""

from __future__ import annotations

import os
import platform
import time
from typing import Any

import numpy as np
import torch

from doughlab.bench.results import write_result  # noqa: F401  (the CLI writes through it)
from doughlab.tasks.vector_env import PHASES, RollDoughVectorEnv


def measure_env(preset: str = "quick", batch: int = 1, steps: int | None = None, device: str = "cpu",
                seed: int = 0) -> dict[str, Any]:
    """One measurement at batch ``batch`` (see module docstring); the reset is not timed."""
    from doughlab.tasks.presets import get_preset

    p = get_preset(preset)
    steps = p.horizon if steps is None else int(steps)
    if steps < 1:
        raise ValueError(f"steps must be ≥ 1, got {steps}")
    venv = RollDoughVectorEnv(batch, preset, split="train", device=device)
    venv.reset(seed=seed)
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-1.0, 1.0, (steps, batch, 3))
    venv.reset_timings()
    t0 = time.perf_counter()
    for a in actions:
        venv.step(a)
    wall = time.perf_counter() - t0
    per_step = {k: 1e3 * venv.timings[k] / steps for k in PHASES}
    per_step["other"] = max(1e3 * wall / steps - sum(per_step.values()), 0.0)
    per_step["total"] = 1e3 * wall / steps
    return {"batch": batch, "steps": steps, "scene_steps": steps * batch, "wall_s": wall,
            "env_steps_per_s": steps * batch / wall, "per_step_ms": per_step,
            "per_scene_step_ms": per_step["total"] / batch}


def run_env_bench(preset: str = "quick", batch: int = 16, steps: int | None = None, device: str = "cpu",
                  seed: int = 0, threads: int = 1, baseline: bool = True) -> dict[str, Any]:
    """The bench env result (JSON-ready); ``baseline``: also measure B = 1 first (skipped when batch is 1)."""
    if batch < 1:
        raise ValueError(f"batch must be ≥ 1, got {batch}")
    torch.set_num_threads(threads)
    out: dict[str, Any] = {"preset": preset, "device": device, "threads": threads, "torch": torch.__version__,
                           "machine": platform.processor() or platform.machine(), "cpu_count": os.cpu_count(),
                           "load_average_before": list(os.getloadavg())}
    base = measure_env(preset, 1, steps, device, seed) if baseline and batch > 1 else None
    result = measure_env(preset, batch, steps, device, seed)
    out.update(result)
    if base is not None:
        out["batch1"] = base
        out["speedup_vs_batch1"] = result["env_steps_per_s"] / base["env_steps_per_s"]
    out["load_average_after"] = list(os.getloadavg())
    return out

