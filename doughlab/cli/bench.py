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
        json_path: Path = typer.Option(None, "--json", help="write the result here")) -> None:
    """Forward substeps/s, particle-substeps/s, gradient/forward time ratio and peak memory."""
    from doughlab.bench.sim import run_sim_bench, write_result

    result = write_result(run_sim_bench(particles, tuple(grid), substeps, segment, batch, device, dtype), json_path)
    print_table("doughlab bench sim", result)


@app.command("expert")
def expert(preset: Preset = typer.Option(Preset.tiny, help=PRESET_HELP),
           configs: int = typer.Option(4, help="training configurations"),
           iterations: int = typer.Option(None, help="Adam iterations (default: the preset's)"),
           lr: float = typer.Option(None, help="learning rate (default: the preset's)"),
           score_every: int = typer.Option(None, help="score the plan every N iterations"),
           json_path: Path = typer.Option(None, "--json", help="write the result here")) -> None:
    """Seconds and score per expert demo; iterations saved by the scripted warm start vs zero init."""
    from doughlab.bench.expert import run_expert_bench
    from doughlab.io import write_json

    result = run_expert_bench(preset.value, configs, iterations, score_every, lr)
    if json_path:
        write_json(json_path, result, indent=2)
    print_table("doughlab bench expert", {k: v for k, v in result.items() if k != "rows"})
    for row in result["rows"]:
        Console().print(f"{row['config']}: warm {row['scripted']['init_score']:.3f}→{row['scripted']['score']:.3f}, "
                        f"zero →{row['zero']['score']:.3f}; iterations to reach warm final: "
                        f"{row['iterations_to_warm_final']}")


@app.command("policies")
def policies(preset: Preset = typer.Option(Preset.quick, help=PRESET_HELP),
             encoder: str = typer.Option("pointnet2", help="pointnet2 | pointnet"),
             kinds: str = typer.Option("bc,bc-gaussian,ibc-dfo,ibc-langevin", help="comma-separated policy kinds"),
             calls: int = typer.Option(50, help="timed predict calls per kind"),
             train_steps: int = typer.Option(3, help="timed training steps per kind"),
             threads: int = typer.Option(1, help="torch CPU threads"),
             json_path: Path = typer.Option(None, "--json", help="write the result here")) -> None:
    """Action-selection latency (1 observation, 512+256 points) and training samples/s per policy kind."""
    from doughlab.bench.policies import run_policies_bench, write_result

    chosen = tuple(k.strip() for k in kinds.split(","))
    result = write_result(run_policies_bench(preset.value, encoder, chosen, calls=calls, train_steps=train_steps,
                                             threads=threads), json_path)
    for kind, row in result["methods"].items():
        print_table(f"doughlab bench policies: {kind} ({preset.value}, {encoder})", row)
