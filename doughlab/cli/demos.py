"""``doughlab demos ...``: demonstration datasets (``info``, ``generate``, ``relabel``, ``view``, ``compare``)."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from doughlab.cli.errors import ErrorHandlingGroup
from doughlab.cli.options import PRESET_HELP, Preset

app = typer.Typer(help="Demonstration datasets: generate, relabel, inspect, view, compare.", no_args_is_help=True,
                  cls=ErrorHandlingGroup)


@app.callback()
def _group() -> None:
    """Demonstration datasets: generate, relabel, inspect, view, compare."""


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

    from doughlab.data import DemoStore

    with DemoStore(path, mode="r") as store:
        summary = store.summary()
        if verify:
            summary["verified_episodes"] = store.verify()
    if as_json:
        typer.echo(json.dumps(summary, indent=2))
        return
    spe = summary["steps_per_episode"]
    t = Table(title=f"demo store {summary['path']}", show_header=False)
    t.add_row("format version", str(summary["format_version"]))
    t.add_row("episodes", str(summary["episodes"]))
    t.add_row("steps", f"{summary['steps']}  (per episode {spe['min']}–{spe['max']}, "
                       f"mean {_fmt(spe['mean'], 1)})")
    t.add_row("expert score", f"{_fmt(summary['expert_score_mean'])} ± {_fmt(summary['expert_score_std'])}"
              f"  (min {_fmt(summary['expert_score_min'])}, max {_fmt(summary['expert_score_max'])})"
              f"  over {summary['expert_score_count']} episodes")
    if "relabelled" in summary:
        r = summary["relabelled"]
        t.add_row("relabelled", f"{r['episodes']} episodes: the expert's re-plans {_fmt(r['expert_score_mean'])}, "
                                f"the policy's own episodes {_fmt(r['policy_score_mean'])}")
    if "actions" in summary:
        acts = summary["actions"]
        dims = ", ".join(f"[{_fmt(lo, 2)}, {_fmt(hi, 2)}]" for lo, hi in zip(acts["min"], acts["max"], strict=True))
        t.add_row("actions", f"per dimension {dims}; at the env's bound (±1) on "
                             f"{' / '.join(f'{x:.0%}' for x in acts['at_bound'])} of the steps, "
                             f"any dimension on {acts['any_at_bound']:.0%}")
    for name, a in summary["arrays"].items():
        shape = ", ".join(["T", *map(str, a["step_shape"])])
        t.add_row(f"data/{name}", f"({shape}{',' if not a['step_shape'] else ''}) {a['dtype']}")
    t.add_row("size on disk", f"{summary['bytes'] / 2**20:.2f} MiB")
    if summary["attrs"]:
        t.add_row("attributes", json.dumps(summary["attrs"]))
    if verify:
        t.add_row("verified", f"{summary['verified_episodes']} episodes match their digests")
    Console().print(t)


@app.command("generate")
def generate(
    preset: Preset = typer.Option(Preset.quick, help=PRESET_HELP),
    split: str = typer.Option("train", help="configurations to sample: train | heldout"),
    episodes: int = typer.Option(150, help="number of demonstrations"),
    out: Path = typer.Option(..., help="demo store directory (resumed if it exists)"),
    workers: int = typer.Option(None, help="parallel workers (default: all cores)"),
    executor: str = typer.Option("local", help="local | ray"),
    address: str = typer.Option(None, help="Ray cluster address (ray executor)"),
    seed: int = typer.Option(0, help="dataset seed"),
    iterations: int = typer.Option(None, help="expert Adam iterations (default: the preset's)"),
    lr: float = typer.Option(None, help="expert learning rate (default: the preset's)"),
    init: str = typer.Option(None, help="expert warm start: scripted | zero"),
    emd_weight: float = typer.Option(None, help="expert: weight of the final state's EMD added to PlasticineLab's "
                                                "loss (default 0: PL's loss; README \"The EMD term\")"),
    softness: float = typer.Option(None, help="expert: roller contact softness of the optimised episodes (default: "
                                              "the preset's, PlasticineLab's 666; 0 = the env's hard contact)"),
    reset_at_bounds: bool = typer.Option(None, "--reset-at-bounds/--no-reset-at-bounds",
                                         help="expert: zero Adam's momentum that pushes an action at its bound "
                                              "outwards (projected Adam; README \"Momentum at the bounds\")"),
    batch: int = typer.Option(1, help="demonstrations optimised together in one batched simulation per task"),
) -> None:
    """Generate expert demonstrations by trajectory optimisation (resumable; skips finished episodes)."""
    from doughlab.data.demos import generate_demos
    from doughlab.expert import expert_settings

    try:
        settings = expert_settings(preset.value, iterations=iterations, lr=lr, init=init, emd_weight=emd_weight,
                                   softness=softness, reset_at_bounds=reset_at_bounds)
    except ValueError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    for bad, message in ((batch < 1, f"--batch must be ≥ 1, got {batch}"),
                         (episodes < 1, f"--episodes must be ≥ 1, got {episodes}"),
                         (split not in ("train", "heldout"), f"--split must be train or heldout, got {split!r}")):
        if bad:
            typer.echo(f"error: {message}", err=True)
            raise typer.Exit(2)
    summary = generate_demos(out, preset.value, split, episodes, workers, executor, address, seed, settings,
                             batch=batch)
    typer.echo(json.dumps({k: summary[k] for k in ("store", "episodes", "steps", "written", "skipped",
                                                    "expert_score_mean", "wall_s") if k in summary}, indent=2))
    if summary.get("failed"):
        typer.echo(f"failed episodes: {summary['failed']}", err=True)
        raise typer.Exit(1)


@app.command("relabel")
def relabel(
    data: Path = typer.Argument(..., help="demo store to start from (its episodes are copied first)"),
    policy: Path = typer.Option(..., help="policy checkpoint directory (e.g. RUN/train/bc/seed0/best)"),
    out: Path = typer.Option(..., help="new store: DATA's episodes + the expert's re-plans (resumed if it exists)"),
    from_steps: str = typer.Option(None, help="lo:hi, the step the expert re-plans from, drawn per configuration "
                                              "(default: T//6:T−T//6 of the horizon T, 4:20 at quick)"),
    configs: int = typer.Option(None, help="relabel the first N configurations in name order (default: all)"),
    seed: int = typer.Option(0, help="seed of the step draws and the policy's rollouts"),
    workers: int = typer.Option(None, help="parallel workers (default: all cores)"),
    executor: str = typer.Option("local", help="local | ray"),
    address: str = typer.Option(None, help="Ray cluster address (ray executor)"),
    iterations: int = typer.Option(None, help="expert Adam iterations (default: the preset's)"),
    lr: float = typer.Option(None, help="expert learning rate (default: the preset's)"),
    batch: int = typer.Option(5, help="re-plans optimised together in one batched simulation per task"),
) -> None:
    """DAgger-style relabelling: roll the policy out on DATA's configurations; the expert keeps the policy's first
    t actions and re-plans the rest; the re-plans (labelled from t on) join DATA's episodes in OUT."""
    from doughlab.policies.relabel import RelabelError, relabel_store

    steps = None
    if from_steps is not None:
        try:
            lo, hi = (int(x) for x in from_steps.split(":"))
        except ValueError:
            raise RelabelError(f"--from-steps must be lo:hi (two integers), got {from_steps!r}") from None
        steps = (lo, hi)
    summary = relabel_store(data, policy, out, from_steps=steps, configs=configs, seed=seed, workers=workers,
                            executor=executor, address=address, batch=batch,
                            expert_overrides={"iterations": iterations, "lr": lr})
    typer.echo(json.dumps({k: summary[k] for k in ("store", "episodes", "steps", "copied", "relabelled", "written",
                                                    "skipped", "policy_score_mean", "relabel_score_mean",
                                                    "not_relabelled", "wall_s")}, indent=2))


