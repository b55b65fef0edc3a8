"""`doughlab train ...` and `doughlab toy ...`: policy training on demonstrations, toy studies (wiring only)."""

from __future__ import annotations

import inspect
import typing
from enum import Enum, StrEnum
from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table

from doughlab.cli.options import Encoder, Preset


class Kind(StrEnum):
    bc = "bc"
    bc_gaussian = "bc-gaussian"
    ibc_dfo = "ibc-dfo"
    ibc_langevin = "ibc-langevin"
    diffusion = "diffusion"


class ToyTask(StrEnum):
    step = "step"
    multimodal = "multimodal"
    particle = "particle"


def train_cmd(
    kind: Kind = typer.Argument(..., help="policy kind"),
    data: Path = typer.Option(..., "--data", help="demonstration store (doughlab demos ...)"),
    out: Path = typer.Option(..., "--out", help="run directory: best/, last/, train_log.json, tb/"),
    setting: str = typer.Option("single-frame", "--setting",
                                help="observation/action setting: single-frame (the paper) | history | "
                                "tool-frame (the study's default) | chunked"),
    obs_frames: int = typer.Option(None, "--obs-frames", help="override: observation frames k"),
    prev_actions: int = typer.Option(None, "--prev-actions", help="override: previous actions p in the input"),
    chunk: int = typer.Option(None, "--chunk", help="override: actions predicted per query H"),
    execute: int = typer.Option(None, "--execute", help="override: actions executed before re-planning K"),
    tool_features: str = typer.Option(None, "--tool-features", help="override: quat | pose"),
    frame: str = typer.Option(None, "--frame", help="override: world | goal | tool"),
    centroids: bool = typer.Option(None, "--centroids/--no-centroids",
                                   help="override: the clouds' centroids join the tool vector"),
    action_margin: float = typer.Option(None, "--action-margin",
                                        help="override: the action box's margin beyond the demonstrated range, a "
                                             "fraction of it on each side (IBC: 0.05)"),
    steps: int = typer.Option(5000, help="optimizer steps (ignored with --epochs)"),
    epochs: float = typer.Option(0.0, help="budget in passes over the training set (> 0 replaces --steps)"),
    plateau_patience: int = typer.Option(0, help="stop after this many evaluations without improvement (0: off)"),
    plateau_min_delta: float = typer.Option(0.0, help="smallest improvement of the validation metric that counts"),
    plateau_after: float = typer.Option(0.5, help="no plateau stop before this fraction of the budget"),
    batch_size: int = typer.Option(100, help="batch size (seed: 100)"),
    lr: float = typer.Option(1e-3, help="AdamW learning rate (cosine decay after warm-up)"),
    warmup_fraction: float = typer.Option(0.05, help="linear warm-up, fraction of the run (at most 0.05)"),
    seed: int = typer.Option(0, help="seed (split, init, data order, negatives)"),
    device: str = typer.Option("cpu", help="cpu | cuda"),
    encoder: Encoder = typer.Option(Encoder.pointnet2, help="point-cloud encoder"),
    preset: Preset = typer.Option(Preset.quick, help="model sizes / sampler budgets"),
    val_fraction: float = typer.Option(0.1, help="fraction of configurations held out (all their episodes)"),
    val_rollouts: int = typer.Option(4, help="closed-loop rollouts on this many validation configurations choose "
                                             "the checkpoint (0: validation action MSE)"),
    ckpt_every: int = typer.Option(500, help="save last/ and evaluate for best/ every N steps"),
    noise_std: float = typer.Option(0.01, help="std of the Gaussian noise added to actions (seed: 0.01)"),
    obs_noise: float = typer.Option(0.0, help="std of the Gaussian jitter added to every cloud point of each batch "
                                              "(simulator length units; 0: off)"),
    resume: bool = typer.Option(True, help="continue from OUT/last if it holds a run of this kind"),
    threads: int = typer.Option(0, help="torch CPU threads (0: torch's default)"),
    cache_grouping: bool = typer.Option(True, "--cache-grouping/--no-cache-grouping",
                                        help="compute each training observation's PointNet++ grouping once"),
    precision: str = typer.Option("float32", help="training steps in float32 | bfloat16 (autocast: matrix "
                                                  "products in bfloat16, weights and optimizer float32)"),
    policy_set: list[str] = typer.Option(None, "--policy-set",
                                         help="set a field of the policy's config, dotted for nested ones: "
                                              "--policy-set noise_draws=8 (diffusion) or "
                                              "--policy-set dfo.n_samples=4096; repeatable"),
) -> None:
    """Train a policy on a demonstration store; keeps the best checkpoint by closed-loop validation score."""
    import torch

    from doughlab.policies.data import train_from_store
    from doughlab.policies.overrides import parse_overrides
    from doughlab.policies.precision import slow_bfloat16_message
    from doughlab.policies.setting import SettingError, get_setting
    from doughlab.policies.train import TrainConfig, TrainDataError

    if threads > 0:
        torch.set_num_threads(threads)
    try:
        chosen = get_setting(setting, obs_frames=obs_frames, prev_actions=prev_actions, chunk=chunk,
                             execute=execute, tool_features=tool_features, frame=frame, centroids=centroids,
                             action_margin=action_margin)
        cfg = TrainConfig(steps=steps, epochs=epochs, batch_size=batch_size, lr=lr, seed=seed, device=device,
                          ckpt_every=ckpt_every, noise_std=noise_std, resume=resume, warmup_fraction=warmup_fraction,
                          plateau_patience=plateau_patience, plateau_min_delta=plateau_min_delta,
                          plateau_after=plateau_after, cache_grouping=cache_grouping, precision=precision,
                          obs_noise_std=obs_noise)
    except (SettingError, TrainDataError) as e:
        raise typer.BadParameter(str(e)) from None
    if (slow := slow_bfloat16_message(precision, device)) is not None:
        typer.echo(f"warning: {slow}", err=True)
    _, log = train_from_store(kind.value, data, out, cfg, val_fraction, preset.value, encoder.value, setting=chosen,
                              val_rollouts=val_rollouts, config_overrides=parse_overrides(policy_set or []))
    best = log.get("best") or {}
    Console().print(f"[bold]{kind.value}[/] ({chosen.name}): {log['n_train']} training / {log['n_val']} validation "
                    f"samples; best step {best.get('step')} ({log.get('val_metric')} {best.get('metric')}); "
                    f"{log.get('samples_per_s') or 0:.0f} samples/s → {out}")


