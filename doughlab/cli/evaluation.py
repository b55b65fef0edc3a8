"""``doughlab evaluate`` (one policy on a split) and ``doughlab reproduce`` (the whole study)."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from doughlab.cli.options import PRESET_HELP, Preset


def _fail(msg: str, code: int = 2) -> None:
    typer.echo(f"error: {msg}", err=True)
    raise typer.Exit(code)


def _emit(result: object, text: str, json_out: Path | None, md_out: Path | None) -> None:
    """Write ``result`` as JSON and ``text`` as markdown where asked, and print ``text``."""
    from doughlab.io import write_json, write_text

    if json_out is not None:
        write_json(json_out, result)
    if md_out is not None:
        write_text(md_out, text)
    typer.echo(text)


def evaluate_cmd(
    policy: str = typer.Option(..., help="policy checkpoint directory (or a training run's directory), or "
                                         "expert | scripted | noop | oracle"),
    out: Path = typer.Option(..., help="evaluation directory (resumed if it exists)"),
    preset: Preset = typer.Option(Preset.quick, help=f"{PRESET_HELP} (the preset the policy was trained at)"),
    split: str = typer.Option("heldout", help="heldout | train"),
    episodes: int = typer.Option(None, help="evaluate a spread of this many configurations (default: all)"),
    configs: str = typer.Option(None, help="comma-separated configuration names instead (e.g. heldout-00,heldout-03)"),
    seed: int = typer.Option(0, help="observation-sampling and inference seed"),
    videos: int = typer.Option(3, help="record a video of the first N configurations"),
    workers: int = typer.Option(2, help="parallel worker processes"),
    batch: int = typer.Option(5, help="a trained policy's episodes stepped together in one batched simulator "
                                      "(1: one at a time)"),
    rollouts: int = typer.Option(1, help="episodes per configuration, seeds SEED, SEED+1, …; their mean is the "
                                         "configuration's score (OUT/rollout-<r>/, OUT/rollouts.json)"),
    executor: str = typer.Option("local", help="local | ray"),
    address: str = typer.Option(None, help="Ray cluster address (ray executor)"),
    demos: Path = typer.Option(None, help="expert only: a demo store whose plans are replayed where they match"),
    policy_set: list[str] = typer.Option(None, "--policy-set",
                                         help="checkpoints only: replace a config field when loading, e.g. "
                                              "--policy-set samples=16 (diffusion: mode of 16 draws) or "
                                              "--policy-set dfo.n_samples=4096; repeatable"),
    execute: int = typer.Option(None, help="checkpoints only: actions executed before re-planning (1 ≤ K ≤ the "
                                           "chunk H; default: the setting's K)"),
    ensemble: float = typer.Option(None, help="checkpoints only: ACT's temporal ensembling with coefficient m ≥ 0 "
                                              "(query every step, average the chunks covering it, weight exp(−m·i), "
                                              "i = 0 the oldest; ACT: 0.01)"),
    precision: str = typer.Option(None, help="checkpoints only: each query in float32 (default) | bfloat16 "
                                             "(autocast)"),
    as_json: bool = typer.Option(False, "--json", help="print the summary as JSON"),
) -> None:
    """Roll a policy on each configuration of a split: per-configuration normalized EMD, mean ± std,
    inference time per step, videos (OUT/per_config.json, OUT/summary.json, OUT/videos/)."""
    from doughlab.evaluation import AgentError, EvaluationError, evaluate
    from doughlab.policies.overrides import parse_overrides

    names = [c.strip() for c in configs.split(",") if c.strip()] if configs else None
    try:
        overrides = parse_overrides(policy_set or [])
        summary = evaluate(policy, out, preset=preset.value, split=split, episodes=episodes, configs=names, seed=seed,
                           videos=videos, workers=workers, executor=executor, address=address, plan_cache=demos,
                           batch=batch, rollouts=rollouts, overrides=overrides or None,
                           execution={k: v for k, v in (("execute", execute), ("ensemble", ensemble),
                                                                 ("precision", precision)) if v is not None} or None)
    except (AgentError, EvaluationError, ValueError) as e:
        _fail(str(e))
    if as_json:
        typer.echo(json.dumps(summary, indent=2))
        return
    if rollouts > 1:
        means = summary["rollout_means"]
        typer.echo(f"{summary['label']}: {rollouts} rollouts per configuration (rollout means {min(means):.3f} to "
                   f"{max(means):.3f}; per-configuration std {summary['per_config_std_mean']:.3f} on average)")
    typer.echo(f"{summary['label']} on {summary['n']} {split} configurations ({preset.value}): normalized EMD "
               f"{summary['score_mean']:.3f} ± {summary['score_std']:.3f} (min {summary['score_min']:.3f}, max "
               f"{summary['score_max']:.3f}), {summary['inference_ms_per_step']:.2f} ms/step; "
               f"{summary['n_failed']} failed → {out}")


def _parse_sets(items: list[str] | None) -> dict[str, str]:
    out = {}
    for item in items or []:
        if "=" not in item:
            _fail(f"--set expects key=value, got {item!r}")
        k, v = item.split("=", 1)
        out[k.strip()] = v.strip()
    return out


def reproduce_cmd(
    preset: Preset = typer.Option(Preset.quick, help="tiny (minutes, CI) | quick (CPU default; about 1 h per "
                                                     "seed on 2 cores after about 40 min of demonstrations) | "
                                                     "paper (GPUs / a cluster)"),
    seeds: int = typer.Option(1, help="training seeds per learned method"),
    first_seed: int = typer.Option(0, help="the first training seed (seeds FIRST … FIRST+SEEDS−1): more seeds of a "
                                           "study run elsewhere, joined by `doughlab merge`"),
    out: Path = typer.Option(None, help="run directory (default runs/reproduce-PRESET); rerun to resume"),
    workers: int = typer.Option(None, help="parallel worker processes (default: the preset's)"),
    executor: str = typer.Option("local", help="local | ray"),
    address: str = typer.Option(None, help="Ray cluster address (ray executor)"),
    set_: list[str] = typer.Option(None, "--set", help="override a setting, e.g. --set demo_episodes=4 "
                                                       "(see docs: ReproduceSettings)"),
    stages: str = typer.Option("demos,train,evaluate,report", help="comma-separated stages to run"),
    quiet: bool = typer.Option(False, "--quiet", help="no progress display"),
) -> None:
    """Generate demonstrations, train every method, evaluate all plus the expert, and write the table,
    heatmap, rollouts, contact sheet and report.html into OUT (resumable: rerun to continue)."""
    from doughlab.evaluation import ReproduceError, reproduce

    overrides = _parse_sets(set_)
    if workers is not None:
        overrides["workers"] = str(workers)
    out = out or Path(f"runs/reproduce-{preset.value}")
    try:
        results = reproduce(out, preset=preset.value, seeds=seeds, overrides=overrides, executor=executor,
                            address=address, progress=not quiet, first_seed=first_seed,
                            stages=[s.strip() for s in stages.split(",") if s.strip()])
    except (ReproduceError, ValueError) as e:
        _fail(str(e))
    if results and (out / "results.md").is_file():
        typer.echo((out / "results.md").read_text())
        typer.echo(f"report: {out / 'report.html'}")


def compare_cmd(
    run_a: Path = typer.Argument(..., help="run directory A (the reference)"),
    run_b: Path = typer.Argument(None, help="run directory B (the variant); without it, A's own rows are compared "
                                 "(the study's paired differences, as in its results.md)"),
    methods: str = typer.Option(None, help="comma-separated methods (default: every method evaluated in both)"),
    json_out: Path = typer.Option(None, "--json", help="write the comparison here as JSON"),
    md_out: Path = typer.Option(None, "--md", help="write the markdown table here"),
) -> None:
    """Two reproduce runs side by side: per method and split, the paired difference B − A over the (seed,
    configuration) episodes both evaluated, with a 95 % bootstrap CI and a t interval over seeds, and the settings
    that differ. With one run: the study's own paired differences (its rows against each other)."""
    from doughlab.evaluation.compare import compare_markdown, compare_runs, study_comparisons
    from doughlab.evaluation.context import ReproduceError
    from doughlab.io import write_json

    names = [m.strip() for m in methods.split(",") if m.strip()] if methods else None
    try:
        if run_b is None:
            result, text = study_comparisons(run_a, names)
        else:
            result = compare_runs(run_a, run_b, names)
            text = compare_markdown(result)
    except ReproduceError as e:
        _fail(str(e))
    if json_out is not None:
        write_json(json_out, result)
    if md_out is not None:
        md_out.parent.mkdir(parents=True, exist_ok=True)
        md_out.write_text(text)
    typer.echo(text)


