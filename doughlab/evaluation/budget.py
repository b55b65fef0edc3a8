"""``budget``: held-out score against the number of demonstrations, for every learner (the budget figure).

Each learner of ``methods`` is trained, per seed, on the first ``n`` episodes of one demonstration store for
every ``n`` of ``demos`` (the store's coverage-first order makes the first 125 cover every training
configuration), then evaluated on the held-out configurations; everything else (data, encoder, training
steps, batch, held-out configurations) is the ``reproduce`` settings of the preset. The runs are
``reproduce``'s own stages on a :class:`BudgetContext` whose methods are the variants ``<method>@n<n>``
(:func:`doughlab.evaluation.methods.variant` with ``episodes=n``), so the layout under ``OUT/budget`` is
reproduce's (``train/<method>@n<n>/seed<k>``, ``eval/<method>@n<n>/seed<k>/heldout``) and a rerun skips
every finished (method, n, seed). When ``OUT`` is a ``reproduce`` run and ``n`` is its whole store, the study's
own finished training run of that learner and seed is the same training (same data, settings and split) and is
reused instead of trained again (:func:`study_runs`; evaluated anew like the other counts). Outputs:
``OUT/budget.json`` and ``OUT/budget.png``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from doughlab.errors import DoughlabError
from doughlab.evaluation.context import RunContext
from doughlab.evaluation.evaluate import load_evaluation, pending_configs, run_evaluations
from doughlab.evaluation.methods import LEARNED, REGISTRY, Method, variant
from doughlab.evaluation.progress import Progress, num
from doughlab.evaluation.settings import ReproduceSettings, reproduce_settings
from doughlab.evaluation.stats import aggregate, floored, score_matrix
from doughlab.io import json_roundtrip, read_json, write_json

TRAINING_FIELDS = ("train_steps", "batch_size", "val_fraction", "train_epochs", "plateau_patience", "val_rollouts",
                   "train_precision", "train_obs_noise", "train_lr", "setting", "encoder", "policy_set",
                   "expert_iterations", "expert_lr")
"""The reproduce settings a learner's training depends on."""

RESULT_FIELDS = ("preset", *TRAINING_FIELDS, "heldout_configs")
"""Settings a budget run's results depend on: a rerun into the same directory must keep them (a field that a
directory's ``settings.json`` lacks, written before the field was recorded, is not compared)."""

STUDY_TRAIN_FIELDS = ("preset", "demo_episodes", *TRAINING_FIELDS)
"""Settings a study's training run depends on: a budget row reuses it only when they are the budget's own (a
study recorded before ``train_precision``, ``train_obs_noise``, ``train_lr`` or ``policy_set`` existed ran with their
defaults)."""

_ADDED_LATER = ("train_precision", "train_obs_noise", "train_lr", "policy_set")


class BudgetError(DoughlabError, ValueError):
    """Bad ``--demos`` or ``--methods``, a store too small, or a directory holding another budget run."""


@dataclass
class BudgetContext(RunContext):
    """A :class:`RunContext` (``out`` = ``OUT/budget``) whose demonstrations are ``store`` and whose methods are
    ``<learner>@n<n>`` for every learner and demonstration count (every one trained for every seed)."""

    store: Path = Path("demos")
    counts: tuple[int, ...] = ()
    learners: tuple[str, ...] = ()
    reused: dict[tuple[str, int], Path] = field(default_factory=dict)
    """(``<learner>@n<n>``, seed) → the study's finished training run that stands for it (:func:`study_runs`)."""

    def train_dir(self, method: str, seed: int) -> Path:
        return self.reused.get((method, seed)) or super().train_dir(method, seed)

    @property
    def demos(self) -> Path:
        return self.store

    def methods(self) -> list[Method]:
        return [budget_method(m, n) for m in self.learners for n in self.counts]

    def method_seeds(self, method: str) -> list[int]:
        return list(self.seeds)


def budget_method(learner: str, n: int) -> Method:
    """The row ``<learner>@n<n>``: ``learner`` trained on the store's first ``n`` episodes."""
    return variant(REGISTRY[learner], f"n{n}", f"{n} demonstrations", episodes=n)


def parse_counts(demos: str | Sequence[int]) -> tuple[int, ...]:
    """``"25,50,125"`` (or integers) → a strictly increasing tuple of counts ≥ 2."""
    items = [d.strip() for d in demos.split(",") if d.strip()] if isinstance(demos, str) else list(demos)
    try:
        counts = tuple(int(d) for d in items)
    except ValueError:
        raise BudgetError(f"--demos {demos!r}: expected comma-separated integers, e.g. 25,50,125,150") from None
    if not counts or counts[0] < 2 or any(b <= a for a, b in zip(counts, counts[1:], strict=False)):
        raise BudgetError(f"--demos {demos!r}: the demonstration counts must be ≥ 2 and strictly increasing")
    return counts


