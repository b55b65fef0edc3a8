"""`doughlab configs ...` (task configurations, presets, task benchmark) and `doughlab render`."""

from __future__ import annotations

import json
from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table

from doughlab.cli.errors import ErrorHandlingGroup
from doughlab.cli.options import PRESET_HELP, Preset

configs_app = typer.Typer(help="Task configurations and presets of the rolling task.", no_args_is_help=True,
                          cls=ErrorHandlingGroup)


def register(app: typer.Typer) -> None:
    """Add the ``configs`` group and the ``render`` command to the main app."""
    app.add_typer(configs_app, name="configs")
    app.command("render")(render)


def _fail(msg: str) -> None:
    typer.echo(f"error: {msg}", err=True)
    raise typer.Exit(2)


@configs_app.command("list")
def list_configs(split: str = typer.Option("train", help="train | heldout"),
                 as_json: bool = typer.Option(False, "--json", help="print JSON instead of a table")) -> None:
    """Print the canonical configurations of a split (125 train, 10 held-out)."""
    from doughlab.tasks.configs import configs_for_split

    try:
        cfgs = configs_for_split(split)  # type: ignore[arg-type]
    except ValueError as e:
        _fail(str(e))
    if as_json:
        typer.echo(json.dumps([c.to_dict() for c in cfgs], indent=1))
        return
    table = Table(title=f"{split} configurations ({len(cfgs)})")
    for col in ("name", "volume", "radius", "disc R", "distance", "angle°", "dough (x,z)", "roller (x,y,z)",
                "yaw°", "seed"):
        table.add_column(col, justify="right")
    import math

    for c in cfgs:
        table.add_row(c.name, f"{c.volume:.3e}", f"{c.radius:.4f}", f"{c.disc_radius:.4f}",
                      f"{c.target_distance:.3f}", f"{math.degrees(c.target_angle):.1f}",
                      f"({c.dough_pos[0]:.3f}, {c.dough_pos[1]:.3f})",
                      "(" + ", ".join(f"{v:.3f}" for v in c.roller_pos) + ")",
                      f"{math.degrees(c.roller_yaw):.1f}", str(c.seed))
    Console(width=max(Console().width, 150)).print(table)


@configs_app.command("show")
def show(config: str = typer.Argument(..., help="name (train-017, heldout-03) or JSON file")) -> None:
    """Validate a configuration and print it as JSON."""
    from doughlab.tasks.configs import ConfigError, load_config

    try:
        typer.echo(load_config(config).to_json(indent=1))
    except ConfigError as e:
        _fail(str(e))


@configs_app.command("presets")
def presets(as_json: bool = typer.Option(False, "--json")) -> None:
    """Print the presets: grid, particles, dt, substeps, horizon, action scale."""
    from doughlab.tasks.presets import PRESETS

    rows = [p.summary() for p in PRESETS.values()]
    if as_json:
        typer.echo(json.dumps(rows, indent=1))
        return
    table = Table(title="presets")
    for col in ("name", "grid", "cells", "dx", "particles", "dt", "substeps", "horizon", "episode s",
                "action scale (roll, yaw, vert)"):
        table.add_column(col, justify="right")
    for r in rows:
        table.add_row(r["name"], "×".join(map(str, r["grid"])), str(r["cells"]), f"{r['dx']:.4g}",
                      str(r["particles"]), f"{r['dt']:.3g}", str(r["substeps"]), str(r["horizon"]),
                      f"{r['episode_time_s']:.3g}", ", ".join(f"{v:.4g}" for v in r["action_scale"]))
    Console(width=max(Console().width, 150)).print(table)


