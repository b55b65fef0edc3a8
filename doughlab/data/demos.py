"""Expert demonstration datasets: which episodes to make, and making them (resumable, parallel).

Episode ``i`` of a run with seed ``s`` uses the configuration ``split[rng(s, i).integers(len(split))]``
(uniform over the split, independent of how many episodes are asked for, so growing a dataset keeps
its first episodes) and is stored under the key ``ep_{i:05d}``.
"""

from __future__ import annotations

import os
from dataclasses import asdict

import numpy as np

from doughlab.data.generate import EpisodeResult, Job, generate_episodes, job_fingerprint
from doughlab.expert import DemoSpec, ExpertSettings, expert_settings, make_demo, make_demos
from doughlab.parallel import make_executor
from doughlab.tasks import configs_for_split, get_preset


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
        cfg = configs[int(np.random.default_rng([seed, i]).integers(len(configs)))]
        spec = DemoSpec(preset=p.name, config=cfg.to_dict(), seed=seed * 100_003 + i, settings=settings)
        jobs.append(Job(key=f"ep_{i:05d}", args=spec,
                        fingerprint=job_fingerprint({"preset": p.summary(), "spec": asdict(spec)})))
    return jobs


def demo_episode(job: Job) -> EpisodeResult:
    """Worker side: one demonstration (``job.args`` is a :class:`~doughlab.expert.DemoSpec`)."""
    arrays, meta = make_demo(job.args)
    return EpisodeResult(arrays=arrays, meta=meta)


def demo_batch(jobs: list[Job]) -> list[EpisodeResult]:
    """Worker side: B demonstrations optimised together in one batched simulation."""
    return [EpisodeResult(arrays=a, meta=m) for a, m in make_demos([job.args for job in jobs])]


def generate_demos(out: str | os.PathLike, preset: str = "quick", split: str = "train", episodes: int = 150,
                   workers: int | None = None, executor: str = "local", address: str | None = None,
                   seed: int = 0, settings: ExpertSettings | None = None, progress: bool = True,
                   overwrite: bool = False, batch: int = 1) -> dict:
    """Generate (or resume) a demonstration store at ``out``; returns the generation summary.

    ``batch``: demonstrations per executor task, optimised together in one batched simulation."""
    jobs = demo_jobs(preset, split, episodes, seed, settings)
    attrs = {"preset": get_preset(preset).name, "split": split, "seed": seed,
             "settings": asdict(jobs[0].args.settings)}
    with make_executor(executor, workers=workers, address=address) as ex:
        return generate_episodes(out, jobs, demo_episode, ex, progress=progress, attrs=attrs, overwrite=overwrite,
                                 batch=batch, batch_fn=demo_batch if batch > 1 else None)
