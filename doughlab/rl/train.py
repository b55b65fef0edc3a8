"""SAC training: ``train_sac(preset, steps, seed, out, ...) -> final policy checkpoint``.

A run directory holds::

    config.json          the SACConfig (a rerun with other settings is refused; steps may grow)
    tb/                  TensorBoard logs (SB3's train/* and rollout/*, plus eval/* and ep_normalized_emd)
    checkpoints/         sac_<step>.zip (newest ``keep_checkpoints``), replay_buffer.pkl, latest.json
    eval.json            held-out evaluations (step, mean return, normalized EMD, per configuration)
    train_log.json       every training episode (step, return, length, normalized EMD, random warm-up?)
    best/                policy-interface checkpoint of the best held-out evaluation (monitoring only)
    policy/              policy-interface checkpoint of the final actor  ← returned
    sac_final.zip        the final SB3 model
    summary.json         steps, wall time, environment steps/s, buffer memory, final evaluation

Rerunning the same command resumes from ``checkpoints/latest.json`` (model, replay buffer, step count,
logs); a finished run returns its ``policy/`` at once.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from doughlab.rl.buffer import check_buffer_fits, estimate_buffer
from doughlab.rl.callbacks import (
    CheckpointCallback,
    HeldoutEvalCallback,
    TrainLogCallback,
    latest_checkpoint,
    write_json,
)
from doughlab.rl.config import SACConfig, fmt_bytes, sac_config
from doughlab.rl.envs import env_cloud_sizes, make_env, make_train_vec_env, sample_observations

# settings that may change between a run and its resumption
RESUMABLE_CHANGES = {"steps", "eval_every", "eval_configs", "ckpt_every", "keep_checkpoints", "save_replay_buffer",
                     "vec_env", "env_processes", "torch_threads", "device", "env_device"}


class RunConfigError(ValueError):
    """An existing run directory was made with other settings."""


def train_sac(preset: str = "quick", steps: int | None = None, seed: int = 0, out: str | Path = "runs/sac",
              n_envs: int | None = None, encoder: str = "pointnet2", *, config: SACConfig | None = None,
              resume: bool = True, progress: bool = True, log: Callable[[str], None] = print,
              **overrides: Any) -> Path:
    """Train SAC on ``doughlab/RollDough-v0`` and return the final policy checkpoint directory.

    preset: ``tiny``/``quick``/``paper`` (defaults per :func:`doughlab.rl.sac_config`); steps: environment
    steps in total (default :func:`doughlab.rl.sac_budget`); seed: SB3/env seed; out: run directory;
    n_envs: parallel training envs; encoder: ``pointnet2`` or ``pointnet``; config: a full SACConfig
    instead (then the other settings are ignored); resume: continue from the run's last checkpoint
    (False: refuse a directory that already has one); overrides: any other SACConfig field.
    The replay buffer's memory is reported first; a buffer that cannot fit is refused
    (:class:`doughlab.rl.buffer.BufferTooLargeError`) before any env is started.
    """
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import CallbackList

    from doughlab.rl.buffer import PointCloudReplayBuffer
    from doughlab.rl.clouds import cloud_statistics
    from doughlab.rl.features import PointCloudFeatures
    from doughlab.tasks.configs import heldout_configs

    cfg = (config if config is not None
           else sac_config(preset, encoder, steps=steps, seed=seed, n_envs=n_envs, **overrides)).validate()
    out = Path(out)
    torch.set_num_threads(cfg.torch_threads)
    latest = _prepare_run_dir(out, cfg, resume)
    if latest is not None and latest["step"] >= cfg.steps and (out / "policy" / "config.json").is_file():
        log(f"{out}: already trained to {latest['step']:,} ≥ {cfg.steps:,} steps; nothing to do")
        return out / "policy"

    # -- memory, before anything is started --------------------------------------------------------------
    buffer_size = min(cfg.buffer_size, cfg.steps)
    probe = make_env(cfg.preset, "train", cfg.obs_points, cfg.obs_goal, cfg.torch_threads, device=cfg.env_device)
    est = estimate_buffer(probe.observation_space, probe.action_space, buffer_size, cfg.buffer_dtype)
    probe.close()
    log(est.describe() + (f" (buffer_size {cfg.buffer_size:,} capped at the {cfg.steps:,}-step budget)"
                          if buffer_size < cfg.buffer_size else ""))
    check_buffer_fits(est)

    train_freq, grad_steps = cfg.train_schedule()
    env_points, env_goal = env_cloud_sizes(cfg.preset)
    meta = {"env_points": env_points, "env_goal": env_goal, "preset": cfg.preset}
    history = json.loads((out / "eval.json").read_text()) if latest and (out / "eval.json").is_file() else []
    episodes = (json.loads((out / "train_log.json").read_text()).get("episodes", [])
                if latest and (out / "train_log.json").is_file() else [])
    venv = make_train_vec_env(cfg)
    eval_env = make_env(cfg.preset, "heldout", cfg.obs_points, cfg.obs_goal, cfg.torch_threads,
                        device=cfg.env_device, reward=cfg.reward)
    try:
        if latest is not None:
            model = SAC.load(latest["model_path"], env=venv, device=cfg.device)
            if latest["buffer_path"] is not None:
                model.load_replay_buffer(latest["buffer_path"])
            log(f"resuming {out} from step {model.num_timesteps:,} (replay buffer: "
                f"{model.replay_buffer.size():,} transitions{'' if latest['buffer_path'] else ', not saved: empty'})")
            # logs written after the checkpoint are replayed by the resumed run
            history = [h for h in history if h["step"] <= model.num_timesteps]
            episodes = [e for e in episodes if e["step"] <= model.num_timesteps]
        else:
            stats = cloud_statistics(sample_observations(cfg, n=16, seed=0))
            policy_kwargs = {
                "features_extractor_class": PointCloudFeatures,
                "features_extractor_kwargs": {"encoder": dataclasses.asdict(cfg.encoder), "normalization": stats},
                "net_arch": list(cfg.net_arch), "share_features_extractor": cfg.share_features_extractor}
            model = SAC("MultiInputPolicy", venv, learning_rate=cfg.learning_rate, buffer_size=buffer_size,
                        learning_starts=cfg.learning_starts, batch_size=cfg.batch_size, tau=cfg.tau, gamma=cfg.gamma,
                        train_freq=(train_freq, "step"), gradient_steps=grad_steps, ent_coef=cfg.ent_coef,
                        replay_buffer_class=PointCloudReplayBuffer,
                        replay_buffer_kwargs={"cloud_dtype": cfg.buffer_dtype}, policy_kwargs=policy_kwargs,
                        tensorboard_log=str(out / "tb"), seed=cfg.seed, device=cfg.device, verbose=0)
        model.doughlab_meta = meta
        n_params = sum(p.numel() for p in model.policy.parameters())
        log(f"SAC at {cfg.preset}: {cfg.steps:,} env steps, {cfg.n_envs} env(s) ({cfg.vec_env}"
            f"{f' in {cfg.env_processes} processes' if cfg.env_processes > 1 else ''}), encoder "
            f"{cfg.encoder.kind} ({n_params:,} parameters in actor + critics), batch {cfg.batch_size}, "
            f"{grad_steps} gradient step(s) every {train_freq} vectorised step(s), warm-up {cfg.learning_starts:,}")

        eval_cfgs = heldout_configs()[: cfg.eval_configs or None]
        evaluator = HeldoutEvalCallback(eval_env, eval_cfgs, cfg.eval_every, out, out / "best", _save_policy,
                                        history, log)
        trainlog = TrainLogCallback(cfg.learning_starts, episodes)
        ckpt = CheckpointCallback(out, cfg.ckpt_every, cfg.keep_checkpoints, cfg.save_replay_buffer)
        start_step = int(model.num_timesteps)
        t0 = time.perf_counter()
        model.learn(total_timesteps=cfg.steps - start_step, callback=CallbackList([trainlog, evaluator, ckpt]),
                    reset_num_timesteps=latest is None, tb_log_name="sac", progress_bar=progress)
        learn_time = time.perf_counter() - t0
        in_learn = evaluator.eval_time + ckpt.ckpt_time  # the final evaluation and save below are not timed
        done = int(model.num_timesteps)
        if not evaluator.history or evaluator.history[-1]["step"] != done:
            evaluator.evaluate()
        ckpt.save()
        model.save(out / "sac_final.zip")
        _save_policy(model, out / "policy")
        write_json(out / "train_log.json", {"episodes": trainlog.episodes})
        summary = _summary(cfg, est, trainlog, evaluator, ckpt, start_step, done, learn_time, in_learn)
        write_json(out / "summary.json", summary)
        log(f"trained {done - start_step:,} steps in {learn_time:.0f} s: {summary['env_steps_per_s']:.2f} env steps/s "
            f"(collection alone {summary['collect_steps_per_s']:.1f}/s); final held-out normalized EMD "
            f"{summary['final_eval']['normalized_emd']:.3f}; policy → {out / 'policy'}")
        return out / "policy"
    finally:
        venv.close()
        eval_env.close()


def _summary(cfg: SACConfig, est, trainlog: TrainLogCallback, evaluator: HeldoutEvalCallback,
             ckpt: CheckpointCallback, start: int, done: int, learn_time: float, in_learn: float) -> dict[str, Any]:
    """``in_learn``: seconds of evaluation and checkpoints inside ``learn_time`` (the rest is collection and
    updates; the final evaluation and save come after it)."""
    n = done - start
    update = max(learn_time - trainlog.collect_time - in_learn, 0.0)
    rand = [e["return"] for e in trainlog.episodes if e["random"]]
    last = [e["return"] for e in trainlog.episodes[-20:] if not e["random"]]
    final = {k: v for k, v in evaluator.history[-1].items() if k != "episodes"}
    return {
        "preset": cfg.preset, "steps": done, "steps_this_run": n, "learn_time_s": learn_time,
        "env_steps_per_s": n / learn_time if learn_time > 0 else float("nan"),
        "collect_time_s": trainlog.collect_time, "collect_steps_per_s": n / max(trainlog.collect_time, 1e-9),
        "update_time_s": update,
        # after the warm-up: collection and updates only (evaluations and checkpoints left out)
        "learning_env_steps_per_s": (trainlog.steps_learning / (trainlog.collect_time_learning + update)
                                     if trainlog.steps_learning else None),
        "eval_time_s": evaluator.eval_time, "checkpoint_time_s": ckpt.ckpt_time,
        "n_envs": cfg.n_envs, "env_processes": cfg.env_processes, "torch_threads": cfg.torch_threads,
        "updates_per_step": cfg.updates_per_step, "batch_size": cfg.batch_size,
        "buffer": {"transitions": est.buffer_size, "bytes_per_transition": est.per_transition,
                   "bytes": est.total, "human": fmt_bytes(est.total)},
        "random_return_mean": float(np.mean(rand)) if rand else None,
        "last20_return_mean": float(np.mean(last)) if last else None,
        "final_eval": final, "best_normalized_emd": evaluator.best,
    }


def _save_policy(model: Any, directory: Path) -> None:
    """Write the policy-interface checkpoint of ``model``'s actor into ``directory`` (atomically)."""
    from doughlab.rl.policy import SACPolicy

    directory = Path(directory)
    tmp = directory.with_name(directory.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    SACPolicy.from_sb3(model).save(tmp)
    old = directory.with_name(directory.name + ".old")
    if directory.exists():
        shutil.rmtree(old, ignore_errors=True)
        directory.rename(old)
    tmp.rename(directory)
    shutil.rmtree(old, ignore_errors=True)


def _prepare_run_dir(out: Path, cfg: SACConfig, resume: bool) -> dict[str, Any] | None:
    """Create ``out`` or check it belongs to ``cfg``; return its latest checkpoint (None: fresh run)."""
    out.mkdir(parents=True, exist_ok=True)
    path = out / "config.json"
    latest = latest_checkpoint(out)
    if path.is_file():
        saved = json.loads(path.read_text())
        new = json.loads(json.dumps(cfg.to_dict()))
        # a field added after the run was made compares as its default (e.g. ``reward``)
        saved = {**json.loads(json.dumps(SACConfig(preset=cfg.preset).to_dict())), **saved}
        diff = sorted(k for k in set(saved) | set(new) if saved.get(k) != new.get(k) and k not in RESUMABLE_CHANGES)
        if diff and latest is not None:
            detail = "; ".join(f"{k}: {saved.get(k)!r} → {new.get(k)!r}" for k in diff)
            raise RunConfigError(f"{out} holds a SAC run with other settings ({detail}); "
                                 "use another --out or the same settings")
    if latest is not None and not resume:
        raise RunConfigError(f"{out} already holds a SAC run (step {latest['step']:,}); "
                             "resume it or choose another --out")
    write_json(path, cfg.to_dict())
    return latest