def check_learners(methods: Sequence[str]) -> tuple[str, ...]:
    """The methods, each one trained from the demonstrations (:data:`LEARNED`)."""
    bad = [m for m in methods if m not in LEARNED]
    if not methods or bad:
        raise BudgetError(f"--methods: {bad or 'none given'} — the budget figure trains learners from "
                          f"demonstrations; choose from {list(LEARNED)}")
    return tuple(methods)


def _store_size(path: Path) -> int:
    from doughlab.data import DemoStore

    if not path.exists():
        return 0
    with DemoStore(path, mode="r") as st:
        return st.n_episodes


def _prepare_store(ctx: BudgetContext, given: bool) -> int:
    """Make sure the store holds ≥ max(counts) episodes (generating the default one with reproduce's demos
    stage when it lacks them); returns its size."""
    from doughlab.evaluation.stages import demos

    need, have = ctx.counts[-1], _store_size(ctx.store)
    if have >= need:
        return have
    if given:
        raise BudgetError(f"--demos asks for {need} demonstrations but the store {ctx.store} holds {have}")
    if need > ctx.settings.demo_episodes:
        raise BudgetError(f"--demos asks for {need} demonstrations but {ctx.store} holds {have} and the preset "
                          f"makes {ctx.settings.demo_episodes}; pass --set demo_episodes={need} (or --store)")
    demos.run(ctx)
    return _store_size(ctx.store)


def study_runs(study: Path, ctx: BudgetContext, size: int) -> dict[tuple[str, int], Path]:
    """The finished training runs of the ``reproduce`` run ``study`` that are the budget's runs at ``n = size``:
    the study trained on this very store (``study/demos``, ``size`` episodes, all of them) with the budget's
    :data:`STUDY_TRAIN_FIELDS`, so its ``train/<learner>/seed<k>`` is the training of ``<learner>@n<size>``
    seed ``k`` (the first ``size`` episodes are the whole store, and the validation split is the same)."""
    saved = (read_json(study / "settings.json") or {}).get("settings")
    if (not saved or size not in ctx.counts or ctx.store.resolve() != (study / "demos").resolve()
            or saved.get("demo_episodes") != size):
        return {}
    mine = json_roundtrip({k: getattr(ctx.settings, k) for k in STUDY_TRAIN_FIELDS})
    defaults = json_roundtrip({f.name: f.default for f in fields(ReproduceSettings) if f.name in _ADDED_LATER})
    if any(saved.get(k, defaults.get(k)) != v for k, v in mine.items()):
        return {}
    runs = {}
    for learner in ctx.learners:
        for sd in ctx.seeds:
            run = study / "train" / learner / f"seed{sd}"
            if learner in saved.get("methods", []) and (run / "DONE.json").is_file():
                runs[(budget_method(learner, size).name, sd)] = run
    return runs


def _check_run(ctx: BudgetContext) -> None:
    """Refuse a rerun into the same directory with other result settings or another store."""
    mine = json_roundtrip({"store": str(ctx.store.resolve()),
                           **{k: getattr(ctx.settings, k) for k in RESULT_FIELDS}})
    path = ctx.out / "settings.json"
    old = read_json(path)
    if old is None:
        write_json(path, mine)
        return
    diff = sorted(k for k in old if old[k] != mine.get(k))
    if diff:
        what = ", ".join(f"{k}: {old.get(k)!r} → {mine.get(k)!r}" for k in diff)
        raise BudgetError(f"{ctx.out} holds a budget run with other settings ({what}); use another --out")


def evaluate_heldout(ctx: BudgetContext) -> None:
    """Evaluate every trained (method, n, seed) on the held-out configurations (resumable per configuration)."""
    from doughlab.evaluation.stages.evaluate import eval_specs

    specs = [sp for sp in eval_specs(ctx) if sp.split == "heldout"]
    pending = sum(len(pending_configs(sp)) for sp in specs)
    ctx.progress.stage("evaluate", total=pending, unit="episode")
    if not pending:
        ctx.progress.log("    every evaluation is complete: skipped")

    def on_complete(spec, summary):
        ctx.progress.result(f"{spec.meta['method']} seed{spec.seed}",
                            f"held-out {num(summary.get('score_mean'), 3)} ± {num(summary.get('score_std'), 3)}")

    run_evaluations(specs, workers=ctx.settings.workers, kind=ctx.executor, address=ctx.address,
                    batch=ctx.settings.eval_batch,
                    on_record=lambda spec, rec, prog: ctx.progress.advance(postfix=spec.meta["method"]),
                    on_complete=on_complete)