def publish_cmd(
    run: Path = typer.Argument(..., help="a finished reproduce run directory"),
    dest: Path = typer.Argument(..., help="where its small outputs go (e.g. docs/quick, to commit)"),
    all_heatmaps: bool = typer.Option(False, "--all-heatmaps", help="also every method's own heatmap_<method>.png"),
) -> None:
    """Copy a finished study's small outputs (table, metadata, per-episode scores, training logs, figures) into
    DEST with a manifest of their SHA-256 (DEST/published.json); demonstrations and checkpoints stay behind."""
    from doughlab.evaluation.context import ReproduceError
    from doughlab.evaluation.publish import MANIFEST, publish

    try:
        manifest = publish(run, dest, all_heatmaps)
    except ReproduceError as e:
        _fail(str(e))
    typer.echo(f"copied {len(manifest['files'])} files from {run} to {dest} ({dest / MANIFEST})")
    if manifest["kept"]:
        typer.echo(f"kept from before (not in this run): {', '.join(manifest['kept'])}")


def merge_cmd(
    parts: list[Path] = typer.Argument(..., help="two or more reproduce run directories or published studies of one "
                                       "study, each with other training seeds (reproduce --first-seed)"),
    out: Path = typer.Option(..., "--out", help="where the merged study goes (not one of the parts)"),
) -> None:
    """Join parts of one study that ran different training seeds (on other machines or in other sittings) into one
    table: results.json|md|csv, per-episode scores, training logs, heatmaps and report.html over all their seeds."""
    from doughlab.evaluation.context import ReproduceError
    from doughlab.evaluation.merge import merge_studies

    try:
        results = merge_studies(parts, out)
    except ReproduceError as e:
        _fail(str(e))
    seeds = sorted({s for r in results["methods"].values() for s in r["seeds"]})
    typer.echo((out / "results.md").read_text())
    typer.echo(f"merged {len(parts)} parts, seeds {', '.join(map(str, seeds))} → {out}")


