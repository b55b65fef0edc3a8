"""DAgger-style relabelling (Ross et al. 2011) for an open-loop expert: the expert re-plans from states a policy
reached, and the re-plans join the demonstrations.

For each training configuration of a demonstration store the policy is rolled out closed loop; at a step t drawn
per configuration (seeded, uniform in ``from_steps``) the expert (:func:`~doughlab.expert.optimize_batch`) keeps
the policy's first t actions and optimises the rest, starting from the policy's own. The replay of that plan is
an episode whose steps t… are labelled by the expert and whose steps before t hold what the policy saw and did
(``labelled`` = 0: history only, never a training target; :class:`~doughlab.data.DemoDataset`). The expert's
plan scores at least the policy's (its warm start is among the scored iterates).

:func:`relabel_store` writes a new store: the source's episodes (``labelled`` all 1) followed by one relabelled
episode per configuration (key ``relabel_{i:05d}``, i = the configuration's position in name order). Resumable
per episode like ``demos generate``; rerunning into the same store with another source, policy (its files'
digest), step bounds, seed or expert settings is refused.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from doughlab.errors import DoughlabError


class RelabelError(DoughlabError, ValueError):
    """Bad relabelling input: a missing or empty store, an unusable policy, bad step bounds."""


def from_step_draws(n: int, from_steps: tuple[int, int], seed: int) -> np.ndarray:
    """(n,) steps t, uniform in the inclusive ``from_steps``, one per configuration position (seeded)."""
    lo, hi = from_steps
    return np.random.default_rng([seed, 4241]).integers(lo, hi + 1, size=n)


def checkpoint_digest(path: str | os.PathLike) -> str:
    """SHA-256 (16 hex digits) over the names and bytes of a checkpoint directory's files."""
    h = hashlib.sha256()
    for f in sorted(Path(path).rglob("*")):
        if f.is_file():
            h.update(f.relative_to(path).as_posix().encode())
            h.update(f.read_bytes())
    return h.hexdigest()[:16]


def copy_labelled(source, dest) -> int:
    """Append every episode of the open store ``source`` missing from ``dest`` with ``labelled`` = 1 on each
    step (same key, meta, fingerprint and provenance); returns how many were copied."""
    copied = 0
    for i in range(source.n_episodes):
        ep = source.episode(i)
        if dest.has_episode(ep.key):
            continue
        arrays = {**ep.arrays, "labelled": np.ones(ep.n_steps, np.float32)}
        dest.append_episode(ep.key, arrays, ep.meta, fingerprint=ep.fingerprint, provenance=ep.provenance)
        copied += 1
    return copied


