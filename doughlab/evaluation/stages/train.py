"""Stage ``train``: every trained method per seed into ``OUT/train/<method>/seed<k>`` (``DONE.json`` marks a
finished run; an unfinished one resumes from its last checkpoint).

How a method is trained is its :attr:`~doughlab.evaluation.methods.Method.train` entry of :data:`TRAINERS`:
``imitation`` (BC/IBC/diffusion on the demonstrations) and ``sac`` (in the env). Every run is a job on the
executor, seed by seed (a study cut short has whole seeds), SAC first within a seed (the longest), so one worker
trains SAC while the others go through the imitation runs.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from doughlab.evaluation.context import RunContext
from doughlab.evaluation.methods import Method
from doughlab.evaluation.progress import num
from doughlab.evaluation.settings import ReproduceSettings
from doughlab.io import read_json, write_json


@dataclass(frozen=True)
class TrainJob:
    """One training run (picklable): ``method`` row, its ``policy`` kind, seed, demonstrations, run directory."""

    trainer: str
    method: str
    policy: str
    seed: int
    data: str
    out: str
    preset: str
    steps: int
    batch_size: int
    val_fraction: float
    encoder: str = "pointnet2"
    epochs: float = 0.0
    plateau_patience: int = 0
    val_rollouts: int = 4
    precision: str = "float32"
    obs_noise: float = 0.0
    lr: float | None = None  # None: TrainConfig's
    options: Mapping[str, Any] = field(default_factory=dict)


def imitation_job(job: TrainJob, log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Train one policy with :func:`doughlab.policies.data.train_from_store` (validation on held-out
    demonstrated configurations, the checkpoint chosen closed loop; resumes a partial run in ``job.out``);
    returns the checkpoint and log summary."""
    import torch

    from doughlab.policies import TrainConfig
    from doughlab.policies.data import train_from_store

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    every = max(1, _budget_steps(job) // VALIDATIONS)
    cfg = TrainConfig(steps=job.steps, epochs=job.epochs, batch_size=job.batch_size, seed=job.seed, ckpt_every=every,
                      eval_every=every, plateau_patience=job.plateau_patience, progress=False, tensorboard=True,
                      precision=job.precision, obs_noise_std=job.obs_noise,
                      **({"lr": job.lr} if job.lr is not None else {}))
    extra = {k: v for k, v in job.options.items() if k != "policy"}
    _, log_ = train_from_store(job.policy, job.data, job.out, cfg, val_fraction=job.val_fraction, preset=job.preset,
                               encoder=job.encoder, val_rollouts=job.val_rollouts, **extra)
    out = Path(job.out)
    ckpt = "best" if (out / "best" / "config.json").is_file() else "last"
    hist = log_.get("history") or [{}]
    data = log_.get("data") or {}
    return {"checkpoint": ckpt, "seconds": time.perf_counter() - t0, "best": log_.get("best"),
            "final_loss": hist[-1].get("loss"), "n_train": log_.get("n_train"), "n_val": log_.get("n_val"),
            "val_episodes": data.get("val_episodes"), **trained_steps(log_), "setting": extra.get("setting"),
            "samples_per_s": log_.get("samples_per_s")}


VALIDATIONS = 10
"""Closed-loop validations (and checkpoints) over an imitation run."""


def trained_steps(log: dict[str, Any]) -> dict[str, int | None]:
    """``steps`` (gradient steps run: the plateau stop's step, else the budget) and ``budget_steps`` (the budget,
    epochs resolved) of an imitation run's ``train_log.json``."""
    budget = (log.get("train_config") or {}).get("steps")
    stop = (log.get("plateau_stop") or {}).get("step")
    return {"steps": stop if stop is not None else budget, "budget_steps": budget}


def _budget_steps(job: TrainJob) -> int:
    """Gradient steps of an imitation run: ``job.steps``, or ``job.epochs`` passes over the training share of the
    demonstrations (an estimate: the split is by configuration)."""
    if job.epochs <= 0:
        return job.steps
    from doughlab.data import DemoStore

    with DemoStore(job.data, mode="r") as store:
        samples = store.summary()["steps"] * (1.0 - job.val_fraction)
    return max(1, int(job.epochs * samples / job.batch_size))


def sac_job(job: TrainJob, log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Train SAC with :func:`doughlab.rl.train_sac` (resumable itself) for ``job.steps`` environment steps."""
    import torch

    from doughlab.rl import train_sac

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    out = Path(job.out)
    ckpt = train_sac(job.preset, steps=job.steps, seed=job.seed, out=out, progress=False,
                     log=log or (lambda _msg: None), **job.options)
    summary = read_json(out / "summary.json", default={})
    return {"checkpoint": str(Path(ckpt).relative_to(out)), "seconds": time.perf_counter() - t0,
            "steps": job.steps, "final_eval": summary.get("final_eval")}


@dataclass(frozen=True)
class Trainer:
    """How a kind of method is trained: ``run(job, log)`` returns the ``DONE.json`` contents; ``steps(ctx)``
    its budget; ``describe(job, result)`` the progress line; ``parallel``: jobs go to the executor (else they
    run in this process after the pool)."""

    run: Callable[..., dict[str, Any]]
    steps: Callable[[RunContext], int]
    describe: Callable[[TrainJob, dict[str, Any]], str]
    parallel: bool = True


def _describe_imitation(job: TrainJob, res: dict[str, Any]) -> str:
    best = res.get("best") or {}
    what = (f"closed-loop score {num(best['score'])}" if "score" in best
            else f"action MSE {num(best.get('metric'))}")
    return (f"{res['seconds']:.0f} s, {res.get('steps')} of {res.get('budget_steps')} steps, "
            f"setting {res.get('setting')}, "
            f"best validation {what} at step {best.get('step')}")


TRAINERS: dict[str, Trainer] = {
    "imitation": Trainer(imitation_job, lambda ctx: ctx.settings.train_steps, _describe_imitation),
    "sac": Trainer(sac_job, lambda ctx: ctx.settings.sac_budget(),
                   lambda job, res: f"{res['seconds']:.0f} s, {res['steps']} env steps"),
}


def make_job(ctx: RunContext, method: Method, seed: int) -> TrainJob:
    s = ctx.settings
    trainer = TRAINERS[method.train]
    return TrainJob(trainer=method.train, method=method.name, policy=method.policy, seed=seed, data=str(ctx.demos),
                    out=str(ctx.train_dir(method.name, seed)), preset=s.preset, steps=trainer.steps(ctx),
                    batch_size=s.batch_size, val_fraction=s.val_fraction, encoder=s.encoder,
                    epochs=s.train_epochs, plateau_patience=s.plateau_patience, val_rollouts=s.val_rollouts,
                    precision=s.train_precision, obs_noise=s.train_obs_noise, lr=s.train_lr,
                    options=dict(method.options) if method.train == "sac" else
                    {"setting": s.setting, **method.options, **_config_overrides(s, method.policy)})


def _config_overrides(s: ReproduceSettings, kind: str) -> dict[str, Any]:
    """``{"config_overrides": …}`` for a learner of ``kind`` named in ``s.policy_set``, else nothing (the
    trainer's options, and so a run's jobs, stay what they were without it)."""
    overrides = s.policy_overrides().get(kind) if s.policy_set else None
    return {"config_overrides": overrides} if overrides else {}


def run_job(job: TrainJob) -> dict[str, Any]:
    """Worker side of a parallel trainer."""
    return TRAINERS[job.trainer].run(job)


def pending_jobs(ctx: RunContext) -> list[TrainJob]:
    """The unfinished training runs: the pool's first; seed by seed, SAC first, then by method."""
    jobs = [make_job(ctx, m, sd) for m in ctx.methods() if m.train is not None for sd in ctx.seeds
            if ctx.checkpoint_of(m.name, sd) is None]
    return sorted(jobs, key=lambda j: (not TRAINERS[j.trainer].parallel, j.seed, j.trainer != "sac"))


def run(ctx: RunContext) -> None:
    """Train every method of the run for every seed (what is finished is skipped)."""
    from doughlab.parallel import make_executor

    jobs = pending_jobs(ctx)
    ctx.progress.stage("train", total=len(jobs), unit="run")
    if not jobs:
        ctx.progress.log("    every method is trained: skipped")

    def finish(job: TrainJob, res: dict[str, Any]) -> None:
        write_json(ctx.done_marker(job.method, job.seed), res)
        ctx.progress.advance(postfix=f"{job.method} seed{job.seed}")
        ctx.progress.result(f"train {job.method} seed{job.seed}", TRAINERS[job.trainer].describe(job, res))

    parallel = [j for j in jobs if TRAINERS[j.trainer].parallel]
    if parallel:
        with make_executor(ctx.executor, workers=min(ctx.settings.workers, len(parallel)), address=ctx.address) as ex:
            for k, res in ex.imap_unordered(run_job, parallel):
                finish(parallel[k], res)
    for job in jobs[len(parallel):]:
        def log(msg: str, name: str = job.method) -> None:
            ctx.progress.log(f"    {name}: {msg}")

        finish(job, TRAINERS[job.trainer].run(job, log=log))
