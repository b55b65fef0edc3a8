"""``reproduce``: the whole study in one resumable command — demonstrations, training every method,
evaluation, table, figures, videos, report.

Stages (each skips what is already complete; every artifact is written to a temporary file and moved into
place, so an interrupted run never leaves a partial artifact where a finished one was):

1. ``demos``: expert demonstrations on the training configurations (:func:`doughlab.data.demos.generate_demos`,
   resumable per episode) into ``OUT/demos``.
2. ``train``: explicit BC, Gaussian BC, IBC-DFO, IBC-Langevin per seed (``OUT/train/<method>/seed<k>``; the
   trainer resumes from its last checkpoint; ``DONE.json`` marks a finished run), in parallel on the executor;
   then SAC per seed (:func:`doughlab.rl.train_sac`, resumable itself).
3. ``evaluate``: every method per seed, and the expert and the scripted warm start once (they do not depend on
   a training seed), on the held-out configurations and on a spread of training configurations
   (``OUT/eval/<method>/seed<k>/<split>``, resumable per configuration; :mod:`doughlab.evaluation.evaluate`).
4. ``report``: ``results.{md,json,csv}``, ``heatmap*.png``, ``contact_sheet.png``, ``rollouts/``,
   ``report.html`` (:mod:`doughlab.evaluation.report`).

The sizes of each preset are one :class:`ReproduceSettings` (:data:`REPRODUCE_PRESETS`); any field can be
overridden (``reproduce(..., overrides={"demo_episodes": 4})``, CLI ``--set demo_episodes=4``). A rerun into
the same ``OUT`` with other settings is refused (naming the fields), except the execution-only ones
(workers, executor), the number of seeds (more seeds add runs; finished seeds are reused) and added methods
(new methods are trained and evaluated; the others are reused).
"""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

from doughlab.errors import UnknownNameError
from doughlab.evaluation.context import ReproduceError, RunContext
from doughlab.evaluation.methods import BASELINES, LABELS, LEARNED, METHODS, PAPER_RESULTS, REGISTRY, SEEDLESS
from doughlab.evaluation.progress import Progress, fmt_s
from doughlab.evaluation.settings import (
    EXECUTION_FIELDS,
    REPRODUCE_PRESETS,
    ReproduceSettings,
    SettingsError,
    reproduce_settings,
    with_defaults,
)
from doughlab.evaluation.stages import STAGES
from doughlab.io import json_roundtrip, read_json, write_json
from doughlab.policies.precision import slow_bfloat16_message

__all__ = ["BASELINES", "LABELS", "LEARNED", "METHODS", "PAPER_RESULTS", "REGISTRY", "REPRODUCE_PRESETS", "SEEDLESS",
           "STAGES", "ReproduceError", "ReproduceSettings", "SettingsError", "reproduce", "reproduce_settings"]


def _check_settings(out: Path, settings: ReproduceSettings) -> None:
    """Refuse a rerun into ``out`` with other settings (naming them); the first run records its settings.

    ``methods`` may grow: a rerun that keeps every recorded method (in any order) and adds others trains and
    evaluates the new ones, reuses the rest, and records the longer list.
    """
    path = out / "settings.json"
    mine = {k: v for k, v in asdict(settings).items() if k not in EXECUTION_FIELDS}
    old = read_json(path)
    if old is None:
        write_json(path, {"settings": asdict(settings)})
        return
    prev = {k: v for k, v in with_defaults(old.get("settings", {})).items() if k not in EXECUTION_FIELDS}
    mine_j = json_roundtrip(mine)
    grows = set(prev.get("methods") or ()) <= set(mine_j.get("methods") or ())
    diff = sorted(k for k in set(prev) | set(mine_j)
                  if prev.get(k) != mine_j.get(k) and not (k == "methods" and grows))
    if diff:
        what = ", ".join(f"{k}: {prev.get(k)!r} → {mine_j.get(k)!r}" for k in diff)
        raise ReproduceError(f"{out} holds a run with other settings ({what}); use another --out or the same "
                             "settings (methods may only be added)")
    if grows and prev.get("methods") != mine_j["methods"]:
        write_json(path, {"settings": {**old["settings"], "methods": mine_j["methods"]}})