def relabel_store(data: str | os.PathLike, policy_path: str | os.PathLike, out: str | os.PathLike, *,
                  from_steps: tuple[int, int] | None = None, configs: int | None = None, seed: int = 0,
                  settings=None, workers: int | None = None, executor: str = "local", address: str | None = None,
                  batch: int = 5, rollout_batch: int = 25, progress: bool = True,
                  expert_overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """Write (or resume) at ``out`` the store ``data`` plus the expert's re-plans from the states the policy at
    ``policy_path`` (a checkpoint directory) reached (module docstring).

    ``from_steps``: inclusive bounds of the step t the expert re-plans from (1 ≤ lo ≤ hi < horizon T; default
    ``(T // 6, T − T // 6)``, at least 1: 4…20 at ``quick``);
    ``configs``: relabel only the first that many configurations in name order (None: all of the store's);
    ``seed``: the draws of t and the rollouts' seeds; ``settings``: the expert's (default: the store's preset's,
    with ``expert_overrides`` such as ``{"iterations": 30}``; None values ignored);
    ``batch``: re-plans optimised together per task; ``rollout_batch``: policy episodes stepped together.
    Returns the generation summary plus ``copied``, ``relabelled`` (configurations stored), ``policy_score_mean``
    (the policy's episodes, replayed: the re-plans' ``init_score``) and ``relabel_score_mean`` (the re-plans) over
    them, and ``not_relabelled`` (configurations whose policy episode's simulation failed).
    """
    from doughlab.data import DemoStore
    from doughlab.data.demos import demo_batch, demo_episode, demo_fingerprint
    from doughlab.data.generate import GenerationError, Job, generate_episodes
    from doughlab.expert import DemoSpec, expert_settings
    from doughlab.parallel import make_executor
    from doughlab.policies.base import load_policy
    from doughlab.tasks import get_preset

    data, out = Path(data), Path(out)
    metas = _source_metas(data, out)
    preset = get_preset(str(metas[0].get("preset") or "quick"))
    T = preset.horizon
    lo, hi = (int(x) for x in from_steps) if from_steps is not None else (max(1, T // 6), T - T // 6)
    if not 1 <= lo <= hi < T:
        raise RelabelError(f"from_steps must satisfy 1 ≤ lo ≤ hi < {T} (the horizon at {preset.name}), got {lo}:{hi}")
    if batch < 1 or rollout_batch < 1:
        raise RelabelError(f"batch and rollout_batch must be ≥ 1, got {batch} and {rollout_batch}")
    if configs is not None and configs < 1:
        raise RelabelError(f"--configs must be ≥ 1, got {configs}")
    by_name: dict[str, dict] = {}
    for m in metas:
        if m.get("config_name") and m.get("config"):
            by_name.setdefault(str(m["config_name"]), m["config"])
    names = sorted(by_name)[:configs]
    if not names:
        raise RelabelError(f"{data}: no episode names its configuration (meta config_name / config)")
    try:
        policy = load_policy(policy_path)
    except Exception as e:  # noqa: BLE001 - a missing or corrupt checkpoint: one line
        raise RelabelError(f"cannot load the policy at {policy_path}: {e}") from e
    if settings is None:
        try:
            settings = expert_settings(preset, **(expert_overrides or {}))
        except (TypeError, ValueError) as e:
            raise RelabelError(f"expert settings: {e}") from None
    steps_at = from_step_draws(len(names), (lo, hi), seed)
    keys = [f"relabel_{i:05d}" for i in range(len(names))]

    inputs = json.loads(json.dumps({"source": str(data.resolve()), "policy": str(Path(policy_path).resolve()),
                                    "policy_digest": checkpoint_digest(policy_path), "from_steps": [lo, hi],
                                    "configs": configs, "seed": seed, "settings": asdict(settings)}))
    with DemoStore(out, mode="a") as dest:
        had = dest.attrs.get("relabel")
        if had is not None and had != inputs:
            changed = sorted(k for k in inputs if had.get(k) != inputs[k])
            raise RelabelError(f"{out} was relabelled with other inputs ({', '.join(changed)} differ); use a new "
                               "--out or the same inputs to resume")
        dest.update_attrs(relabel=inputs)
        with DemoStore(data, mode="r") as src:
            copied = copy_labelled(src, dest)
        stored = {k for k in keys if dest.has_episode(k)}
    plans, failed = _policy_episodes(policy, [by_name[n] for n in names], [k in stored for k in keys],
                                     preset.name, seed, rollout_batch)
    jobs = []
    for i, name in enumerate(names):
        if keys[i] in stored:
            jobs.append(Job(key=keys[i]))  # already written: skipped by generate_episodes
            continue
        if i not in plans:  # the policy's simulation failed
            continue
        spec = DemoSpec(preset=preset.name, config=by_name[name], seed=10_000_000 + seed * 100_003 + i,
                        settings=settings, init_actions=tuple(map(tuple, plans[i].tolist())),
                        fixed_steps=int(steps_at[i]))
        jobs.append(Job(key=keys[i], args=spec, fingerprint=demo_fingerprint(preset, spec)))
    try:
        with make_executor(executor, workers=workers, address=address) as ex:
            summary = generate_episodes(out, jobs, demo_episode, ex, progress=progress, batch=batch,
                                        batch_fn=demo_batch if batch > 1 else None)
    except GenerationError as e:
        raise RelabelError(str(e).splitlines()[0]) from e
    with DemoStore(out, mode="r") as dest:
        relabelled = [dest.meta(dest.resolve(k)) for k in keys if dest.has_episode(k)]

    def mean(key: str) -> float | None:
        return float(np.mean([m[key] for m in relabelled])) if relabelled else None

    return {**summary, "copied": copied, "relabelled": len(relabelled), "policy_score_mean": mean("init_score"),
            "relabel_score_mean": mean("expert_score"),
            "not_relabelled": sorted(names[i] for i in np.flatnonzero(failed))}


def _source_metas(data: Path, out: Path) -> list[dict]:
    """The episodes' metadata of the source store, refusing a missing, empty or relabelled one and ``out`` = it."""
    from doughlab.data import DatasetError, DemoStore

    if not data.exists():
        raise RelabelError(f"no demonstration store at {data}")
    if out.resolve() == data.resolve():
        raise RelabelError(f"--out must be a new store, not the source {data}")
    try:
        with DemoStore(data, mode="r") as src:
            if src.n_episodes == 0:
                raise RelabelError(f"{data}: the demonstration store has no episodes")
            if "labelled" in src.array_names:
                raise RelabelError(f"{data} is itself a relabelled store; relabel its source instead")
            return [src.meta(i) for i in range(src.n_episodes)]
    except DatasetError as e:
        raise RelabelError(str(e)) from e


def _policy_episodes(policy, configs: list[dict], stored: list[bool], preset: str, seed: int,
                     rollout_batch: int) -> tuple[dict[int, np.ndarray], np.ndarray]:
    """The policy's closed-loop episodes on ``configs`` in fixed chunks of ``rollout_batch`` (chunk c0 seeded
    ``seed + c0``, so a resumed run rolls out the same episodes; a chunk all ``stored`` is skipped): the
    executed actions ``(T, A)`` by position, and the ``(n,)`` mask of failed simulations (never relabelled)."""
    from doughlab.policies.runner import closed_loop

    plans: dict[int, np.ndarray] = {}
    failed = np.zeros(len(configs), bool)
    for c0 in range(0, len(configs), rollout_batch):
        chunk = list(range(c0, min(c0 + rollout_batch, len(configs))))
        if all(stored[i] for i in chunk):
            continue
        run = closed_loop(policy, [configs[i] for i in chunk], preset, seed + c0)
        for j, i in enumerate(chunk):
            failed[i] = run.failed[j]
            if not run.failed[j]:
                plans[i] = run.actions[j]
    return plans, failed


__all__ = ["RelabelError", "copy_labelled", "from_step_draws", "relabel_store"]
