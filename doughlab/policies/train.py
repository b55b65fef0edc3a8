"""Training loop shared by every policy kind. Works with any torch ``Dataset`` of ``(obs, action)`` items, ``obs`` a
vector ``(D,)`` or a point-cloud dict ``{"points": (N,3), "goal": (M,3), "tool": (7,)}`` (or a window of the policy's
setting, ``policies.processing``). A budget in steps or in ``epochs`` (passes over the training set), optionally cut
short at a plateau of the validation metric (``plateau_patience`` evaluations without a ``plateau_min_delta``
improvement, never before ``plateau_after`` of the budget: a closed-loop score can sit at its floor for the first
validations of a model that is still learning); AdamW with a linear warm-up of at most 5 % of the run
(``warmup_fraction``) then cosine decay, seeded, gradient clipping, the paper's N(0, σ) action noise (``noise_std``,
raw action units), optional N(0, σ) jitter of every cloud point (``obs_noise_std``), a validation metric every
``eval_every`` steps (``doughlab train``: closed-loop normalized EMD of rollouts on validation configurations;
default here: MSE of ``predict`` against the held-out actions) keeping ``best/``, ``last/`` every ``ckpt_every``
steps with the optimizer state for resuming, ``Policy.on_train_step()`` after each optimizer step, learning curves in
``train_log.json`` (``history``: training loss per ``log_every`` steps; ``val``: validation metric per evaluation)
and in TensorBoard (``tb/``), and a progress bar.
"""

from __future__ import annotations

import dataclasses
import json
import math
import random
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from doughlab.policies import processing
from doughlab.policies.base import (
    CheckpointError,
    Normalizer,
    Policy,
    load_policy,
    read_checkpoint_meta,
)
from doughlab.policies.batches import (  # noqa: F401  (re-exported: the training API)
    ArrayDataset,
    TrainDataError,
    _item_spec,
    _to_device,
    as_arrays,
    check_dataset,
    dataset_arrays,
    iterate_batches,
    split_dataset,
    val_action_mse,
    with_groupings,
)
from doughlab.policies.precision import PRECISIONS, autocast
from doughlab.policies.presets import make_policy
from doughlab.policies.setting import SETTINGS, Setting