def toy_cmd(
    task: ToyTask = typer.Option(..., "--task", help="step | multimodal | particle"),
    json_path: Path = typer.Option(..., "--json", help="write {method: metrics} here"),
    plot: Path = typer.Option(None, "--plot", help="write a PNG of the fitted functions here"),
    steps: int = typer.Option(2000, help="training steps per method"),
    dim: int = typer.Option(2, help="particle task: dimension N"),
    n_train: int = typer.Option(None, help="training points (default: the task's)"),
    n_test: int = typer.Option(None, help="test points (default: the task's)"),
    seed: int = typer.Option(0, help="seed (data and training)"),
    methods: str = typer.Option("bc,bc-gaussian,ibc-dfo,ibc-langevin,diffusion", help="comma-separated methods"),
    langevin_noise: str = typer.Option("paper", help="paper | true: Langevin noise scaling"),
    diffusion_steps: int = typer.Option(20, help="diffusion: DDIM steps at inference (20: as many network "
                                                 "evaluations per sample as Langevin's 20 steps)"),
    diffusion_samples: int = typer.Option(1, help="diffusion: draws per input; N > 1 returns their kernel-density "
                                                   "mode instead of one draw"),
    diffusion_spacing: str = typer.Option("trailing", help="diffusion: DDIM timestep spacing, trailing | leading | "
                                                           "linspace (the last two end at t = 0)"),
    diffusion_modes: str = typer.Option("", help="diffusion: also predict with the same weights and the mode of N "
                                                  "draws for each comma-separated N (rows diffusion@mode<N>)"),
    diffusion_noise_draws: int = typer.Option(1, help="diffusion: noised copies of each training sample per step, "
                                                      "each its own noise and timestep (1: Chi et al.)"),
    diffusion_mean_shift: int = typer.Option(0, help="diffusion: mean-shift iterations from the mode of the draws "
                                                     "(also rows diffusion@meanshift<N> for --diffusion-modes)"),
    diffusion_mean_shift_bandwidth: float = typer.Option(0.03, help="diffusion: mean-shift kernel bandwidth "
                                                                    "(RMS, normalized action units)"),
    threads: int = typer.Option(1, min=1, help="torch CPU threads"),
) -> None:
    """Train every policy on one toy task and report test errors (JSON) and the fitted functions (plot)."""
    import torch

    from doughlab.toy.study import ToySettings, plot_study, run_study, write_json

    torch.set_num_threads(threads)
    chosen = tuple(m.strip() for m in methods.split(",") if m.strip())
    try:
        s = ToySettings(steps=steps, dim=dim, seed=seed, n_train=n_train, n_test=n_test, methods=chosen,
                        langevin_noise=langevin_noise, diffusion_steps=diffusion_steps,
                        diffusion_samples=diffusion_samples, diffusion_spacing=diffusion_spacing,
                        diffusion_modes=_draw_counts(diffusion_modes), diffusion_noise_draws=diffusion_noise_draws,
                        diffusion_mean_shift=diffusion_mean_shift,
                        diffusion_mean_shift_bandwidth=diffusion_mean_shift_bandwidth)
    except ValueError as e:
        raise typer.BadParameter(str(e)) from None
    study = run_study(task.value, s)
    write_json(study, json_path)
    if plot is not None:
        plot_study(study, plot)
    table = Table(title=f"doughlab toy --task {task.value}")
    keys = [k for k in ("test_mse", "near_discontinuity_mse", "mode_hit_rate", "train_seconds")
            if any(k in r for r in study["results"].values())]
    table.add_column("method")
    for k in keys:
        table.add_column(k, justify="right")
    for m, r in study["results"].items():
        table.add_row(m, *[f"{r[k]:.4g}" if k in r else "-" for k in keys])
    Console().print(table)
    Console().print(f"wrote {json_path}" + (f" and {plot}" if plot else ""))