class StageClock:
    """Counts a stage's wall time into the current invocation's ``timings.json`` while the stage runs.

    A daemon thread adds the elapsed seconds every ``every`` seconds, and the exit (normal or by an exception)
    adds the rest, so an invocation killed mid-stage (a session's end) still records the time it ran, to within
    ``every``. While the stage runs its invocation carries ``"running": <stage>``; a killed one keeps it.
    """

    def __init__(self, ctx: RunContext, name: str, every: float = 30.0):
        self.ctx, self.name, self.every = ctx, name, every
        self.run = ctx.timings["runs"][-1]
        self.base = self.run["stages"].get(name, 0.0)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, daemon=True, name=f"stage-clock-{name}")

    def _write(self) -> None:
        # never concurrent: the thread starts after the first write and is joined before the last
        self.run["stages"][self.name] = self.base + (time.perf_counter() - self.t0)
        self.run["total_s"] = sum(self.run["stages"].values())
        write_json(self.ctx.out / "timings.json", self.ctx.timings)

    def _beat(self) -> None:
        while not self._stop.wait(self.every):
            self._write()

    def __enter__(self) -> StageClock:
        self.t0 = time.perf_counter()
        self.run["running"] = self.name
        self._write()
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        del self.run["running"]
        self._write()


def reproduce(out: str | Path, preset: str = "quick", seeds: int = 1, overrides: dict[str, Any] | None = None,
              executor: str = "local", address: str | None = None, progress: bool = True, first_seed: int = 0,
              stages: Sequence[str] = tuple(STAGES),
              on_stage: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run (or resume) the whole study into ``out``; returns the results (as in ``results.json`` plus
    confidence intervals and per-seed numbers under ``"methods"``).

    seeds: training seeds first_seed … first_seed+seeds−1 of every learned method (a later ``first_seed`` runs
    more seeds of the same study elsewhere; ``doughlab merge`` joins the parts);
    overrides: :class:`ReproduceSettings` fields;
    executor/address: ``local`` processes or ``ray`` (see :func:`doughlab.parallel.make_executor`);
    stages: run only some stages of :data:`STAGES` (later ones need the earlier ones' artifacts).
    """
    if seeds < 1 or first_seed < 0:
        raise SettingsError(f"need seeds ≥ 1 and first_seed ≥ 0, got seeds={seeds}, first_seed={first_seed}")
    unknown = [name for name in stages if name not in STAGES]
    if unknown:
        raise UnknownNameError(f"unknown stage {unknown[0]!r}; stages are {', '.join(STAGES)}")
    settings = reproduce_settings(preset, overrides)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    _check_settings(out, settings)
    timings = read_json(out / "timings.json", default={"runs": []})
    timings["runs"].append({"started": time.strftime("%Y-%m-%d %H:%M:%S"), "stages": {}, "total_s": 0.0,
                            "seeds": seeds, "first_seed": first_seed, "workers": settings.workers,
                            "executor": executor})
    prog = Progress(out, n_stages=len(stages), enabled=progress)
    ctx = RunContext(out=out, settings=settings, seeds=list(range(first_seed, first_seed + seeds)), executor=executor,
                     address=address, progress=prog, timings=timings)
    which = f"seed {first_seed}" if seeds == 1 else f"seeds {first_seed}–{first_seed + seeds - 1}"
    prog.log(f"doughlab reproduce: preset {preset}, {which}, {settings.workers} worker(s) → {out}")
    for field in ("train_precision", "eval_precision"):
        precision = getattr(settings, field)
        if (slow := slow_bfloat16_message(precision)) is not None:
            print(f"warning: {field}=bfloat16: {slow}", file=sys.stderr, flush=True)  # shown without progress too
    outputs: dict[str, Any] = {}
    try:
        for name in stages:
            if on_stage:
                on_stage(name)
            with StageClock(ctx, name):
                outputs[name] = STAGES[name](ctx)
    finally:
        prog.close_bar()
    prog.log(f"done in {fmt_s(time.perf_counter() - prog.t0)}: {out / 'report.html'}")
    return outputs.get("report") or {}
