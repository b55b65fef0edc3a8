"""`doughlab bench ...`: benchmarks that print a table and write JSON."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table

from doughlab.cli.errors import ErrorHandlingGroup
from doughlab.cli.options import PRESET_HELP, Preset

app = typer.Typer(help="Benchmarks (results as JSON).", no_args_is_help=True, cls=ErrorHandlingGroup)


def print_table(title: str, result: dict) -> None:
    table = Table(title=title)
    table.add_column("metric")
    table.add_column("value", justify="right")
    for k, v in result.items():
        if k == "host" and isinstance(v, dict):  # the machine (bench.results.write_result): its CPU model
            k, v = "cpu", v.get("cpu", "unknown")
        elif isinstance(v, dict | list):
            continue
        table.add_row(k, f"{v:.4g}" if isinstance(v, float) else str(v))
    Console().print(table)


@app.command("sim")
def sim(particles: int = typer.Option(5000, help="particles per scene"),
        grid: tuple[int, int, int] = typer.Option((32, 32, 32), help="grid cells NX NY NZ"),
        substeps: int = typer.Option(500, help="substeps of the gradient episode"),
        segment: int = typer.Option(20, help="substeps per env step (checkpoint segment)"),
        batch: int = typer.Option(1, help="batched scenes B"),
        device: str = typer.Option("cpu", help="cpu | cuda"),
        dtype: str = typer.Option("float32", help="float32 | float64"),
        svd: str = typer.Option("jacobi-warm", help="3×3 SVD of the return mapping: jacobi-warm | jacobi | warp"),
        adjoint: str = typer.Option("hand", help="adjoints of the gradient: hand (written out) | auto (Warp's)"),
        both: bool = typer.Option(False, "--compare-svd", help="run warp's SVD and jacobi, interleaved"),
        both_warm: bool = typer.Option(False, "--compare-warm", help="run jacobi and jacobi-warm, interleaved"),
        both_adjoints: bool = typer.Option(False, "--compare-adjoint", help="run both adjoints, interleaved"),
        keep_segments: bool = typer.Option(False, "--keep-segments", help="the gradient keeps every segment's "
                                           "workspace instead of re-running it (memory for speed)"),
        repeats: int = typer.Option(3, min=1, help="forward/gradient episode pairs; the best of each is reported"),
        json_path: Path = typer.Option(None, "--json", help="write the result here")) -> None:
    """Forward substeps/s, per-phase ms per substep (forward and adjoint), gradient/forward time ratio, peak memory."""
    from doughlab.bench.sim import COMPARISONS, compare_variants, run_sim_bench, write_result

    option = "svd" if both else "warm" if both_warm else "adjoint" if both_adjoints else None
    if option:
        result = write_result(compare_variants(option, particles, tuple(grid), substeps, segment, batch, device, dtype),
                              json_path)
        field, baseline, candidate = COMPARISONS[option]
        for name in (baseline, candidate):
            print_table(f"doughlab bench sim ({field}={name})", result[name])
        print_table(f"{candidate} vs {baseline}", {k: v for k, v in result.items() if "speedup" in k})
        return
    result = write_result(run_sim_bench(particles, tuple(grid), substeps, segment, batch, device, dtype,
                                        repeats=repeats, svd=svd, adjoint=adjoint,
                                        keep_segments=keep_segments), json_path)
    print_table("doughlab bench sim", result)


@app.command("expert")
def expert(preset: Preset = typer.Option(Preset.tiny, help=PRESET_HELP),
           configs: int = typer.Option(4, min=1, help="training configurations"),
           iterations: int = typer.Option(None, help="Adam iterations (default: the preset's)"),
           lr: float = typer.Option(None, help="learning rate (default: the preset's)"),
           score_every: int = typer.Option(None, help="score the plan every N iterations (with --batch and 1: the "
                                           "JSON adds `sparser_scoring`, what shorter runs and sparser scoring keep)"),
           batch: int = typer.Option(None, help="batched expert: B configurations per batched simulation"),
           sequential: bool = typer.Option(True, help="with --batch: also run one at a time and compare"),
           emd_weight: float = typer.Option(None, help="with --batch: weight of the final state's EMD in the "
                                                       "expert's loss (default 0: PlasticineLab's loss)"),
           softness: float = typer.Option(None, help="with --batch: roller contact softness of the optimised "
                                                     "episodes (default: the preset's, 666)"),
           reset_at_bounds: bool = typer.Option(None, "--reset-at-bounds/--no-reset-at-bounds",
                                                help="with --batch: projected Adam (momentum pushing an action out "
                                                     "of its bound zeroed)"),
           json_path: Path = typer.Option(None, "--json", help="write the result here")) -> None:
    """Seconds and score per expert demo; iterations saved by the scripted warm start vs zero init.

    With --batch B: the batched expert, seconds per demo and scores, batched vs one at a time."""
    from doughlab.bench.expert import run_batch_bench, run_expert_bench
    from doughlab.bench.results import write_result

    if batch is not None:
        if batch < 1:
            typer.echo(f"error: --batch must be ≥ 1, got {batch}", err=True)
            raise typer.Exit(2)
        try:
            result = run_batch_bench(preset.value, configs, batch, iterations, score_every, lr, sequential, json_path,
                                     emd_weight, softness, reset_at_bounds)
        except ValueError as e:
            typer.echo(f"error: {e}", err=True)
            raise typer.Exit(2) from None
        print_table("doughlab bench expert --batch", {k: v for k, v in result.items()
                                                       if not isinstance(v, list | dict)})
        return

    result = write_result(run_expert_bench(preset.value, configs, iterations, score_every, lr), json_path)
    print_table("doughlab bench expert", {k: v for k, v in result.items() if k != "rows"})
    for row in result["rows"]:
        Console().print(f"{row['config']}: warm {row['scripted']['init_score']:.3f}→{row['scripted']['score']:.3f}, "
                        f"zero →{row['zero']['score']:.3f}; iterations to reach warm final: "
                        f"{row['iterations_to_warm_final']}")


@app.command("policies")
def policies(preset: Preset = typer.Option(Preset.quick, help=PRESET_HELP),
             encoder: str = typer.Option("pointnet2", help="pointnet2 | pointnet"),
             kinds: str = typer.Option("bc,bc-gaussian,ibc-dfo,ibc-langevin,diffusion",
                                       help="comma-separated policy kinds"),
             chunk: int = typer.Option(1, help="actions predicted per inference (H)"),
             execute: int = typer.Option(1, help="actions executed per inference (K ≤ H); latency per action = "
                                                 "latency per inference / K"),
             calls: int = typer.Option(50, help="timed predict calls per kind"),
             train_steps: int = typer.Option(3, help="timed training steps per kind"),
             threads: int = typer.Option(1, min=1, help="torch CPU threads"),
             batch_size: int = typer.Option(100, help="training batch (the paper's 100; the quick study's 32)"),
             precision: str = typer.Option("float32", help="training steps in float32 | bfloat16 (autocast)"),
             predict_precision: str = typer.Option("float32", help="predict calls in float32 | bfloat16 (autocast)"),
             json_path: Path = typer.Option(None, "--json", help="write the result here")) -> None:
    """Action-selection latency (1 observation, 512+256 points) and training samples/s per policy kind."""
    from doughlab.bench.policies import run_policies_bench, write_result
    from doughlab.policies.precision import slow_bfloat16_message

    chosen = tuple(k.strip() for k in kinds.split(","))
    try:
        for which, prec in (("--precision", precision), ("--predict-precision", predict_precision)):
            if prec == "bfloat16" and (slow := slow_bfloat16_message(prec)) is not None:
                typer.echo(f"warning: {which} bfloat16: {slow}", err=True)
        bench = run_policies_bench(preset.value, encoder, chosen, calls=calls, train_steps=train_steps,
                                   threads=threads, chunk=chunk, execute=execute, batch_size=batch_size,
                                   precision=precision, predict_precision=predict_precision)
    except ValueError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    result = write_result(bench, json_path)
    for kind, row in result["methods"].items():
        print_table(f"doughlab bench policies: {kind} ({preset.value}, {encoder})", row)


@app.command("env")
def env(preset: Preset = typer.Option(Preset.quick, help=PRESET_HELP),
        batch: int = typer.Option(16, help="scenes B in the one batched simulator"),
        steps: int = typer.Option(0, help="vectorised steps (0: one episode, the preset's horizon)"),
        baseline: bool = typer.Option(True, help="also measure B = 1 in the same run (speedup_vs_batch1)"),
        device: str = typer.Option("cpu", help="simulator device: cpu | cuda"),
        threads: int = typer.Option(1, min=1, help="torch CPU threads"),
        seed: int = typer.Option(0, help="seed of the configurations and random actions"),
        json_path: Path = typer.Option(None, "--json", help="write the result here")) -> None:
    """Vector-env steps/s (all scenes) and per-step ms: simulation, observation, loss, EMD, reset, other."""
    from doughlab.bench.env import run_env_bench, write_result

    try:
        bench = run_env_bench(preset.value, batch, steps or None, device, seed, threads, baseline)
        result = write_result(bench, json_path)
    except ValueError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    flat = {k: v for k, v in result.items() if not isinstance(v, dict | list)}
    flat.update({f"per_step_ms.{k}": v for k, v in result["per_step_ms"].items()})
    if "batch1" in result:
        flat["batch1.env_steps_per_s"] = result["batch1"]["env_steps_per_s"]
    print_table("doughlab bench env", flat)


@app.command("sac")
def sac(preset: Preset = typer.Option(Preset.quick, help=PRESET_HELP),
        steps: int = typer.Option(3000, help="environment steps of the timed run"),
        n_envs: int = typer.Option(0, help="training scenes (0: the preset's)"),
        env_processes: int = typer.Option(1, help="worker processes the batched simulator's scenes are split over"),
        updates_per_step: float = typer.Option(0.0, help="gradient steps per env step (0: the preset's)"),
        batch_size: int = typer.Option(0, help="SAC batch size (0: the preset's)"),
        learning_starts: int = typer.Option(-1, help="random warm-up steps (-1: the preset's)"),
        seed: int = typer.Option(0, help="seed of SB3, the networks and the envs"),
        threads: int = typer.Option(1, min=1, help="torch threads per process"),
        json_path: Path = typer.Option(None, "--json", help="write the result here")) -> None:
    """SAC env steps/s (overall and after the warm-up), collection vs updates, against 50 on 2 cores."""
    from doughlab.bench.sac import run_sac_bench, write_result

    overrides = {"n_envs": n_envs or None, "env_processes": env_processes,
                 "updates_per_step": updates_per_step or None, "batch_size": batch_size or None,
                 "learning_starts": None if learning_starts < 0 else learning_starts, "torch_threads": threads}
    try:
        result = write_result(run_sac_bench(preset.value, steps, seed, **overrides), json_path)
    except ValueError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    print_table("doughlab bench sac", result)


@app.command("departures")
def departures(preset: Preset = typer.Option(Preset.quick, help=PRESET_HELP),
               variants: str = typer.Option("base,vertical-half,support-pl,episode-2x",
                                            help="comma-separated variants (the others are paired with base)"),
               train: int = typer.Option(6, help="training configurations (spread over the 125)"),
               heldout: int = typer.Option(4, help="held-out configurations (the first N)"),
               sigmas: str = typer.Option("0.1,0.3", help="comma-separated action-noise standard deviations"),
               draws: int = typer.Option(4, help="noisy replays per σ and configuration"),
               workers: int = typer.Option(1, help="processes (one core each)"),
               seed: int = typer.Option(0, help="seed of the action noise"),
               json_path: Path = typer.Option(None, "--json", help="write (and resume) the result here")) -> None:
    """The task's departures from PlasticineLab: expert score and score lost to action noise per variant."""
    from doughlab.bench.departures import run_departures_bench

    chosen = tuple(v.strip() for v in variants.split(",") if v.strip())
    try:
        noise = tuple(float(s) for s in sigmas.split(","))
    except ValueError:
        typer.echo(f"error: --sigmas must be comma-separated numbers, got {sigmas!r}", err=True)
        raise typer.Exit(2) from None

    def show(row: dict) -> None:
        lost = ", ".join(f"σ {s}: {row['score'] - sum(v) / len(v):+.3f}" for s, v in row["noisy_scores"].items())
        Console().print(f"{row['variant']} {row['config']}: expert {row['score']:.3f} (warm start "
                        f"{row['warm_start_score']:.3f}); lost to noise {lost}")

    try:
        result = run_departures_bench(preset.value, chosen, train, heldout, noise, draws, workers, seed, json_path,
                                      show)
    except ValueError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    for name, row in result["variants"].items():
        flat = {k: v for k, v in row.items() if not isinstance(v, dict | type(None))}
        flat.update({f"lost σ={s}": v for s, v in row["score_lost_to_noise"].items()})
        if row["expert_score_vs_base"]:
            d = row["expert_score_vs_base"]
            flat["expert − base [95 % CI]"] = f"{d['mean']:+.3f} [{d['ci95'][0]:+.3f}, {d['ci95'][1]:+.3f}]"
        print_table(f"doughlab bench departures: {name}", flat)


