"""A cheap, deterministic stand-in for the expert: synthetic episodes with the real layout (numpy only).

Used by the data layer's tests and to exercise generation, storage and loading without the simulator.
The episode is a function of ``job.args`` alone, so every executor and every rerun produce the same bytes.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from doughlab.data.generate import EpisodeResult, Job, job_fingerprint


def synthetic_jobs(n: int, *, seed: int = 0, steps: tuple[int, int] = (4, 9), n_points: int = 32,
                   n_goal: int = 16, delay: float = 0.0, fail_keys: tuple[str, ...] = ()) -> list[Job]:
    """``n`` jobs ``ep_00000 ...`` with episode lengths drawn from [steps[0], steps[1]] by ``seed``.

    ``delay`` (s): sleep inside each episode (to make a run slow enough to interrupt);
    ``fail_keys``: jobs whose episode raises ``RuntimeError``. Neither enters the fingerprint.
    """
    rng = np.random.default_rng(seed)
    jobs = []
    for i in range(n):
        settings = {"seed": int(seed * 100_003 + i), "n_steps": int(rng.integers(steps[0], steps[1] + 1)),
                    "n_points": n_points, "n_goal": n_goal}
        key = f"ep_{i:05d}"
        args = {**settings, "delay": float(delay), "fail": key in fail_keys}
        jobs.append(Job(key=key, args=args, fingerprint=job_fingerprint(settings)))
    return jobs


def synthetic_episode(job: Job) -> EpisodeResult:
    """A dough-like episode: a blob flattening towards a disc while a roller moves by the actions.

    Arrays: ``points`` (T, n_points, 3), ``goal`` (T, n_goal, 3), ``tool`` (T, 7), ``action`` (T, 3),
    all float32. Meta: ``config``, ``expert_score``, ``loss_curve``, ``seed``.
    """
    a: dict[str, Any] = job.args
    if a.get("delay"):
        time.sleep(a["delay"])
    if a.get("fail"):
        raise RuntimeError(f"synthetic failure of {job.key}")
    rng = np.random.default_rng(a["seed"])
    t, n, m = a["n_steps"], a["n_points"], a["n_goal"]
    volume = float(rng.uniform(0.5, 1.5))
    target = rng.uniform(-0.2, 0.2, size=3) * np.array([1.0, 0.0, 1.0])
    action = rng.uniform(-1.0, 1.0, size=(t, 3))
    blob = rng.normal(size=(n, 3)) * 0.05 * volume ** (1 / 3)
    flat = np.linspace(0.0, 1.0, t)[:, None, None]
    points = blob[None] * np.array([1.0 + flat[..., 0], 1.0 - 0.8 * flat[..., 0], 1.0 + flat[..., 0]]
                                   ).transpose(1, 2, 0) + 0.5
    ang = rng.uniform(0, 2 * np.pi, m)
    rad = np.sqrt(rng.uniform(0, 1, m)) * 0.1
    disc = np.stack([rad * np.cos(ang), np.full(m, 0.01), rad * np.sin(ang)], axis=1) + target + 0.5
    yaw = np.cumsum(action[:, 1] * 0.0667)
    pos = np.cumsum(action * np.array([0.0667, 0.0, 0.001]), axis=0) + np.array([0.5, 0.1, 0.5])
    quat = np.stack([np.zeros(t), np.sin(yaw / 2), np.zeros(t), np.cos(yaw / 2)], axis=1)  # xyzw about y
    loss = np.sort(rng.uniform(0.1, 1.0, size=12))[::-1]
    arrays = {
        "points": points.astype(np.float32),
        "goal": np.repeat(disc[None], t, axis=0).astype(np.float32),
        "tool": np.concatenate([pos, quat], axis=1).astype(np.float32),
        "action": action.astype(np.float32),
    }
    meta = {
        "config": {"volume": volume, "target": target.tolist(), "n_steps": t},
        "expert_score": float(rng.uniform(0.55, 0.8)),
        "loss_curve": loss.tolist(),
        "seed": int(a["seed"]),
    }
    return EpisodeResult(arrays=arrays, meta=meta)


def synthetic_batch(jobs: list[Job]) -> list[EpisodeResult]:
    """:func:`synthetic_episode` of several jobs in one call (the batched path); any failure fails them all."""
    return [synthetic_episode(job) for job in jobs]
