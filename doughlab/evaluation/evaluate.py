"""Roll an agent in the env on each configuration of a split; per-configuration records, resumable.

An evaluation directory ``DIR`` holds

- ``eval.json``: what is evaluated (agent fingerprint, preset, split, seed, configuration names);
- ``per_config.json``: a list of records, one per finished configuration, in configuration order:
  ``config``, ``split``, ``index``, ``volume``, ``radius``, ``target_distance``, ``roller_index``,
  ``score`` (normalised EMD, :mod:`doughlab.evaluation.scoring`), ``emd``, ``emd_initial``,
  ``inference_ms_per_step`` (agent time per env step, planning included: the expert's optimisation is
  spread over the T steps), ``act_ms_per_step`` (``act`` calls only), ``plan_seconds``, ``steps``,
  ``episode_seconds``, ``clipped_fraction`` (actions outside [−1, 1] clipped), ``sim_error`` (a simulation
  failure, or a non-finite action: the episode then counts as failed, score NaN),
  ``final`` (relative path of the final particles) and ``video``;
- ``final/<config>.npz`` (``x``: final particles (N,3) float32), ``videos/<config>.mp4`` (or .gif);
- ``summary.json``: written last, when every configuration is done (``complete: true``).

Rerunning with the same ``DIR`` skips the configurations already recorded; every file is written to a
temporary name then moved into place. Configurations run in parallel as tasks of
:func:`doughlab.parallel.make_executor` (local processes or Ray); many evaluations can share one pool
(:func:`run_evaluations`). A trained policy's configurations without a video run ``batch`` at a time in one
batched simulator (:func:`doughlab.evaluation.episodes.run_episode_batch`); the worker side is
:mod:`doughlab.evaluation.episodes`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from doughlab.errors import ArgumentRangeError, DoughlabError
from doughlab.evaluation.agents import AgentSpec, agent_spec
from doughlab.evaluation.episodes import EpisodeJob, run_job
from doughlab.evaluation.subsets import resolve_configs
from doughlab.io import clean_partials, read_json, save_npz, write_json
from doughlab.tasks import get_preset

EVAL_FORMAT = 1


class EvaluationError(DoughlabError, RuntimeError):
    """An evaluation directory holds results of another evaluation, or an episode failed."""


@dataclass
class EvalSpec:
    """One evaluation: an agent on some configurations of a split, results in ``out``.

    configs: canonical names (default: the whole split); videos: how many configurations (the first
    ones) get a video; seed: env observation RNG and policy inference seed.
    """

    out: Path
    agent: AgentSpec
    preset: str
    split: str
    configs: list[str] = field(default_factory=list)
    seed: int = 0
    videos: int = 0
    video_size: int = 256
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.out = Path(self.out)
        if self.split not in ("train", "heldout"):
            raise ValueError(f"split must be 'train' or 'heldout', got {self.split!r}")
        get_preset(self.preset)
        if self.agent.kind == "checkpoint":  # a corrupt checkpoint fails here, not inside a worker
            from doughlab.policies.base import read_checkpoint_meta

            read_checkpoint_meta(self.agent.path)
        if not self.configs:
            self.configs = [c.name for c in resolve_configs(self.split)]

    def identity(self) -> dict[str, Any]:
        return {"format": EVAL_FORMAT, "agent": self.agent.fingerprint(), "preset": get_preset(self.preset).name,
                "split": self.split, "seed": self.seed, "configs": list(self.configs)}


# ----------------------------------------------------------------------------------------------------
# parent side
# ----------------------------------------------------------------------------------------------------
def _check_identity(spec: EvalSpec) -> dict[str, Any] | None:
    """The ``eval.json`` of ``spec.out`` (None if absent); raises if it holds another evaluation."""
    ident = spec.identity()
    old = read_json(spec.out / "eval.json")
    if old is not None:
        prev = {k: v for k, v in old.items() if k in ident}
        if prev != ident:
            diff = sorted(k for k in ident if prev.get(k) != ident[k])
            raise EvaluationError(f"{spec.out} holds results of another evaluation (differs in {diff}); "
                                  "use another --out or delete it")
    return old


def _finished_records(spec: EvalSpec) -> dict[str, dict]:
    """Records of ``spec.out`` that belong to ``spec`` and whose final particles are on disk, by config."""
    records = read_json(spec.out / "per_config.json", default=[])
    return {r["config"]: r for r in records
            if r.get("config") in spec.configs and (spec.out / r.get("final", "")).is_file()}


def pending_configs(spec: EvalSpec) -> list[str]:
    """The configurations of ``spec`` not yet evaluated, in order. Reads only: creates, deletes and writes
    nothing (raises :class:`EvaluationError` if ``spec.out`` holds another evaluation)."""
    _check_identity(spec)
    done = _finished_records(spec)
    return [c for c in spec.configs if c not in done]


class _EvalState:
    """Records of one evaluation as they arrive; rewrites ``per_config.json`` atomically."""

    def __init__(self, spec: EvalSpec):
        self.spec = spec
        out = spec.out
        old = _check_identity(spec)
        out.mkdir(parents=True, exist_ok=True)
        clean_partials(out)
        if old is None:
            write_json(out / "eval.json", {**spec.identity(), "label": spec.agent.label, "meta": spec.meta})
        self.records: dict[str, dict] = _finished_records(spec)
        if self.pending and (out / "summary.json").is_file():  # a summary without all its records is stale
            (out / "summary.json").unlink()
        self.t0 = time.perf_counter()

    @property
    def pending(self) -> list[str]:
        return [c for c in self.spec.configs if c not in self.records]

    @property
    def complete(self) -> bool:
        return not self.pending and (self.spec.out / "summary.json").is_file()

    def jobs(self) -> list[EpisodeJob]:
        video_names = set(self.spec.configs[: self.spec.videos])
        out = []
        for name in self.pending:
            video = str(self.spec.out / "videos" / f"{name}.mp4") if name in video_names else None
            out.append(EpisodeJob(agent=self.spec.agent, preset=self.spec.preset, config=name, seed=self.spec.seed,
                                  video=video, video_size=self.spec.video_size))
        return out

    def add(self, record: dict[str, Any]) -> None:
        out = self.spec.out
        final = record.pop("_final")
        rel = f"final/{record['config']}.npz"
        save_npz(out / rel, x=final)
        record["final"] = rel
        if "video_file" in record:
            record["video"] = str(Path(record.pop("video_file")).relative_to(out))
        self.records[record["config"]] = record
        self._write_records()

    def _write_records(self) -> None:
        ordered = [self.records[c] for c in self.spec.configs if c in self.records]
        write_json(self.spec.out / "per_config.json", ordered)

    def finish(self) -> dict[str, Any]:
        old = read_json(self.spec.out / "summary.json")
        if old is not None:  # complete already: nothing to rewrite
            return old
        self._write_records()
        summary = summarize_records(list(self.records.values()))
        summary.update(complete=True, label=self.spec.agent.label, preset=self.spec.preset, split=self.spec.split,
                       seed=self.spec.seed, agent=self.spec.agent.fingerprint(), meta=self.spec.meta)
        write_json(self.spec.out / "summary.json", summary)
        return read_json(self.spec.out / "summary.json")


def summarize_records(records: Sequence[dict]) -> dict[str, Any]:
    """mean/std of the scores floored at −1 (:mod:`doughlab.evaluation.stats`; failed episodes excluded and
    counted), the raw mean, min/max (raw), mean inference ms/step."""
    from doughlab.evaluation.stats import SCORE_FLOOR, floored

    scores = record_scores(records)
    raw = scores[np.isfinite(scores)]
    ok = floored(raw)
    ms = np.array([r.get("inference_ms_per_step", math.nan) for r in records], dtype=float)
    return {"n": int(len(records)), "n_failed": int(len(scores) - len(ok)),
            "score_mean": float(ok.mean()) if len(ok) else math.nan,
            "score_std": float(ok.std()) if len(ok) else math.nan,
            "score_mean_raw": float(raw.mean()) if len(raw) else math.nan,
            "n_floored": int((raw < SCORE_FLOOR).sum()),
            "score_min": float(raw.min()) if len(raw) else math.nan,
            "score_max": float(raw.max()) if len(raw) else math.nan,
            "inference_ms_per_step": float(np.nanmean(ms)) if len(ms) and np.isfinite(ms).any() else math.nan,
            "sim_errors": int(sum(1 for r in records if r.get("sim_error")))}


def record_scores(records: Sequence[dict]) -> np.ndarray:
    """Raw scores of evaluation records (NaN for a failed episode, whose score is None)."""
    return np.array([r["score"] if r.get("score") is not None else math.nan for r in records], dtype=float)


def load_evaluation(out: str | Path) -> tuple[list[dict], dict | None]:
    """``(records, summary)`` of an evaluation directory (summary None while incomplete)."""
    out = Path(out)
    return read_json(out / "per_config.json", default=[]), read_json(out / "summary.json")


def _tasks(state: _EvalState, batch: int) -> list[EpisodeJob | tuple[EpisodeJob, ...]]:
    """The worker tasks of one evaluation: a trained policy's configurations without a video in batches of at
    most ``batch`` (of near-equal sizes), everything else one configuration per task."""
    jobs = state.jobs()
    if batch <= 1 or state.spec.agent.kind != "checkpoint":
        return list(jobs)
    solo = [j for j in jobs if j.video]
    rest = [j for j in jobs if not j.video]
    n = math.ceil(len(rest) / batch) if rest else 0
    return [*solo, *(tuple(rest[i::n]) for i in range(n))]


def _job_cost(job: EpisodeJob | tuple[EpisodeJob, ...]) -> tuple[int, int, int]:
    """Rough ordering key: long jobs first (expert optimisation, then batches, then videos)."""
    first = job[0] if isinstance(job, tuple) else job
    size = len(job) if isinstance(job, tuple) else 1
    return (0 if first.agent.kind == "expert" else 1, -size, 0 if first.video else 1)


def run_evaluations(specs: Sequence[EvalSpec], executor: Any = None, workers: int | None = None,
                    kind: str = "local", address: str | None = None,
                    on_record: Callable[[EvalSpec, dict, dict], None] | None = None,
                    on_complete: Callable[[EvalSpec, dict], None] | None = None, batch: int = 1
                    ) -> list[dict[str, Any]]:
    """Run (or resume) several evaluations on one executor; returns their summaries (in ``specs`` order).

    ``batch`` > 1: a trained policy's configurations (those without a video) run up to that many at a time in
    one batched simulator (:mod:`doughlab.evaluation.episodes`); 1: one configuration per task.

    ``executor``: an executor of :mod:`doughlab.parallel` (else one is made from ``kind``/``workers``/
    ``address`` and closed afterwards). ``on_record(spec, record, progress)`` is called after each
    finished configuration with ``progress = {"done", "total"}`` over all evaluations;
    ``on_complete(spec, summary)`` when an evaluation's last configuration is in.
    """
    from doughlab.parallel import make_executor

    if batch < 1:
        raise ValueError(f"the evaluation batch must be ≥ 1 episode, got {batch}")
    states = [_EvalState(s) for s in specs]
    jobs: list[tuple[int, EpisodeJob | tuple[EpisodeJob, ...]]] = []
    for i, st in enumerate(states):
        jobs.extend((i, j) for j in _tasks(st, batch))
    jobs.sort(key=lambda ij: _job_cost(ij[1]))
    total = sum(len(s.spec.configs) for s in states)
    done = total - sum(len(j) if isinstance(j, tuple) else 1 for _, j in jobs)
    summaries: list[dict | None] = [None] * len(states)
    for i, st in enumerate(states):
        if not st.pending:
            summaries[i] = st.finish()
            if on_complete:
                on_complete(st.spec, summaries[i])
    if jobs:
        own = executor is None
        n = 2 if workers is None else workers  # 0 or less is refused by make_executor, not read as the default
        ex = make_executor(kind, workers=min(n, len(jobs)), address=address) if own else executor
        try:
            for k, records in ex.imap_unordered(run_job, [j for _, j in jobs]):
                i = jobs[k][0]
                st = states[i]
                for record in records:
                    st.add(record)
                    done += 1
                    if on_record:
                        on_record(st.spec, record, {"done": done, "total": total})
                if not st.pending:
                    summaries[i] = st.finish()
                    if on_complete:
                        on_complete(st.spec, summaries[i])
        finally:
            if own:
                ex.close()
    return [s for s in summaries if s is not None]


def evaluate(policy: str | Path | AgentSpec, out: str | Path, preset: str = "quick", split: str = "heldout",
             episodes: int | None = None, configs: Sequence[str] | None = None, seed: int = 0, videos: int = 3,
             workers: int | None = 2, executor: str = "local", address: str | None = None,
             expert_settings: Any = None, plan_cache: str | Path | None = None,
             on_record: Callable[[EvalSpec, dict, dict], None] | None = None, batch: int = 1,
             rollouts: int = 1, overrides: dict[str, Any] | None = None,
             execution: dict[str, Any] | None = None) -> dict[str, Any]:
    """Evaluate one policy (checkpoint dir or ``expert``/``scripted``/``noop``/``oracle``) on a split.

    episodes: evaluate a spread of this many configurations (:mod:`doughlab.evaluation.subsets`; default
    all); configs: explicit canonical names instead. Returns the summary (``score_mean``, ``score_std``,
    ``n``, ``inference_ms_per_step``, ...) also written to ``out/summary.json``. ``batch``: as for
    :func:`run_evaluations`. ``rollouts`` R > 1: R evaluations with seeds ``seed``, ``seed + 1``, … in
    ``out/rollout-<r>/`` (one pool, each resumable; videos of the first only), combined by
    :func:`combine_rollouts` into ``out/rollouts.json``, which is returned. ``overrides``: a checkpoint's config
    fields replaced for this evaluation (``{"samples": 16}``; :mod:`doughlab.policies.overrides`), part of the
    evaluation's identity (resuming with other overrides is refused); ``execution``: how a checkpoint's chunks are
    executed (``{"execute": 1}``, ``{"ensemble": 0.01}``; :class:`doughlab.policies.runner.Execution`), likewise.
    """
    if int(rollouts) != rollouts or rollouts < 1:
        raise ValueError(f"rollouts must be a positive integer, got {rollouts!r}")
    if workers is not None and workers < 1:  # refused before anything is written
        raise ArgumentRangeError(f"workers must be ≥ 1, got {workers}")
    if videos < 0:
        raise ArgumentRangeError(f"videos must be ≥ 0, got {videos}")
    out = Path(out)
    marker = "eval.json" if rollouts > 1 else "rollouts.json"
    if (out / marker).is_file():
        held = "a single evaluation" if rollouts > 1 else "an evaluation of several rollouts"
        raise EvaluationError(f"{out} holds {held}; use another --out or the same --rollouts")
    spec_agent = (policy if isinstance(policy, AgentSpec)
                  else agent_spec(policy, expert_settings, plan_cache, overrides=overrides, execution=execution))
    names = [c.name for c in resolve_configs(split, episodes, configs)]
    specs = [EvalSpec(out=out if rollouts == 1 else out / f"rollout-{r}", agent=spec_agent, preset=preset,
                      split=split, configs=names, seed=seed + r, videos=videos if r == 0 else 0)
             for r in range(rollouts)]
    summaries = run_evaluations(specs, workers=workers, kind=executor, address=address, on_record=on_record,
                                batch=batch)
    return summaries[0] if rollouts == 1 else combine_rollouts(out, specs)


def combine_rollouts(out: str | Path, specs: Sequence[EvalSpec]) -> dict[str, Any]:
    """Per-configuration mean and std over complete evaluations of the same configurations (one per seed),
    written to ``out/rollouts.json``.

    Scores are floored at −1 (:mod:`doughlab.evaluation.stats`) before averaging; a failed episode is left out
    of its configuration's mean. ``score_mean``/``score_std``: over configurations of their means;
    ``rollout_means``: each evaluation's mean; ``per_config_std_mean``: the inference/observation noise of one
    rollout, averaged over configurations.
    """
    from doughlab.evaluation.stats import floored

    names = list(specs[0].configs)
    records = [{r["config"]: r for r in load_evaluation(s.out)[0]} for s in specs]
    scores = floored(np.stack([record_scores([rec[c] for c in names]) for rec in records]))  # (R, C), NaN kept
    means = np.nanmean(scores, axis=0)
    summary = {"label": specs[0].agent.label, "preset": specs[0].preset, "split": specs[0].split,
               "rollouts": len(specs), "seeds": [s.seed for s in specs], "n": len(names),
               "n_failed": int(np.isnan(scores).sum()),
               "score_mean": float(np.nanmean(means)), "score_std": float(np.nanstd(means)),
               "score_min": float(np.nanmin(means)), "score_max": float(np.nanmax(means)),
               "rollout_means": [float(np.nanmean(row)) for row in scores],
               "per_config_std_mean": float(np.nanmean(np.nanstd(scores, axis=0))),
               "inference_ms_per_step": float(np.nanmean([r.get("inference_ms_per_step", math.nan)
                                                          for rec in records for r in rec.values()])),
               "per_config": {c: {"mean": float(means[j]), "std": float(np.nanstd(scores[:, j])),
                                  "scores": scores[:, j].tolist()} for j, c in enumerate(names)},
               "evaluations": [str(Path(s.out).relative_to(out)) for s in specs]}
    write_json(Path(out) / "rollouts.json", summary)
    return summary
