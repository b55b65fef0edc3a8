"""Worker side of an evaluation: roll an agent on one configuration (:func:`run_episode`) or a trained policy on
several at once in one batched simulator (:func:`run_episode_batch`); both return the same records.

A batch is B configurations of one checkpoint agent stepped together in a
:class:`~doughlab.tasks.vector_env.RollDoughVectorEnv` (scene i behaves exactly like the single env with the
same configuration, seed and actions), the policy queried once per step for all B (one batched ``predict``
through :class:`~doughlab.policies.runner.PolicyRunner`). The protocol is the single-episode one: same
configurations, env seed, horizon, clipping and scoring. Two things differ: the policy's inference
generator is shared by the B episodes (a stochastic sampler — DFO, Langevin, diffusion, Gaussian BC — draws
other samples than it would one episode at a time), and batched matrix products round differently in the
last bits. ``inference_ms_per_step`` and ``episode_seconds`` of a batched record are the batch's time over B.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from doughlab.evaluation.agents import AgentSpec, build_agent
from doughlab.evaluation.scoring import score_final
from doughlab.io import tmp_path
from doughlab.tasks import TaskConfig, get_preset, load_config


@dataclass(frozen=True)
class EpisodeJob:
    """One configuration to roll out (picklable; run by :func:`run_episode` in a worker)."""

    agent: AgentSpec
    preset: str
    config: str  # canonical configuration name
    seed: int
    video: str | None = None  # where to write the video (None: no video)
    video_size: int = 256


_ENVS: dict[tuple, Any] = {}


def _env(preset: str, render: bool, size: int):
    from doughlab.tasks import RollDoughEnv

    key = (preset, render, size)
    if key not in _ENVS:
        _ENVS[key] = RollDoughEnv(preset, render_mode="rgb_array" if render else None, render_size=size)
    return _ENVS[key]


def _vector_env(preset: str, n: int):
    from doughlab.tasks.vector_env import RollDoughVectorEnv

    key = ("vector", preset, n)
    if key not in _ENVS:
        _ENVS[key] = RollDoughVectorEnv(n, preset)
    return _ENVS[key]


def _rounded(rows: list) -> list[list[float]]:
    return [[round(float(v), 4) for v in r] for r in rows]


def _record(cfg: TaskConfig, preset, final: np.ndarray, *, steps: int, clipped: int, act_s: float, plan_s: float,
            sim_error: str | None, env_emd: Any, agent_info: dict, seed: int, label: str, actions: list,
            tool_path: list) -> dict[str, Any]:
    """The per-configuration record (:mod:`doughlab.evaluation.evaluate`) of a finished episode; ``actions``
    ``(steps, A)`` as the agent returned them (before the env's clip), ``tool_path`` ``(steps + 1, 3)`` the roller's
    centre from the reset on (``doughlab.evaluation.rollout_stats``)."""
    s = score_final(cfg, preset, final)
    if sim_error and sim_error.startswith(f"{label}: non-finite action"):
        s["score"] = s["emd"] = math.nan
    return {
        "config": cfg.name, "split": cfg.name.split("-")[0], "index": cfg.extras.get("index"),
        "volume": cfg.volume, "radius": cfg.radius, "target_distance": cfg.target_distance,
        "roller_index": cfg.extras.get("roller_index"), **s,
        "env_normalized_emd": env_emd,
        "inference_ms_per_step": 1000.0 * (plan_s + act_s) / max(steps, 1),
        "act_ms_per_step": 1000.0 * act_s / max(steps, 1), "plan_seconds": plan_s, "steps": steps,
        "clipped_fraction": clipped / max(steps, 1), "sim_error": sim_error,
        "agent_info": dict(agent_info), "seed": int(seed), "actions": _rounded(actions),
        "tool_path": _rounded(tool_path), "_final": np.asarray(final, dtype=np.float32),
    }


def run_episode(job: EpisodeJob) -> dict[str, Any]:
    """Roll ``job.agent`` on one configuration; returns the record plus ``_final`` particles (N,3)."""
    p = get_preset(job.preset)
    cfg = load_config(job.config)
    agent = build_agent(job.agent)
    env = _env(p.name, job.video is not None, job.video_size)
    t_start = time.perf_counter()
    obs, _ = env.reset(seed=int(job.seed), options={"config": cfg})
    agent.prepare(p)
    t0 = time.perf_counter()
    agent.reset(cfg, p, int(job.seed))
    plan_s = time.perf_counter() - t0
    frames = [env.render()] if job.video else []
    act_s, clipped, steps, sim_error, info = 0.0, 0, 0, None, {}
    actions, tool_path = [], [obs["tool"][:3]]
    for _ in range(p.horizon):
        t0 = time.perf_counter()
        a = np.asarray(agent.act(obs), dtype=np.float64)
        act_s += time.perf_counter() - t0
        if not np.isfinite(a).all():  # a broken policy: this episode fails (score NaN), the others go on
            sim_error = f"{job.agent.label}: non-finite action {a.tolist()} at step {steps}"
            break
        actions.append(a)
        if np.abs(a).max() > 1.0:
            clipped += 1
            a = np.clip(a, -1.0, 1.0)
        obs, _, terminated, truncated, info = env.step(a)
        tool_path.append(obs["tool"][:3])
        steps += 1
        if job.video:
            frames.append(env.render())
        if terminated:
            sim_error = str(info.get("sim_error", "terminated"))
            break
        if truncated:
            break
    final = agent.final_hook(env.particles(), cfg, p)
    record = _record(cfg, p, final, steps=steps, clipped=clipped, act_s=act_s, plan_s=plan_s, sim_error=sim_error,
                     env_emd=info.get("normalized_emd"), agent_info=agent.info, seed=job.seed, label=job.agent.label,
                     actions=actions, tool_path=tool_path)
    if job.video:
        record["video_file"] = str(_write_video_atomic(frames, Path(job.video), fps=max(1, min(10, p.horizon // 2))))
    record["episode_seconds"] = time.perf_counter() - t_start
    return record


def run_episode_batch(jobs: tuple[EpisodeJob, ...]) -> list[dict[str, Any]]:
    """Roll one checkpoint agent on the configurations of ``jobs`` (same agent, preset and seed, no videos)
    together in a vector env; returns one record per job, in order (see the module docstring)."""
    import torch

    from doughlab.policies.runner import PolicyRunner

    first = jobs[0]
    if any(j.agent != first.agent or j.preset != first.preset or j.seed != first.seed or j.video for j in jobs):
        raise ValueError("a batch holds configurations of one agent, preset and seed, without videos")
    if len(jobs) == 1:
        return [run_episode(first)]
    p, B = get_preset(first.preset), len(jobs)
    cfgs = [load_config(j.config) for j in jobs]
    agent = build_agent(first.agent)
    env = _vector_env(p.name, B)
    t_start = time.perf_counter()
    obs, _ = env.reset(seed=[int(first.seed)] * B, options={"configs": cfgs})
    agent.prepare(p)
    agent.reset(cfgs[0], p, int(first.seed))
    runner = PolicyRunner(agent.policy, torch.Generator().manual_seed(int(first.seed)), agent.execution)
    act_s, clipped, steps = 0.0, np.zeros(B, int), np.zeros(B, int)
    errors: list[str | None] = [None] * B
    emds: list[Any] = [None] * B
    finals: list[np.ndarray | None] = [None] * B
    live = np.ones(B, bool)
    actions: list[list] = [[] for _ in range(B)]
    tool_path: list[list] = [[obs["tool"][i, :3]] for i in range(B)]
    for _ in range(p.horizon):
        t0 = time.perf_counter()
        a = np.asarray(runner.act_batch(obs), dtype=np.float64).reshape(B, -1)
        act_s += time.perf_counter() - t0
        bad = live & ~np.isfinite(a).all(-1)
        if bad.any():  # a broken action fails its episode (score NaN), the others go on
            x = env.particles()
            for i in np.flatnonzero(bad):
                errors[i] = f"{first.agent.label}: non-finite action {a[i].tolist()} at step {int(steps[i])}"
                finals[i], live[i] = x[i], False
        a = np.where(live[:, None] & np.isfinite(a), a, 0.0)
        clipped += live & (np.abs(a).max(-1) > 1.0)
        obs, _, terminated, truncated, info = env.step(np.clip(a, -1.0, 1.0))
        for i in np.flatnonzero(live):
            actions[i].append(a[i])
            tool_path[i].append(obs["tool"][i, :3])
        steps += live
        ended = live & (terminated | truncated)
        if ended.any():
            x = env.particles()
            for i in np.flatnonzero(ended):
                finals[i], live[i] = x[i], False
                if terminated[i]:
                    errors[i] = str(info["sim_error"][i]) if info.get("_sim_error", [False] * B)[i] else "terminated"
                elif info.get("_normalized_emd", [False] * B)[i]:
                    emds[i] = float(info["normalized_emd"][i])
        if not live.any():
            break
    x = env.particles()
    wall = time.perf_counter() - t_start
    info_agent = {**agent.info, "replans": runner.replans, "batch": B}
    records = []
    for i, (job, cfg) in enumerate(zip(jobs, cfgs, strict=True)):
        final = agent.final_hook(finals[i] if finals[i] is not None else x[i], cfg, p)
        rec = _record(cfg, p, final, steps=int(steps[i]), clipped=int(clipped[i]), act_s=act_s / B, plan_s=0.0,
                      sim_error=errors[i], env_emd=emds[i], agent_info=info_agent, seed=job.seed,
                      label=first.agent.label, actions=actions[i], tool_path=tool_path[i])
        rec["episode_seconds"] = wall / B
        records.append(rec)
    return records


def run_job(job: EpisodeJob | tuple[EpisodeJob, ...]) -> list[dict[str, Any]]:
    """A worker task: one episode or a batch of them; returns their records."""
    return run_episode_batch(job) if isinstance(job, tuple) else [run_episode(job)]


def _write_video_atomic(frames: list, target: Path, fps: int) -> Path:
    """Write a video to a temporary name and move it onto ``target`` (``.gif`` if MP4 writing failed)."""
    import contextlib
    import os

    from doughlab.tasks import write_video

    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_path(target)
    try:
        written = write_video(frames, tmp, fps=fps)
        final = target if written.suffix == target.suffix else target.with_suffix(written.suffix)
        os.replace(written, final)
        return final
    finally:
        for q in (tmp, tmp.with_suffix(".gif")):
            with contextlib.suppress(FileNotFoundError):
                q.unlink()