def convergence_cmd(
    study: Path = typer.Argument(..., help="a reproduce run directory or a published study (e.g. docs/quick)"),
    json_out: Path = typer.Option(None, "--json", help="write the per-run classification here as JSON"),
) -> None:
    """Did the imitation budget suffice? Per learner: runs stopped by the plateau, runs budget-bound (their whole
    budget used, the best checkpoint within its last validation interval), runs whose best was the first validation."""
    from doughlab.evaluation.convergence import convergence_markdown, study_convergence
    from doughlab.io import write_json

    conv, labels = study_convergence(study)
    if json_out is not None:
        write_json(json_out, conv)
    typer.echo(convergence_markdown(conv, labels) or f"{study}: no validated training run")


def rollout_stats_cmd(
    study: Path = typer.Argument(..., help="a reproduce run directory (its eval/ records)"),
    methods: str = typer.Option("", help="comma-separated methods (default: every one evaluated)"),
    json_out: Path = typer.Option(None, "--json", help="write the statistics here as JSON"),
    md_out: Path = typer.Option(None, "--md", help="write the markdown table here"),
    plot: Path = typer.Option(None, "--plot", help="write the roller's distance from the expert's path against the "
                                                   "step here (PNG)"),
    expert_from: Path = typer.Option(None, "--expert-from", help="take the expert's episodes from this run (one "
                                                                 "evaluated on the same configurations)"),
) -> None:
    """How each method acts closed loop: its actions' step-to-step change, sign flips and share at the bound, and
    its roller path's distance from the expert's on the same configurations."""
    from doughlab.evaluation.rollout_stats import rollout_markdown, rollout_stats

    chosen = [m.strip() for m in methods.split(",") if m.strip()] or None
    stats = rollout_stats(study, chosen, expert_from)
    _emit(stats, rollout_markdown(stats), json_out, md_out)
    if plot is not None:
        from doughlab.evaluation.figures import path_gap_figure

        typer.echo(f"wrote {path_gap_figure(stats, plot)}")


def calibrate_cmd(
    study: Path = typer.Argument(..., help="a reproduce run directory or a published study (e.g. docs/quick)"),
    seeds: str = typer.Option("1,2,3,5,10", help="comma-separated numbers of seeds to simulate"),
    effect: float = typer.Option(0.15, help="the true difference for the power column (normalized EMD)"),
    sims: int = typer.Option(400, min=1, help="simulated comparisons per number of seeds and case"),
    seed: int = typer.Option(0, help="seed of the simulation and its bootstraps"),
    json_out: Path = typer.Option(None, "--json", help="write the measurement here as JSON"),
    md_out: Path = typer.Option(None, "--md", help="write the markdown tables here"),
) -> None:
    """How often the study's CIs resolve a difference that is not there, at 1, 2, 3, 5, 10 seeds: run-to-run
    variance from the study's own seeds, every seed pair compared as two one-seed runs, and simulated nulls and
    power for the bootstrap and for Student's t over the seeds."""
    from doughlab.evaluation.calibration import calibrate, calibration_markdown

    try:
        counts = tuple(int(s) for s in seeds.split(",") if s.strip())
    except ValueError:
        _fail(f"--seeds must be comma-separated whole numbers, got {seeds!r}")
    result = calibrate(study, counts, effect, sims, seed)
    text = calibration_markdown(result)
    _emit(result, text, json_out, md_out)


def ordering_cmd(
    studies: list[Path] = typer.Argument(..., help="reproduce run directories (report written) or published "
                                         "studies, e.g. docs/quick docs/pilots/*"),
    split: str = typer.Option("heldout", help="heldout | train | both"),
    json_out: Path = typer.Option(None, "--json", help="write the cells and counts here as JSON"),
    md_out: Path = typer.Option(None, "--md", help="write the markdown tables here"),
) -> None:
    """The paper's claim, IBC-Langevin > IBC-DFO > explicit BC, across studies: each study's and setting's three
    paired differences with their intervals, and how many cells are positive or resolved either way."""
    from doughlab.evaluation.context import SPLITS, ReproduceError
    from doughlab.evaluation.ordering import ordering, ordering_markdown

    if split not in (*SPLITS, "both"):
        _fail(f"--split must be heldout, train or both, got {split!r}")
    try:
        result = ordering(studies, SPLITS if split == "both" else (split,))
    except ReproduceError as e:
        _fail(str(e))
    text = ordering_markdown(result)
    _emit(result, text, json_out, md_out)