@dataclass
class TrainConfig:
    """Optimisation settings (seed: batch 100; AdamW lr 1e-3 as IBC's Adam 1e-3)."""

    steps: int = 5000
    epochs: float = 0.0  # > 0: the budget is this many passes over the training set (replaces ``steps``)
    batch_size: int = 100
    lr: float = 1e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 0  # 0: warmup_fraction of the run; never more than 5 % of it
    warmup_fraction: float = 0.05
    plateau_patience: int = 0  # stop after this many evaluations without improvement (0: run the budget)
    plateau_min_delta: float = 0.0
    plateau_after: float = 0.5  # no plateau stop before this fraction of the budget has run
    lr_schedule: str = "cosine"  # "cosine" (to min_lr_ratio·lr) | "constant"
    min_lr_ratio: float = 0.05
    grad_clip: float = 1.0  # max gradient norm; <= 0 disables
    noise_std: float = 0.01  # seed: N(0, 0.01) noise on demonstration actions
    # N(0, obs_noise_std) jitter (simulator length units; a cell is dx, 1/40 at quick) of every point of the observed
    # and goal clouds of each training batch, drawn afresh per batch (0: off); cached groupings stay the stored cloud's
    obs_noise_std: float = 0.0
    seed: int = 0
    device: str = "cpu"
    ckpt_every: int = 500
    eval_every: int = 0  # 0: same as ckpt_every
    val_max_samples: int = 256
    log_every: int = 25
    tensorboard: bool = True
    progress: bool = True
    resume: bool = True
    stop_after: int = 0  # stop this invocation after this many steps (0: run to ``steps``); resume later
    # store the PointNet++ groupings (FPS, ball query) of every training observation once, before the first step,
    # instead of recomputing them in every batch (the same indices, so the same numbers; README "Throughput")
    cache_grouping: bool = True
    # "bfloat16": the loss (forward, so also its backward) under torch.autocast(bfloat16) — matrix products in
    # bfloat16 with float32 accumulation; weights, AdamW and the normalizers stay float32 (README "Precision")
    precision: str = "float32"

    def __post_init__(self) -> None:
        if self.steps < 1 and self.epochs <= 0:
            raise TrainDataError(f"the budget must be ≥ 1 step or > 0 epochs (steps {self.steps}, "
                                 f"epochs {self.epochs})")
        f = math.isfinite
        checks = [("batch_size", self.batch_size >= 1, "≥ 1"),
                  ("lr", f(self.lr) and self.lr > 0, "a finite number > 0"),
                  *[(n, f(getattr(self, n)) and getattr(self, n) >= 0, "a finite number ≥ 0")
                    for n in ("epochs", "weight_decay", "noise_std", "obs_noise_std", "plateau_min_delta")],
                  ("grad_clip", f(self.grad_clip), "a finite number (≤ 0 disables it)"),
                  ("min_lr_ratio", 0 <= self.min_lr_ratio <= 1, "in [0, 1]"),
                  *[(n, getattr(self, n) >= low, f"≥ {low}") for n, low in (
                      ("ckpt_every", 1), ("eval_every", 0), ("log_every", 1), ("warmup_steps", 0), ("stop_after", 0),
                      ("val_max_samples", 1))],
                  ("lr_schedule", self.lr_schedule in ("cosine", "constant"), "'cosine' or 'constant'"),
                  ("precision", self.precision in PRECISIONS, f"one of {list(PRECISIONS)}")]
        for name, ok, what in checks:
            if not ok:
                raise TrainDataError(f"{name} must be {what}, got {getattr(self, name)!r}")
        if not 0 <= self.warmup_fraction <= 0.05:
            raise TrainDataError(f"warmup_fraction must be in [0, 0.05], got {self.warmup_fraction}")
        if self.plateau_patience < 0:
            raise TrainDataError(f"plateau_patience must be ≥ 0, got {self.plateau_patience}")
        if not 0 <= self.plateau_after <= 1:
            raise TrainDataError(f"plateau_after must be in [0, 1], got {self.plateau_after}")

    def resolved(self, n_train: int) -> TrainConfig:
        """The config with ``steps`` from ``epochs`` (at ``n_train`` samples) and the warm-up steps fixed."""
        from dataclasses import replace

        steps = self.steps
        if self.epochs > 0:
            per_epoch = max(1, n_train // max(1, min(self.batch_size, n_train)))
            steps = max(1, math.ceil(self.epochs * per_epoch))
        cap = int(0.05 * steps)
        warm = min(self.warmup_steps, cap) if self.warmup_steps > 0 else int(round(self.warmup_fraction * steps))
        return replace(self, steps=steps, epochs=0.0, warmup_steps=min(warm, cap))


def build_policy(kind: str, dataset: Dataset, preset: str = "quick", encoder: str = "pointnet2",
                 config: Any = None, setting: Setting | None = None, **overrides: Any) -> Policy:
    """A fresh policy of ``kind`` whose spec and normalization come from ``dataset`` (whose items are windows
    of ``setting``, default: the config's, else ``single-frame``)."""
    spec, action_dim = _item_spec(dataset, "training")
    if setting is None:
        setting = getattr(config, "setting", None) or SETTINGS["single-frame"]
    if action_dim % setting.chunk:
        raise TrainDataError(f"{action_dim}-d actions are not chunks of {setting.chunk} (setting {setting.name!r})")
    actions, obs = dataset_arrays(dataset)
    if spec.kind == "pointcloud":
        try:
            batch, _ = processing.as_batch(obs, setting, action_dim // setting.chunk, "cpu", spec.tool_dim)
        except processing.WindowError as e:
            raise TrainDataError(f"training dataset: {e}") from e
        obs = processing.stats_view(processing.geometry(batch, setting))
    normalizer = Normalizer.compute(actions, obs, margin=setting.action_margin, chunk=setting.chunk)
    if config is not None:
        config = dataclasses.replace(config, setting=setting) if hasattr(config, "setting") else config
        return make_policy(kind, spec, action_dim, normalizer, config, preset, encoder, **overrides)
    return make_policy(kind, spec, action_dim, normalizer, None, preset, encoder, setting=setting, **overrides)


# ----------------------------------------------------------------------------------------------------
# the loop
# ----------------------------------------------------------------------------------------------------
def _lr_lambda(cfg: TrainConfig) -> Callable[[int], float]:
    def f(step: int) -> float:
        if step < cfg.warmup_steps:
            return (step + 1) / cfg.warmup_steps
        if cfg.lr_schedule == "constant":
            return 1.0
        t = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
        return cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * min(t, 1.0)))
    if cfg.lr_schedule not in ("cosine", "constant"):
        raise ValueError(f"unknown lr_schedule {cfg.lr_schedule!r}; choose 'cosine' or 'constant'")
    return f