@app.command("view")
def view(
    path: Path = typer.Argument(..., help="demo store directory"),
    episode: int = typer.Option(0, help="episode index"),
    out: Path = typer.Option(..., help="video file (.mp4 or .gif)"),
    fps: int = typer.Option(10, min=1),
) -> None:
    """Re-simulate a stored episode's actions and write a video of it."""
    from doughlab.data import DemoStore
    from doughlab.expert import replay
    from doughlab.tasks import write_video

    with DemoStore(path, mode="r") as store:
        ep = store.episode(episode)
    _, info, frames = replay(ep.meta["config"], ep.arrays["action"], ep.meta["preset"], render=True)
    written = write_video(frames, out, fps=fps)
    typer.echo(f"wrote {written} ({len(frames)} frames, final normalized EMD {info['normalized_emd']:.3f})")


@app.command("compare")
def compare(
    a: Path = typer.Argument(..., help="demo store A (the baseline)"),
    b: Path = typer.Argument(..., help="demo store B"),
    json_out: Path | None = typer.Option(None, "--json", help="also write the comparison as JSON here"),
    md_out: Path | None = typer.Option(None, "--md", help="also write the markdown report here"),
) -> None:
    """The two stores' experts episode by episode (same configuration and seed): B − A with 95 % CIs, the expert
    settings that differ, optimiser seconds per demonstration and the best-score-so-far curves."""
    from doughlab.evaluation.demo_compare import compare_demo_stores, demo_compare_markdown
    from doughlab.io import write_json, write_text

    result = compare_demo_stores(a, b)
    md = demo_compare_markdown(result)
    if json_out:
        write_json(json_out, result, indent=2)
    if md_out:
        write_text(md_out, md)
    typer.echo(md, nl=False)