@configs_app.command("ceiling")
def ceiling(split: str = typer.Option("heldout", help="train | heldout"),
            preset: Preset = typer.Option(Preset.quick, help=PRESET_HELP),
            draws: int = typer.Option(4, help="perfect final states drawn per configuration"),
            seed: int = typer.Option(0, help="seed of the draws"),
            json_path: Path = typer.Option(None, "--json", help="also write the result here")) -> None:
    """The score of a perfect episode: normalized EMD of the target disc filled by other particles, per
    configuration (the metric's ceiling; the target's own particles would score 1)."""
    from doughlab.tasks.ceiling import score_ceiling
    from doughlab.tasks.configs import configs_for_split

    try:
        cfgs = configs_for_split(split)  # type: ignore[arg-type]
        result = score_ceiling(cfgs, preset.value, draws, seed)
    except ValueError as e:
        _fail(str(e))
    result = {"split": split, "preset": preset.value, "seed": seed, **result}
    table = Table(title=f"perfect final state, {split} at {preset.value} ({draws} draws per configuration)")
    table.add_column("configuration")
    table.add_column("normalized EMD", justify="right")
    for name, v in result["per_config"].items():
        table.add_row(name, f"{v:.3f}")
    table.add_row("mean [min, max]", f"{result['mean']:.3f} [{result['min']:.3f}, {result['max']:.3f}]")
    Console().print(table)
    if json_path is not None:
        from doughlab.io import write_json

        write_json(json_path, result)
        typer.echo(f"wrote {json_path}")


@configs_app.command("bench")
def bench(presets: str = typer.Option("quick,paper", help="comma-separated presets"),
          config: str = typer.Option("train-062", help="configuration to time"),
          device: str = typer.Option("cpu", help="cpu | cuda"),
          repeats: int = typer.Option(2, min=1, help="timed repetitions (best kept)"),
          compare: str = typer.Option("", help="comma-separated configurations on which to compare the "
                                      "scripted policy's flattening across the presets"),
          out: Path = typer.Option(Path("runs/bench/tasks.json"), help="JSON output")) -> None:
    """Episode forward and forward+backward times per preset, and the scripted policy's flattening
    (normalized EMD, height) at each preset, written as JSON."""
    from doughlab.tasks.bench import bench_presets

    names = [p.strip() for p in presets.split(",") if p.strip()]
    cmp = [c.strip() for c in compare.split(",") if c.strip()]
    result = bench_presets(names, config, device, repeats, out, compare_configs=cmp or None)
    table = Table(title=f"task presets on {device} ({config})")
    cols = ("preset", "particles", "cells", "substeps/episode", "forward s", "fwd+bwd s", "scripted nEMD",
            "height ratio")
    for col in cols:
        table.add_column(col, justify="right")
    for name, r in result["presets"].items():
        table.add_row(name, str(r["particles"]), str(r["cells"]), str(r["substeps_per_episode"]),
                      f"{r['forward_s']:.3f}", f"{r['forward_backward_s']:.3f}", f"{r['scripted_nemd']:.3f}",
                      f"{r['height_ratio']:.3f}")
    Console(width=max(Console().width, 150)).print(table)
    if cmp:
        t2 = Table(title="scripted policy: normalized EMD / 95%-height ratio per preset")
        t2.add_column("config")
        for n in names:
            t2.add_column(n, justify="right")
        for c, row in result["flattening"].items():
            t2.add_row(c, *(f"{row[n]['nemd']:.3f} / {row[n]['height_ratio']:.3f}" for n in names))
        Console(width=max(Console().width, 150)).print(t2)
    typer.echo(f"wrote {out}")


def render(config: str = typer.Option(..., "--config", help="canonical name (train-017) or JSON file"),
           actions: str = typer.Option("scripted", "--actions",
                                       help="actions file (.npy, .json, .csv/.txt; T rows of 3), or "
                                            "'scripted' / 'noop'"),
           out: Path = typer.Option(Path("video.mp4"), "--out", help=".mp4 or .gif"),
           preset: Preset = typer.Option(Preset.quick, help=PRESET_HELP),
           fps: int = typer.Option(10, min=1), size: int = typer.Option(256, min=16, help="frame size in pixels"),
           device: str = typer.Option("cpu", help="simulator device")) -> None:
    """Run an episode in the env and write it as a video (dough, target outline, roller)."""
    from doughlab.tasks.configs import ConfigError, load_config
    from doughlab.tasks.video import load_actions, record_episode

    try:
        cfg = load_config(config)
        acts = load_actions(actions, cfg, preset.value)
        path, info = record_episode(cfg, acts, out, preset=preset.value, fps=fps, size=size, device=device)
    except (ConfigError, ValueError, FileNotFoundError) as e:
        _fail(str(e))
    typer.echo(f"wrote {path}: {len(acts)} steps, final loss {info['loss']:.4f}, "
               f"normalized EMD {info['normalized_emd']:.3f}")