def collect(ctx: BudgetContext) -> dict[str, Any]:
    """``budget.json``'s content: per learner, per n (str), the aggregate (:func:`aggregate`) of the held-out
    scores over seeds × configurations and the raw per-configuration scores (one per seed)."""
    configs = list(ctx.eval_configs()["heldout"])
    methods: dict[str, Any] = {}
    for learner in ctx.learners:
        by_n: dict[str, Any] = {}
        for n in ctx.counts:
            name = budget_method(learner, n).name
            per_seed = {}
            for sd in ctx.seeds:
                records, summary = load_evaluation(ctx.eval_dir(name, sd, "heldout"))
                if summary is None:
                    raise BudgetError(f"evaluation {ctx.eval_dir(name, sd, 'heldout')} is incomplete")
                per_seed[sd] = records
            m = score_matrix(per_seed, configs)
            agg = aggregate(m)
            by_n[str(n)] = {**agg, "per_config": {c: m[:, j].tolist() for j, c in enumerate(configs)},
                            "seed_means": [float(np.nanmean(r)) if np.isfinite(r).any() else None
                                           for r in floored(m)]}
        methods[learner] = {"label": REGISTRY[learner].label, "by_n": by_n}
    return {"preset": ctx.settings.preset, "demos": list(ctx.counts), "seeds": list(ctx.seeds),
            "store": str(ctx.store), "heldout_configs": configs,
            "reused": {f"{name} seed{sd}": str(run) for (name, sd), run in sorted(ctx.reused.items())},
            "score": "normalized EMD (floored at -1 for mean, std and ci95; per_config holds the raw scores, "
            "rows = seeds)", "settings": asdict(ctx.settings), "methods": methods}


def budget(out: str | Path, preset: str = "quick", demos: str | Sequence[int] = (25, 50, 125, 150),
           methods: Sequence[str] = LEARNED, seeds: int = 1, store: str | Path | None = None,
           overrides: dict[str, Any] | None = None, executor: str = "local", address: str | None = None,
           progress: bool = True) -> dict[str, Any]:
    """Run (or resume) the budget study into ``out``; returns ``budget.json``'s content.

    demos: demonstration counts (strictly increasing); methods: learners of :data:`LEARNED`; seeds: training
    seeds 0..seeds−1 per (method, n); store: the demonstrations (default ``out/demos``, the store ``reproduce``
    makes there, generated by its demos stage when missing); overrides: :class:`ReproduceSettings` fields.
    """
    from doughlab.evaluation.figures import budget_curves
    from doughlab.evaluation.stages import train

    counts, learners = parse_counts(demos), check_learners(methods)
    if seeds < 1:
        raise BudgetError(f"--seeds must be ≥ 1, got {seeds}")
    settings = reproduce_settings(preset, {**(overrides or {}), "videos": 0, "methods": ",".join(learners)})
    out = Path(out)
    root = out / "budget"
    root.mkdir(parents=True, exist_ok=True)
    store = Path(store) if store else None
    demo_store = store or out / "demos"
    n_stages = 2 + (_store_size(demo_store) < counts[-1])  # (demos), train, evaluate
    ctx = BudgetContext(out=root, settings=settings, seeds=list(range(seeds)), executor=executor, address=address,
                        progress=Progress(root, n_stages=n_stages, enabled=progress), timings={"runs": []},
                        store=demo_store, counts=counts, learners=learners)
    ctx.progress.log(f"doughlab budget: preset {preset}, demos {list(counts)}, {list(learners)}, {seeds} seed(s)")
    try:
        size = _prepare_store(ctx, given=store is not None)
        ctx.progress.log(f"    store {ctx.store}: {size} demonstrations")
        _check_run(ctx)
        # a budget run of its own (finished or partial) keeps precedence over the study's
        ctx.reused = {key: run for key, run in study_runs(out, ctx, size).items()
                      if not RunContext.train_dir(ctx, *key).exists()}
        for (name, sd), run in ctx.reused.items():
            ctx.progress.log(f"    {name} seed{sd}: the study's run {run.relative_to(out)} (same data and settings)")
        train.run(ctx)
        evaluate_heldout(ctx)
    finally:
        ctx.progress.close_bar()
    result = collect(ctx)
    write_json(out / "budget.json", result)
    curves = {r["label"]: [(int(n), p["mean"], *p["ci95"]) for n, p in r["by_n"].items()]
              for r in result["methods"].values()}
    budget_curves(curves, out / "budget.png", title=f"held-out score vs demonstrations (preset {preset}, "
                  f"{seeds} seed(s) × {len(result['heldout_configs'])} configurations)")
    for learner, r in result["methods"].items():
        ctx.progress.result(f"budget {learner}", ", ".join(f"n={n}: {num(p['mean'], 3)}" for n, p in r["by_n"].items()))
    return result
