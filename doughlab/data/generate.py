"""Resumable, parallel generation of demonstration episodes into a :class:`~doughlab.data.store.DemoStore`.

The caller describes the work as :class:`Job` s (a stable key plus picklable arguments) and an
``episode_fn(job) -> EpisodeResult`` (a picklable top-level function, run in worker processes or Ray
tasks). :func:`generate_episodes` skips jobs whose key is already stored, runs the rest on an
:class:`~doughlab.parallel.Executor`, and writes each result in this (the parent) process as it arrives —
the store has one writer. With ``ordered=True`` (the default) results are committed in job order, holding
back ones that finish early, so a dataset is identical — episode order included — whatever the executor,
the number of workers, or how many times the run was interrupted and resumed.

With ``batch=B`` and a ``batch_fn(jobs) -> list[EpisodeResult]``, each executor task is B consecutive
jobs (e.g. B demonstrations optimised in one batched simulation); the episodes are still committed,
skipped on resume and reported one at a time.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import socket
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from tqdm import tqdm

from doughlab.data.errors import DatasetError
from doughlab.data.schema import DemoStore
from doughlab.data.store import _KEY_RE, _jsonable
from doughlab.parallel import Executor, make_executor


@dataclass(frozen=True)
class Job:
    """One episode to generate.

    ``key``: stable identifier stored with the episode (e.g. ``"ep_00042"``); resume skips stored keys.
    ``args``: picklable arguments for ``episode_fn`` (e.g. configuration, seed, preset).
    ``fingerprint``: optional hash of the settings that determine the episode (see :func:`job_fingerprint`);
    a rerun whose job has another fingerprint than the stored episode is refused instead of mixing data.
    """

    key: str
    args: Any = None
    fingerprint: str | None = None


@dataclass
class EpisodeResult:
    """What ``episode_fn`` returns: per-step ``arrays`` (time first) and JSON ``meta`` for the store."""

    arrays: dict[str, np.ndarray]
    meta: dict[str, Any]


class GenerationError(RuntimeError):
    """An episode function failed (``on_error="raise"``) or a rerun does not match the stored episodes."""


def job_fingerprint(settings: Any) -> str:
    """A short stable hash (16 hex digits) of JSON-serialisable ``settings`` (dataclasses, numpy allowed)."""
    text = json.dumps(_jsonable(settings, "settings"), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _run_job(payload: tuple[Callable[[Job], Any], Job]) -> tuple[bool, Any, dict[str, Any]]:
    """Worker side: run one job; failures come back as (False, (message, traceback), provenance)."""
    import traceback

    episode_fn, job = payload
    t0 = time.perf_counter()
    try:
        res = episode_fn(job)
        if isinstance(res, tuple) and len(res) == 2:
            res = EpisodeResult(arrays=res[0], meta=res[1])
        if not isinstance(res, EpisodeResult):
            raise TypeError("episode_fn must return EpisodeResult (or (arrays, meta)), "
                            f"got {type(res).__name__}")
        ok, out = True, res
    except Exception as e:  # noqa: BLE001 - reported per episode
        ok, out = False, (f"{type(e).__name__}: {e}", traceback.format_exc())
    prov = {"wall_s": round(time.perf_counter() - t0, 4), "host": socket.gethostname(), "pid": os.getpid()}
    return ok, out, prov


def _run_batch(payload: tuple[Callable[[list[Job]], list[Any]], list[Job]]) -> list[tuple[bool, Any, dict]]:
    """Worker side: run B jobs in one call; a failure fails each of them with the same message."""
    import traceback

    batch_fn, jobs = payload
    t0 = time.perf_counter()
    try:
        results = list(batch_fn(jobs))
        if len(results) != len(jobs):
            raise ValueError(f"batch_fn returned {len(results)} results for {len(jobs)} jobs")
        outs = []
        for res in results:
            if isinstance(res, tuple) and len(res) == 2:
                res = EpisodeResult(arrays=res[0], meta=res[1])
            if not isinstance(res, EpisodeResult):
                raise TypeError("batch_fn must return EpisodeResults (or (arrays, meta) pairs), "
                                f"got {type(res).__name__}")
            outs.append((True, res))
    except Exception as e:  # noqa: BLE001 - reported per episode
        outs = [(False, (f"{type(e).__name__}: {e}", traceback.format_exc()))] * len(jobs)
    prov = {"wall_s": round((time.perf_counter() - t0) / len(jobs), 4), "batch": len(jobs),
            "host": socket.gethostname(), "pid": os.getpid()}
    return [(ok, out, prov) for ok, out in outs]


def _outcomes(ex: Executor, todo: list[Job], episode_fn: Callable, batch_fn: Callable | None, batch: int):
    """(position in todo, outcome) per job as tasks finish: one job per task, or ``batch`` jobs per task."""
    if batch_fn is None or batch == 1:
        yield from ex.imap_unordered(_run_job, [(episode_fn, job) for job in todo])
        return
    starts = list(range(0, len(todo), batch))
    for i, outcomes in ex.imap_unordered(_run_batch, [(batch_fn, todo[s:s + batch]) for s in starts]):
        for k, outcome in enumerate(outcomes):
            yield starts[i] + k, outcome


def generate_episodes(
    store_path: str | os.PathLike,
    jobs: Iterable[Job],
    episode_fn: Callable[[Job], EpisodeResult],
    executor: Executor | None = None,
    *,
    progress: bool = True,
    ordered: bool = True,
    on_error: Literal["raise", "skip"] = "raise",
    overwrite: bool = False,
    attrs: dict[str, Any] | None = None,
    batch: int = 1,
    batch_fn: Callable[[list[Job]], list[EpisodeResult]] | None = None,
    on_result: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Generate the episodes of ``jobs`` not yet in the store at ``store_path``; return a summary.

    ``executor``: where ``episode_fn`` runs (default: inline, in this process); it is not closed here.
    ``progress``: a tqdm bar on stderr (episodes done/total, ETA, running mean of ``meta["expert_score"]``).
    ``ordered``: commit in job order (identical datasets across executors and resumes) rather than as
    results arrive (an interrupted run then loses only episodes still being computed).
    ``on_error``: ``"raise"`` stops at the first failing episode (finished ones stay stored) with
    :class:`GenerationError`; ``"skip"`` goes on and lists failures in the summary (a rerun retries them).
    ``overwrite``: start a fresh store instead of resuming. ``attrs``: store-level attributes to record.
    ``batch``, ``batch_fn``: run B jobs per executor task through ``batch_fn(jobs)`` (B results, in order);
    ``episode_fn`` is then unused except with ``batch=1`` or no ``batch_fn``.
    ``on_result(finished, todo)``: called once before the first job (finished = 0) and after each job's outcome
    (stored or failed), ``todo`` being the jobs this call runs (the store's episodes are skipped), e.g. to
    mirror the progress elsewhere.

    Summary keys: ``store, jobs, skipped, written, failed`` (key -> message), ``episodes, steps,
    expert_score_mean`` (whole store), ``wall_s``.
    """
    jobs = list(jobs)
    seen: set[str] = set()
    for job in jobs:
        if not isinstance(job, Job):
            raise TypeError(f"jobs must be Job instances, got {type(job).__name__}")
        if not isinstance(job.key, str) or not _KEY_RE.match(job.key):
            raise ValueError(f"bad job key {job.key!r} (letters, digits, '_', '.', '-')")
        if job.key in seen:
            raise ValueError(f"duplicate job key {job.key!r}")
        seen.add(job.key)
    if on_error not in ("raise", "skip"):
        raise ValueError(f"on_error must be 'raise' or 'skip', got {on_error!r}")
    if int(batch) != batch or batch < 1:
        raise ValueError(f"batch must be a positive integer, got {batch}")
    if batch > 1 and batch_fn is None:
        raise ValueError("batch > 1 needs a batch_fn(jobs) that runs the jobs of one task together")

    t_start = time.perf_counter()
    with DemoStore(store_path, "w" if overwrite else "a") as store:
        if attrs:
            store.update_attrs(**attrs)
        for job in jobs:
            if store.has_episode(job.key) and job.fingerprint is not None:
                have = store.fingerprint(job.key)
                if have != job.fingerprint:
                    raise GenerationError(
                        f"{store.path}: episode {job.key!r} was generated with other settings (fingerprint "
                        f"{have}, this job {job.fingerprint}); use a new directory or overwrite=True")
        todo = [job for job in jobs if not store.has_episode(job.key)]
        skipped = len(jobs) - len(todo)
        scores = [s for s in store.expert_scores().tolist() if math.isfinite(s)]
        written: list[str] = []
        failed: dict[str, str] = {}
        held: dict[int, tuple[bool, Any, dict]] = {}  # finished early, waiting for their turn (ordered)
        next_pos = 0

        bar = tqdm(total=len(jobs), initial=skipped, disable=not progress, unit="ep", dynamic_ncols=True,
                   desc=f"demos {Path(store_path).name}")

        def commit(pos: int, outcome: tuple[bool, Any, dict]) -> None:
            ok, out, prov = outcome
            job = todo[pos]
            if not ok:
                return
            store.append_episode(job.key, out.arrays, out.meta, fingerprint=job.fingerprint, provenance=prov)
            written.append(job.key)
            score = out.meta.get("expert_score") if isinstance(out.meta, dict) else None
            if isinstance(score, int | float) and math.isfinite(score):
                scores.append(float(score))

        def flush() -> None:
            for pos in sorted(held):
                commit(pos, held.pop(pos))

        own = executor is None
        ex = executor if executor is not None else make_executor("local", workers=1)
        if on_result is not None:
            on_result(0, len(todo))
        try:
            for finished, (pos, outcome) in enumerate(_outcomes(ex, todo, episode_fn, batch_fn, int(batch)), 1):
                ok, out, _ = outcome
                bar.update(1)
                if on_result is not None:
                    on_result(finished, len(todo))
                if not ok:
                    failed[todo[pos].key] = out[0]
                    if on_error == "raise":
                        flush()  # keep the work already done
                        raise GenerationError(f"episode {todo[pos].key!r} failed: {out[0]}\n{out[1]}")
                    bar.write(f"episode {todo[pos].key} failed: {out[0]}")
                if ordered:
                    held[pos] = outcome
                    while next_pos in held:
                        commit(next_pos, held.pop(next_pos))
                        next_pos += 1
                else:
                    commit(pos, outcome)
                post = {"stored": store.n_episodes}
                if scores:
                    post["score"] = f"{np.mean(scores):.3f}"
                if failed:
                    post["failed"] = len(failed)
                bar.set_postfix(post, refresh=False)
            flush()
        finally:
            bar.close()
            if own:
                ex.close()
        summary = store.summary()
    return {
        "store": str(store_path),
        "jobs": len(jobs),
        "skipped": skipped,
        "written": len(written),
        "failed": failed,
        "episodes": summary["episodes"],
        "steps": summary["steps"],
        "expert_score_mean": summary["expert_score_mean"],
        "wall_s": round(time.perf_counter() - t_start, 3),
    }


__all__ = ["DatasetError", "EpisodeResult", "GenerationError", "Job", "generate_episodes", "job_fingerprint"]