def search_check_cmd(
    runs: list[Path] = typer.Argument(..., help="training run directories (doughlab train --out, or a reproduce "
                                                "run's train/KIND/seedN)"),
    split: str = typer.Option("val", help="the run's own val or train episodes"),
    grid: int = typer.Option(41, help="points per action dimension of the exhaustive search (0: none)"),
    observations: int = typer.Option(60, min=1, help="observations per run, spread evenly over the split"),
    checkpoint: str = typer.Option("best", help="best | last"),
    data: Path = typer.Option(None, "--data", help="the demonstration store, if it moved since training"),
    json_path: Path = typer.Option(None, "--json", help="write {runs, summary} here"),
    jitter: float = typer.Option(0.0025, min=0.0, help="std of the noise on every cloud point for the action's "
                                                       "sensitivity (simulator length units)"),
    workers: int = typer.Option(1, min=1, help="runs checked in parallel processes (one torch thread each)"),
    threads: int = typer.Option(1, min=1, help="torch CPU threads (with --workers 1)"),
) -> None:
    """Open loop, on a run's own demonstrations: each policy's action error per dimension and, for IBC, whether its
    sampler finds the learned energy's minimum (against an exhaustive grid search of the action box)."""
    import json

    import torch

    from doughlab.policies.search_check import check_runs, summarize

    torch.set_num_threads(threads)
    if checkpoint not in ("best", "last"):
        raise typer.BadParameter(f"checkpoint is best or last, got {checkpoint!r}")
    checks = check_runs(runs, workers, split=split, grid_points=grid, max_obs=observations, checkpoint=checkpoint,
                        data=data, jitter_std=jitter)
    summary = summarize(checks)
    table = Table(title=f"doughlab search-check ({split}, {checkpoint}; |Δa| per dimension, normalized units)")
    for col in ("learner", "runs", "|a − demo|", "share > 0.5", "|a − a(jittered)|", "E(sampler) − E(grid)",
                "share > tol", "|a − grid|", "|grid − demo|", "E(demo) − E(grid)"):
        table.add_column(col)

    def dims(v: list[float]) -> str:
        return " ".join(f"{x:.3f}" for x in v)

    for label, row in summary.items():
        g = row.get("grid")
        table.add_row(label, str(row["runs"]), dims(row["action_error"]), dims(row["large_error_share"]),
                      dims(row["jitter_sensitivity"]),
                      *([f"{g['energy_gap_mean']:.3f}", f"{g['share_gap_above_tol']:.2f}", dims(g["sampler_to_grid"]),
                         dims(g["grid_error"]), f"{g['demo_gap_mean']:.2f}"] if g else ["-"] * 5))
    Console().print(table)
    if json_path is not None:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps({"runs": checks, "summary": summary}, indent=1) + "\n")
        Console().print(f"wrote {json_path}")


def _draw_counts(text: str) -> tuple[int, ...]:
    """``--diffusion-modes`` "16,64" → (16, 64); anything but positive integers is one clear error."""
    try:
        counts = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        counts = (0,)
    if any(n < 1 for n in counts):
        raise typer.BadParameter(f"--diffusion-modes needs comma-separated positive integers, got {text!r}")
    return counts


def register(app: typer.Typer) -> None:
    """Add the ``train`` group (one command per imitation kind: ``train bc --data ...``) and ``toy``."""
    train_app = typer.Typer(help="Train a policy: imitation on demonstrations (bc, bc-gaussian, ibc-dfo, "
                                 "ibc-langevin, diffusion) or SAC in the env (sac).", no_args_is_help=True)
    for kind, fn in _per_kind_commands(train_cmd):
        train_app.command(kind)(fn)
    app.add_typer(train_app, name="train")
    app.command("toy")(toy_cmd)
    app.command("search-check")(search_check_cmd)


def _per_kind_commands(train_cmd):
    """``train_cmd(kind: Enum, ...)`` → one command per enum value with ``kind`` bound."""
    sig = inspect.signature(train_cmd, eval_str=True)
    hints = typing.get_type_hints(train_cmd)
    params = list(sig.parameters.values())
    kinds = params[0].annotation
    if not (isinstance(kinds, type) and issubclass(kinds, Enum)):
        raise TypeError(f"cannot split {train_cmd.__name__}: its first parameter is not an Enum")
    out = []
    for kind in kinds:
        def fn(*args, _kind=kind, **kwargs):
            return train_cmd(_kind, *args, **kwargs)

        fn.__signature__ = sig.replace(parameters=params[1:])
        fn.__annotations__ = {k: v for k, v in hints.items() if k != params[0].name}
        fn.__doc__ = f"{(train_cmd.__doc__ or '').strip()} (kind {kind.value})"
        fn.__name__ = f"train_{kind.name}"
        out.append((kind.value, fn))
    return out

