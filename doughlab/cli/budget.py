"""``doughlab budget``: held-out score against the number of demonstrations for every learner."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from doughlab.cli.evaluation import _parse_sets
from doughlab.cli.options import PRESET_HELP, Preset


def budget_cmd(
    preset: Preset = typer.Option(Preset.quick, help=f"{PRESET_HELP}: whose reproduce settings are used "
                                                       "(data, encoder, training budget)"),
    demos: str = typer.Option("25,50,125,150", help="comma-separated, strictly increasing demonstration counts"),
    methods: str = typer.Option("bc,bc-gaussian,ibc-dfo,ibc-langevin,diffusion", help="comma-separated learners"),
    seeds: int = typer.Option(1, help="training seeds per (learner, count)"),
    out: Path = typer.Option(..., help="run directory (a reproduce run's directory reuses its demos/); rerun "
                                       "to resume"),
    store: Path = typer.Option(None, help="demonstration store (default OUT/demos, generated like reproduce's "
                                          "when missing)"),
    workers: int = typer.Option(None, help="parallel worker processes (default: the preset's)"),
    executor: str = typer.Option("local", help="local | ray"),
    address: str = typer.Option(None, help="Ray cluster address (ray executor)"),
    set_: list[str] = typer.Option(None, "--set", help="override a reproduce setting, e.g. --set train_steps=2000"),
    quiet: bool = typer.Option(False, "--quiet", help="no progress display"),
) -> None:
    """Train each learner on the store's first n demonstrations for every n of --demos, evaluate on the
    held-out configurations, write OUT/budget.json (mean, std, 95 % CI, per-configuration scores) and
    OUT/budget.png (score vs n with CI bands). Finished (learner, n, seed) runs are skipped on a rerun."""
    from doughlab.evaluation.budget import budget

    overrides = _parse_sets(set_)
    if workers is not None:
        overrides["workers"] = str(workers)
    result = budget(out, preset=preset.value, demos=demos, methods=[m.strip() for m in methods.split(",") if m.strip()],
                    seeds=seeds, store=store, overrides=overrides, executor=executor, address=address,
                    progress=not quiet)  # a bad --demos etc. is a BudgetError: one line from cli.errors
    table = {m: {n: round(p["mean"], 3) if p["mean"] is not None else None for n, p in r["by_n"].items()}
             for m, r in result["methods"].items()}
    typer.echo(json.dumps({"held-out mean by n": table, "json": str(out / "budget.json"),
                           "figure": str(out / "budget.png")}, indent=1))
