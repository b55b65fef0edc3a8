"""``doughlab train sac``: SAC baseline training (wiring only; the logic is :func:`doughlab.rl.train_sac`)."""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path

import typer

from doughlab.cli.options import Encoder, Preset


class BufferDtype(StrEnum):
    float32 = "float32"
    float16 = "float16"


def sac(
    preset: Preset = typer.Option(Preset.quick, help="task resolution and SAC defaults"),
    steps: int = typer.Option(0, help="environment steps in total (0: the preset's budget, doughlab.rl.sac_budget)"),
    seed: int = typer.Option(0, help="seed of SB3, the networks and the envs"),
    out: Path = typer.Option(..., "--out", help="run directory: policy/, checkpoints/, tb/, eval.json, summary.json"),
    n_envs: int = typer.Option(0, help="parallel training envs (0: the preset's; quick: 2 scenes of one batched "
                               "simulator)"),
    env_processes: int = typer.Option(1, help="split the batched simulator's scenes over N worker processes (one "
                                      "core each; 1: in this process)"),
    updates_per_step: float = typer.Option(0.0, help="gradient steps per env step (0: the preset's; quick 0.5; "
                                           "1/n_envs = one per vectorised step)"),
    encoder: Encoder = typer.Option(Encoder.pointnet2, help="point-cloud encoder of actor and critic"),
    buffer_size: int = typer.Option(0, help="replay buffer transitions (0: the preset's, capped at --steps)"),
    buffer_dtype: BufferDtype = typer.Option(None, help="storage of the clouds in the buffer (default: preset's)"),
    obs_points: int = typer.Option(-1, help="subsample the observed cloud to N points (0: all; -1: preset's)"),
    obs_goal: int = typer.Option(-1, help="subsample the goal cloud to N points (0: all; -1: preset's)"),
    batch_size: int = typer.Option(0, help="SAC batch size (0: the preset's)"),
    eval_every: int = typer.Option(-1, help="held-out evaluation every N env steps (0: only at the end; -1: preset's)"),
    ckpt_every: int = typer.Option(-1, help="checkpoint every N env steps (0: only at the end; -1: preset's)"),
    resume: bool = typer.Option(True, help="continue from OUT's last checkpoint (--no-resume: refuse one)"),
    progress: bool = typer.Option(True, help="show a progress bar"),
    device: str = typer.Option("", help="torch device of the networks (default: preset's; cpu | cuda | auto)"),
    env_device: str = typer.Option("", help="simulator device of every env (default: cpu)"),
    threads: int = typer.Option(1, min=1, help="torch threads per process"),
    reward: str = typer.Option("step", help="training reward: step (L(t−1) − L(t)) | pl (PlasticineLab's L(0) − L(t))"),
) -> None:
    """Train the SAC baseline on random training configurations; evaluate on held-out ones; resumable."""
    from doughlab.rl import BufferTooLargeError, RunConfigError, train_sac

    overrides = {"buffer_size": buffer_size or None, "buffer_dtype": buffer_dtype.value if buffer_dtype else None,
                 "obs_points": None if obs_points < 0 else obs_points, "obs_goal": None if obs_goal < 0 else obs_goal,
                 "batch_size": batch_size or None, "eval_every": None if eval_every < 0 else eval_every,
                 "ckpt_every": None if ckpt_every < 0 else ckpt_every, "device": device or None,
                 "env_device": env_device or None, "torch_threads": threads, "reward": reward,
                 "env_processes": env_processes, "updates_per_step": updates_per_step or None}
    try:
        path = train_sac(preset.value, steps=steps or None, seed=seed, out=out, n_envs=n_envs or None,
                         encoder=encoder.value, resume=resume, progress=progress, log=typer.echo, **overrides)
    except (ValueError, BufferTooLargeError, RunConfigError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    typer.echo(f"policy checkpoint: {path}")


def register(app: typer.Typer) -> None:
    """Add ``sac`` to the ``train`` group (made by :mod:`doughlab.cli.policies`, or here if absent)."""
    for group in app.registered_groups:
        if group.name == "train" and group.typer_instance is not None:
            group.typer_instance.command("sac")(sac)
            return
    train_app = typer.Typer(help="Train a policy.", no_args_is_help=True)
    train_app.command("sac")(sac)
    app.add_typer(train_app, name="train")