def _seed_all(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002  (legacy global RNG, for any code that still uses it)
    torch.manual_seed(seed)


def train(policy: Policy, train_set: Dataset, val_set: Dataset | None, out_dir: str | Path,
          cfg: TrainConfig, val_metric: Callable[[Policy], float] | None = None,
          log_extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """Train ``policy`` in place; returns the log written to ``out_dir/train_log.json``.

    ``val_metric(policy) -> float`` (lower is better; or ``(float, dict)`` with more numbers to log) overrides
    the default validation (action MSE on ``val_set``); with neither, ``best/`` is the last evaluated checkpoint
    and a plateau is judged on the smoothed training loss. If ``cfg.resume`` and
    ``out_dir/last`` holds a training state of the same kind, training continues from it. ``log_extra``
    is merged into the log (e.g. which episodes were held out).
    """
    out = Path(out_dir)
    check_dataset(train_set, policy.spec, policy.action_dim, "training")
    cfg = cfg.resolved(len(train_set))
    if val_set is not None:
        check_dataset(val_set, policy.spec, policy.action_dim, "validation")
    device = torch.device(cfg.device)
    policy.to(device)
    _seed_all(cfg.seed)
    # foreach: the same updates to the bit as the per-tensor loop, ≈ 1 ms faster a step on the CPU
    opt = torch.optim.AdamW(policy.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, foreach=True)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, _lr_lambda(cfg))
    dgen = torch.Generator(device=device).manual_seed(cfg.seed + 1)  # negatives / chains / noise
    log: dict[str, Any] = {"kind": policy.kind, "train_config": asdict(cfg), "n_train": len(train_set),
                           "n_val": len(val_set) if val_set is not None else 0, "history": [], "val": [],
                           "best": None, "setting": policy.setting.to_dict()}
    step, best = 0, math.inf
    state_path = out / "last" / "train_state.pt"
    if cfg.resume and state_path.is_file():
        step, best, log = _resume(policy, opt, sched, dgen, out, log, cfg)
    log.update(log_extra or {})
    out.mkdir(parents=True, exist_ok=True)
    eval_every = cfg.eval_every or cfg.ckpt_every
    if val_metric is None and val_set is not None:
        def val_metric(p: Policy) -> float:
            return val_action_mse(p, val_set, cfg.val_max_samples, cfg.seed)

    writer = None
    if cfg.tensorboard:
        from torch.utils.tensorboard import SummaryWriter
        writer = SummaryWriter(str(out / "tb"))
    bar = None
    if cfg.progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=cfg.steps, initial=step, desc=f"train {policy.kind}", unit="step", dynamic_ncols=True)

    if cfg.cache_grouping:
        t_group = time.perf_counter()
        train_set = with_groupings(policy, train_set)
        log["grouping_seconds"] = time.perf_counter() - t_group
    batches = iterate_batches(train_set, cfg.batch_size, cfg.seed, step)
    t0, seen, ema = time.perf_counter(), 0, None
    stop = min(cfg.steps, step + cfg.stop_after) if cfg.stop_after > 0 else cfg.steps
    stale = int(log.get("stale_evals", 0))
    while step < stop and not log.get("plateau_stop"):
        policy.train()
        obs, action = next(batches)
        obs, action = _to_device(obs, device), torch.as_tensor(action, dtype=torch.float32).to(device)
        if cfg.noise_std > 0:
            action = action + cfg.noise_std * torch.randn(action.shape, generator=dgen, device=device)
        if cfg.obs_noise_std > 0:
            obs = jitter_clouds(obs, cfg.obs_noise_std, dgen)
        with autocast(cfg.precision, device):
            loss, metrics = policy.loss(obs, action, generator=dgen)
        if not torch.isfinite(loss):
            raise FloatingPointError(f"{policy.kind}: non-finite loss at step {step}: {metrics}")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if cfg.grad_clip > 0:
            metrics["grad_norm"] = float(torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.grad_clip))
        opt.step()
        policy.on_train_step()
        sched.step()
        step += 1
        seen += len(action)
        lv = loss.item()
        ema = lv if ema is None else 0.95 * ema + 0.05 * lv
        if step % cfg.log_every == 0 or step == cfg.steps:
            rate = seen / max(time.perf_counter() - t0, 1e-9)
            entry = {"step": step, "loss": lv, "lr": sched.get_last_lr()[0], "samples_per_s": rate, **metrics}
            log["history"].append(entry)
            if writer is not None:
                for k, v in entry.items():
                    if k != "step":
                        writer.add_scalar(f"train/{k}", v, step)
            if bar is not None:
                bar.set_postfix(loss=f"{ema:.4f}", samples_s=f"{rate:.0f}")
        if bar is not None:
            bar.update(1)
        final = step == stop
        if step % eval_every == 0 or final:
            extra: dict[str, Any] = {}
            if val_metric is not None:
                got = val_metric(policy)
                value, extra = (float(got[0]), dict(got[1])) if isinstance(got, tuple) else (float(got), {})
            else:
                value = math.nan
            log["val"].append({"step": step, "metric": value, "train_loss_ema": ema, **extra})
            if writer is not None and val_metric is not None:
                writer.add_scalar("val/metric", value, step)
                for k, v in extra.items():
                    if isinstance(v, int | float):
                        writer.add_scalar(f"val/{k}", v, step)
            judged = value if val_metric is not None else (ema if ema is not None else math.inf)
            improved = judged < log.get("plateau_best", math.inf) - cfg.plateau_min_delta
            if improved:
                log["plateau_best"], stale = judged, 0
            else:
                stale += 1
            log["stale_evals"] = stale
            if (cfg.plateau_patience and stale >= cfg.plateau_patience and not final
                    and step >= cfg.plateau_after * cfg.steps):
                log["plateau_stop"] = {"step": step, "evaluations_without_improvement": stale}
                final = True
            if val_metric is None or value < best or log["best"] is None:
                best = value if val_metric is not None else best
                log["best"] = {"step": step, "metric": value, **extra}
                policy.save(out / "best")
        if step % cfg.ckpt_every == 0 or final:
            _save_last(policy, opt, sched, dgen, step, best, log, out)
    if bar is not None:
        bar.close()
    if writer is not None:
        writer.close()
    elapsed = time.perf_counter() - t0
    log["samples_per_s"] = seen / elapsed if seen else None
    (out / "train_log.json").write_text(json.dumps(log, indent=2))
    return log


