"""SB3 callbacks of a SAC run: held-out evaluation, periodic checkpoints (resumable), training log."""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from doughlab.io import atomic_path, write_json

CHECKPOINT_DIR = "checkpoints"
LATEST = "latest.json"
BUFFER = "replay_buffer.pkl"


def run_episodes(act: Callable[[dict[str, np.ndarray]], np.ndarray], env, configs: Sequence[Any],
                 seed: int = 0) -> list[dict[str, Any]]:
    """One episode per configuration with ``act(obs) -> action (3,)``; per episode: config name, return,
    length, final normalized EMD. The env is reset with ``seed`` so that episodes are reproducible."""
    rows = []
    for cfg in configs:
        obs, info = env.reset(seed=seed, options={"config": cfg})
        ret, n, done = 0.0, 0, False
        while not done:
            obs, r, term, trunc, info = env.step(np.asarray(act(obs), dtype=np.float32))
            ret, n, done = ret + float(r), n + 1, term or trunc
        rows.append({"config": getattr(cfg, "name", str(cfg)), "return": ret, "length": n,
                     "normalized_emd": float(info.get("normalized_emd", np.nan))})
    return rows


def summarize(rows: list[dict[str, Any]]) -> dict[str, float]:
    r = np.array([x["return"] for x in rows])
    e = np.array([x["normalized_emd"] for x in rows])
    return {"mean_return": float(r.mean()), "std_return": float(r.std()),
            "normalized_emd": float(np.nanmean(e)), "normalized_emd_std": float(np.nanstd(e))}


