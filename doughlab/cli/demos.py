"""``doughlab demos ...``: demonstration datasets (``info`` here; ``generate`` and ``view`` join this group)."""

from __future__ import annotations

import json
from pathlib import Path

import typer

app = typer.Typer(help="Demonstration datasets: generate, inspect, view.", no_args_is_help=True)


@app.callback()
def _group() -> None:
    """Demonstration datasets: generate, inspect, view."""


def _fmt(x: float | None, digits: int = 3) -> str:
    return "–" if x is None else f"{x:.{digits}f}"


@app.command("info")
def info(
    path: Path = typer.Argument(..., help="Demo store directory (zarr)."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
    verify: bool = typer.Option(False, "--verify", help="Recompute every episode's digest."),
) -> None:
    """Episodes, steps, expert-score summary and array shapes of a demo store."""
    from rich.console import Console
    from rich.table import Table

    from doughlab.data import DatasetError, DemoStore

    err = Console(stderr=True)
    try:
        with DemoStore(path, mode="r") as store:
            summary = store.summary()
            if verify:
                summary["verified_episodes"] = store.verify()
    except DatasetError as e:
        err.print(f"[red]error:[/red] {e}", highlight=False)
        raise typer.Exit(1) from None
    if as_json:
        typer.echo(json.dumps(summary, indent=2))
        return
    spe = summary["steps_per_episode"]
    t = Table(title=f"demo store {summary['path']}", show_header=False)
    t.add_row("format version", str(summary["format_version"]))
    t.add_row("episodes", str(summary["episodes"]))
    t.add_row("steps", f"{summary['steps']}  (per episode {spe['min']}–{spe['max']}, mean {_fmt(spe['mean'], 1)})")
    t.add_row("expert score", f"{_fmt(summary['expert_score_mean'])} ± {_fmt(summary['expert_score_std'])}"
              f"  (min {_fmt(summary['expert_score_min'])}, max {_fmt(summary['expert_score_max'])})"
              f"  over {summary['expert_score_count']} episodes")
    for name, a in summary["arrays"].items():
        t.add_row(f"data/{name}", f"(T, {', '.join(map(str, a['step_shape']))}) {a['dtype']}".replace("(T, )", "(T,)"))
    t.add_row("size on disk", f"{summary['bytes'] / 2**20:.2f} MiB")
    if summary["attrs"]:
        t.add_row("attributes", json.dumps(summary["attrs"]))
    if verify:
        t.add_row("verified", f"{summary['verified_episodes']} episodes match their digests")
    Console().print(t)