def _save_last(policy, opt, sched, dgen, step, best, log, out: Path) -> None:
    policy.save(out / "last")
    state = {"step": step, "best": best, "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
             "dgen": dgen.get_state(), "torch_rng": torch.get_rng_state(),
             "log": json.dumps(log)}
    if hasattr(policy, "train_state"):
        state["policy"] = policy.train_state()
    tmp = out / "last" / "train_state.pt.tmp"
    torch.save(state, tmp)
    tmp.replace(out / "last" / "train_state.pt")
    (out / "train_log.json").write_text(json.dumps(log, indent=2))


def jitter_clouds(obs: Any, std: float, generator: torch.Generator) -> Any:
    """A copy of the batch ``obs`` with N(0, ``std``) noise (simulator length units) added to each coordinate of its
    ``points`` and ``goal`` clouds (any leading shape, e.g. ``(B, k, N, 3)``); the other keys, and a vector
    observation, as given. New tensors: the stored observations the batch was taken from are left as they were."""
    if not isinstance(obs, dict):
        return obs
    return {k: v + std * torch.randn(v.shape, generator=generator, device=v.device, dtype=v.dtype)
            if k in ("points", "goal") else v for k, v in obs.items()}


RESUME_FIELDS = ("batch_size", "lr", "weight_decay", "noise_std", "obs_noise_std", "grad_clip", "precision", "seed")
"""The :class:`TrainConfig` fields a resumed run must share with the run it continues (the budget may change)."""


def _resume(policy, opt, sched, dgen, out: Path, log, cfg: TrainConfig):
    last = out / "last"
    meta = read_checkpoint_meta(last)
    if meta["kind"] != policy.kind:
        raise CheckpointError(f"{out} holds a {meta['kind']!r} training run; cannot resume it as {policy.kind!r} "
                              "(use another --out or delete it)")
    loaded = load_policy(last, kind=policy.kind, map_location=policy.device)
    if not loaded.spec.compatible(policy.spec) or loaded.action_dim != policy.action_dim:
        raise TrainDataError(f"{out}/last was trained on {loaded.spec.describe()} with {loaded.action_dim}-d actions; "
                             f"the data now has {policy.spec.describe()} with {policy.action_dim}-d actions")
    if loaded.normalizer.to_json() != policy.normalizer.to_json():
        raise CheckpointError(f"{last} was trained with other normalization statistics; resume with the policy "
                              f"from load_policy('{last}') (run_training does this)")
    state = torch.load(last / "train_state.pt", map_location="cpu", weights_only=True)
    prev = json.loads(state["log"])
    before, defaults = prev.get("train_config", {}), asdict(TrainConfig())
    changed = [f"{k} {before.get(k, defaults[k])!r} → {getattr(cfg, k)!r}" for k in RESUME_FIELDS
               if before.get(k, defaults[k]) != getattr(cfg, k)]
    if changed:
        raise CheckpointError(f"{out} holds a run trained with other settings ({', '.join(changed)}); resume it with "
                              "its own or use another --out")
    policy.load_state_dict(loaded.state_dict())
    opt.load_state_dict(state["optimizer"])
    sched.load_state_dict(state["scheduler"])
    dgen.set_state(state["dgen"])
    torch.set_rng_state(state["torch_rng"])
    if hasattr(policy, "load_train_state") and "policy" in state:
        policy.load_train_state(state["policy"])
    prev["resumed_at"] = prev.get("resumed_at", []) + [int(state["step"])]
    return int(state["step"]), float(state["best"]), prev
