"""Expert demonstration datasets: which episodes to make, and making them (resumable, parallel).

Coverage first: with ``n`` configurations in the split, episode ``i`` of a run with seed ``s`` uses
configuration ``perm(s, i // n)[i % n]``, a seeded permutation per round. The first ``n`` episodes show every
configuration once, the next ``n`` every one again (with another env sampling seed), and so on; a prefix of a
dataset is a dataset (growing it keeps its first episodes) and is spread over the whole split. Each episode is
stored under the key ``ep_{i:05d}`` and has its own env seed ``s·100003 + i`` (the camera's point resampling).

With ``settings.iterations == 0`` the expert's plan *is* its warm start (the scripted press-and-roll plan when
``init="scripted"``): :func:`demo_episode` then replays it without running the optimiser's scoring rollouts
(same arrays, one env rollout per episode) — the cheap testbed of README "Observation and action settings".
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import asdict

import numpy as np

from doughlab.data.generate import EpisodeResult, Job, generate_episodes, job_fingerprint
from doughlab.expert import DemoSpec, ExpertSettings, expert_settings, make_demo, make_demos
from doughlab.expert.demo import mark_relabelled, replay
from doughlab.expert.optimize import initial_actions
from doughlab.parallel import make_executor
from doughlab.tasks import configs_for_split, get_preset, load_config


def demo_jobs(preset: str, split: str = "train", episodes: int = 150, seed: int = 0,
              settings: ExpertSettings | None = None) -> list[Job]:
    """The jobs of a demonstration dataset (see the module docstring)."""
    if episodes < 1:
        raise ValueError(f"episodes must be ≥ 1, got {episodes}")
    p = get_preset(preset)
    settings = settings or expert_settings(p)
    configs = configs_for_split(split)  # type: ignore[arg-type]
    jobs = []
    for i in range(episodes):
        cfg = configs[config_order(len(configs), i, seed)]
        spec = DemoSpec(preset=p.name, config=cfg.to_dict(), seed=seed * 100_003 + i, settings=settings)
        jobs.append(Job(key=f"ep_{i:05d}", args=spec, fingerprint=demo_fingerprint(p, spec)))
    return jobs


def demo_fingerprint(preset, spec: DemoSpec) -> str:
    """The fingerprint of a demonstration's job: the preset's summary and the spec (:func:`_spec_dict`)."""
    return job_fingerprint({"preset": get_preset(preset).summary(), "spec": _spec_dict(spec)})


def _spec_dict(spec: DemoSpec) -> dict:
    """The spec as hashed into an episode's fingerprint: ``emd_weight``, ``softness``, ``reset_at_bounds`` and a
    relabelling spec's ``init_actions`` / ``fixed_steps`` only when set, so the stores made before they existed keep
    their fingerprints."""
    d = asdict(spec)
    if not spec.relabels:
        del d["init_actions"], d["fixed_steps"]
    if not spec.settings.emd_weight:
        del d["settings"]["emd_weight"]
    if spec.settings.softness is None:
        del d["settings"]["softness"]
    if not spec.settings.reset_at_bounds:
        del d["settings"]["reset_at_bounds"]
    return d


def config_order(n_configs: int, episode: int, seed: int = 0) -> int:
    """Index of the configuration of ``episode``: round ``episode // n_configs`` is a permutation of all
    ``n_configs`` configurations seeded by ``(seed, round)``, so every one appears before any repeats."""
    if n_configs < 1:
        raise ValueError(f"need at least one configuration, got {n_configs}")
    rnd, pos = divmod(int(episode), int(n_configs))
    return int(np.random.default_rng([seed, rnd, 7919]).permutation(n_configs)[pos])


def demo_episode(job: Job) -> EpisodeResult:
    """Worker side: one demonstration (``job.args`` is a :class:`~doughlab.expert.DemoSpec`)."""
    spec = job.args
    if spec.settings.iterations == 0:
        arrays, meta = _warm_start_demo(spec)
    else:
        arrays, meta = make_demo(spec)
    return EpisodeResult(arrays=arrays, meta=meta)


def demo_batch(jobs: list[Job]) -> list[EpisodeResult]:
    """Worker side: B demonstrations optimised together in one batched simulation."""
    if jobs[0].args.settings.iterations == 0:  # warm-start (or given) plans: nothing to optimise
        return [demo_episode(job) for job in jobs]
    return [EpisodeResult(arrays=a, meta=m) for a, m in make_demos([job.args for job in jobs])]


def _warm_start_demo(spec: DemoSpec) -> tuple[dict, dict]:
    """A demonstration whose plan is the expert's warm start (0 optimiser iterations), replayed once."""
    import torch

    torch.set_num_threads(1)
    cfg, p = load_config(spec.config), get_preset(spec.preset)
    t0 = time.perf_counter()
    plan = (np.asarray(spec.init_actions) if spec.relabels else initial_actions(cfg, p, spec.settings.init))
    arrays, info, _ = replay(cfg, plan.astype(np.float32), spec.preset, seed=spec.seed)
    score = float(info["normalized_emd"])
    meta = {"config": cfg.to_dict(), "config_name": cfg.name, "seed": spec.seed, "preset": spec.preset,
            "expert_score": score, "init_score": score, "loss_curve": [], "best_loss": None, "best_iteration": 0,
            "score_curve": [], "settings": asdict(spec.settings),
            "optimize_seconds": round(time.perf_counter() - t0, 3)}
    return mark_relabelled(spec, arrays, meta)


def generate_demos(out: str | os.PathLike, preset: str = "quick", split: str = "train", episodes: int = 150,
                   workers: int | None = None, executor: str = "local", address: str | None = None,
                   seed: int = 0, settings: ExpertSettings | None = None, progress: bool = True,
                   overwrite: bool = False, batch: int = 1, on_result: Callable[[int, int], None] | None = None
                   ) -> dict:
    """Generate (or resume) a demonstration store at ``out``; returns the generation summary.

    ``batch``: demonstrations per executor task, optimised together in one batched simulation. ``on_result``:
    as :func:`doughlab.data.generate.generate_episodes`'s (finished, to do) after each demonstration."""
    jobs = demo_jobs(preset, split, episodes, seed, settings)
    attrs = {"preset": get_preset(preset).name, "split": split, "seed": seed,
             "settings": asdict(jobs[0].args.settings)}
    with make_executor(executor, workers=workers, address=address) as ex:
        return generate_episodes(out, jobs, demo_episode, ex, progress=progress, attrs=attrs, overwrite=overwrite,
                                 batch=batch, batch_fn=demo_batch if batch > 1 else None, on_result=on_result)