@app.command("workers")
def workers(preset: Preset = typer.Option(Preset.quick, help=PRESET_HELP),
            counts: str = typer.Option("1,2", "--workers", help="comma-separated worker counts to compare"),
            seeds: int = typer.Option(2, min=1, help="training seeds of the small study"),
            methods: str = typer.Option("bc,ibc-dfo,scripted", help="comma-separated methods of the small study"),
            demos: int = typer.Option(4, help="demonstrations (one per job)"),
            train_steps: int = typer.Option(150, help="gradient steps per training run"),
            heldout: int = typer.Option(4, help="held-out configurations evaluated"),
            train_configs: int = typer.Option(2, help="training configurations evaluated"),
            out: Path = typer.Option(Path("runs/bench-workers"), help="where the runs go (OUT/w<N>, from scratch)"),
            keep: bool = typer.Option(False, help="keep the run directories"),
            json_path: Path = typer.Option(None, "--json", help="write the result here")) -> None:
    """Speed-up of `doughlab reproduce` per stage from the first worker count to the others (same small study)."""
    from doughlab.bench.workers import run_workers_bench, write_result

    try:
        chosen = tuple(int(w) for w in counts.split(","))
    except ValueError:
        typer.echo(f"error: --workers must be comma-separated integers, got {counts!r}", err=True)
        raise typer.Exit(2) from None
    names = tuple(m.strip() for m in methods.split(","))
    result = write_result(run_workers_bench(out, preset.value, chosen, seeds, names, demos, train_steps, heldout,
                                            train_configs, keep), json_path)
    for name, run in result["runs"].items():
        flat = {f"{k} s": v for k, v in run["stages_s"].items()}
        flat.update({f"speed-up {k}": v for k, v in run["speedup"].items()})
        flat.update({"efficiency": run["efficiency"],
                     **{f"job slowdown {k}": v for k, v in run["job_slowdown"].items()}})
        print_table(f"doughlab bench workers: {name} ({preset.value})", flat)
    Console().print(f"largest difference of a score mean between worker counts: {result['max_score_difference']:.3g}")