class HeldoutEvalCallback(BaseCallback):
    """Every ``every`` environment steps (and at the end) run the deterministic policy once on each of
    ``configs`` (held-out) in ``env``; log ``eval/*`` to TensorBoard, append to ``history`` and write
    ``eval.json``; save the best (by normalized EMD) policy-interface checkpoint into ``best_dir``."""

    def __init__(self, env, configs: Sequence[Any], every: int, out: Path, best_dir: Path,
                 save_policy: Callable[[Any, Path], None], history: list[dict[str, Any]] | None = None,
                 log: Callable[[str], None] = print):
        super().__init__()
        self.env, self.configs, self.every, self.out = env, list(configs), int(every), Path(out)
        self.best_dir, self.save_policy, self.log = Path(best_dir), save_policy, log
        self.history: list[dict[str, Any]] = list(history or [])
        self.best = max((h["normalized_emd"] for h in self.history), default=-np.inf)
        self.next_at = self._next_after(self.history[-1]["step"] if self.history else 0)
        self.eval_time = 0.0

    def _next_after(self, step: int) -> int:
        return (step // self.every + 1) * self.every if self.every > 0 else np.iinfo(np.int64).max

    def _on_step(self) -> bool:
        if self.num_timesteps >= self.next_at:
            self.evaluate()
            self.next_at = self._next_after(self.num_timesteps)
        return True

    def evaluate(self) -> dict[str, Any]:
        t0 = time.perf_counter()
        model = self.model
        rows = run_episodes(lambda o: model.predict(o, deterministic=True)[0], self.env, self.configs)
        entry = {"step": int(self.num_timesteps), **summarize(rows), "episodes": rows}
        self.history.append(entry)
        for key in ("mean_return", "normalized_emd"):
            self.logger.record(f"eval/{key}", entry[key])
        self.logger.dump(self.num_timesteps)
        if entry["normalized_emd"] > self.best:
            self.best = entry["normalized_emd"]
            self.save_policy(model, self.best_dir)
            entry["best"] = True
        write_json(self.out / "eval.json", self.history)
        self.eval_time += time.perf_counter() - t0
        self.log(f"eval at step {entry['step']:,}: return {entry['mean_return']:.3f} ± {entry['std_return']:.3f}, "
                 f"normalized EMD {entry['normalized_emd']:.3f} ({len(rows)} held-out configurations)")
        return entry


class CheckpointCallback(BaseCallback):
    """Every ``every`` environment steps save ``checkpoints/sac_<step>.zip`` (SB3 model), the replay
    buffer (if ``save_buffer``) and ``checkpoints/latest.json`` last (so a crash mid-save leaves the
    previous checkpoint valid); keep the newest ``keep`` models."""

    def __init__(self, out: Path, every: int, keep: int = 2, save_buffer: bool = True,
                 extra: Callable[[], dict[str, Any]] | None = None):
        super().__init__()
        self.dir = Path(out) / CHECKPOINT_DIR
        self.every, self.keep, self.save_buffer, self.extra = int(every), int(keep), save_buffer, extra
        self.next_at = 0
        self.ckpt_time = 0.0

    def _on_training_start(self) -> None:
        self.next_at = (self.num_timesteps // self.every + 1) * self.every if self.every > 0 else np.inf

    def _on_step(self) -> bool:
        if self.num_timesteps >= self.next_at:
            self.save()
            self.next_at = (self.num_timesteps // self.every + 1) * self.every
        return True

    def save(self) -> Path:
        t0 = time.perf_counter()
        self.dir.mkdir(parents=True, exist_ok=True)
        step = int(self.num_timesteps)
        name = f"sac_{step:09d}.zip"
        with atomic_path(self.dir / name) as tmp:
            self.model.save(tmp)
        latest: dict[str, Any] = {"step": step, "model": name, "buffer": None}
        if self.save_buffer:
            with atomic_path(self.dir / BUFFER) as btmp:
                self.model.save_replay_buffer(btmp)
            latest["buffer"] = BUFFER
        if self.extra is not None:
            latest.update(self.extra())
        write_json(self.dir / LATEST, latest)
        for old in sorted(self.dir.glob("sac_*.zip"))[:-self.keep]:
            old.unlink()
        self.ckpt_time += time.perf_counter() - t0
        return self.dir / name


def latest_checkpoint(out: Path) -> dict[str, Any] | None:
    """``latest.json`` of a run with absolute paths, or None if the run has no valid checkpoint."""
    path = Path(out) / CHECKPOINT_DIR / LATEST
    if not path.is_file():
        return None
    try:
        latest = json.loads(path.read_text())
    except json.JSONDecodeError:
        return None
    model = path.parent / latest["model"]
    if not model.is_file():
        return None
    latest["model_path"] = model
    buf = latest.get("buffer")
    latest["buffer_path"] = path.parent / buf if buf and (path.parent / buf).is_file() else None
    return latest


class TrainLogCallback(BaseCallback):
    """Collects finished training episodes (return, length, normalized EMD, whether the actions were the
    random warm-up) and the wall time spent collecting (``collect_time``; ``collect_time_learning`` and
    ``steps_learning``: the part after the warm-up, when updates run); logs ``rollout/ep_normalized_emd``."""

    def __init__(self, learning_starts: int, episodes: list[dict[str, Any]] | None = None):
        super().__init__()
        self.learning_starts = learning_starts
        self.episodes: list[dict[str, Any]] = list(episodes or [])
        self.collect_time = self.collect_time_learning = 0.0
        self.steps_learning = 0
        self._t, self._step0 = 0.0, 0

    def _on_rollout_start(self) -> None:
        self._t, self._step0 = time.perf_counter(), int(self.num_timesteps)

    def _on_rollout_end(self) -> None:
        dt = time.perf_counter() - self._t
        self.collect_time += dt
        if self._step0 >= self.learning_starts:
            self.collect_time_learning += dt
            self.steps_learning += int(self.num_timesteps) - self._step0

    def _on_step(self) -> bool:
        for info in self.locals.get("infos", []):
            ep = info.get("episode")
            if ep is None:
                continue
            row = {"step": int(self.num_timesteps), "return": float(ep["r"]), "length": int(ep["l"]),
                   "normalized_emd": float(ep.get("normalized_emd", np.nan)),
                   "random": bool(self.num_timesteps <= self.learning_starts)}
            self.episodes.append(row)
            self.logger.record_mean("rollout/ep_normalized_emd", row["normalized_emd"])
        return True
