"""Toy studies: train every policy kind on the same toy data, measure, plot.

``run_study(task)`` trains ``bc``, ``bc-gaussian``, ``ibc-dfo``, ``ibc-langevin`` and ``diffusion`` on one
:func:`doughlab.toy.tasks.make_task` instance with :class:`ToySettings` (same data, same optimiser, the
same widths for the explicit head, the energy MLP and the diffusion MLP) and returns ``{method: metrics}`` (see
``tasks.evaluate_predictions``) plus the predictions for :func:`plot_study`.
"""

from __future__ import annotations

import dataclasses
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from doughlab import io
from doughlab.policies import (
    KINDS,
    ArrayDataset,
    EnergyConfig,
    LangevinConfig,
    Policy,
    TrainConfig,
    build_policy,
    default_config,
    train,
)
from doughlab.policies.diffusion import DiffusionConfig
from doughlab.policies.samplers import DFOConfig
from doughlab.toy.tasks import ToyData, evaluate_predictions, make_task


@dataclass
class ToySettings:
    """Training/model settings shared by all methods of a toy study (CPU-sized defaults).

    ``hidden`` is used for the explicit BC head, the energy MLP and the diffusion MLP denoiser.
    """

    steps: int = 2000
    batch_size: int = 50
    lr: float = 1e-3
    hidden: tuple[int, ...] = (128, 128, 128)
    dfo_negatives: int = 64
    dfo_samples: int = 1024
    dfo_iters: int = 3
    langevin_negatives: int = 32
    langevin_steps: int = 20
    langevin_chains: int = 64
    langevin_noise: str = "paper"
    # DDIM steps at inference: 20, the network evaluations per sample of Langevin's 20 steps (10 left 5 % of the
    # multimodal samples between the modes; bench/results/toy/diffusion_sweep.json, README "Diffusion policy")
    diffusion_steps: int = 20
    # chunks drawn per test input; N > 1 returns their kernel-density mode (DiffusionConfig.samples)
    diffusion_samples: int = 1
    # DDIM timestep spacing (DiffusionConfig.timestep_spacing; "leading" and "linspace" end at t = 0)
    diffusion_spacing: str = "trailing"
    # the same trained diffusion weights also predict with the mode of N draws for each N here (rows
    # ``diffusion@mode<N>``): one training, several samplers
    diffusion_modes: tuple[int, ...] = ()
    # mean-shift iterations from the mode (DiffusionConfig.mean_shift_steps): with > 0, also a row
    # ``diffusion@meanshift<N>`` per N of ``diffusion_modes``, and the base row when diffusion_samples > 1
    diffusion_mean_shift: int = 0
    diffusion_mean_shift_bandwidth: float = 0.03
    # noised copies of each training sample per step (DiffusionConfig.noise_draws; 1: Chi et al.)
    diffusion_noise_draws: int = 1
    n_train: int | None = None
    n_test: int | None = None
    dim: int = 2
    seed: int = 0
    methods: tuple[str, ...] = KINDS
    overrides: dict[str, dict[str, Any]] = field(default_factory=dict)  # kind → config field overrides

    def __post_init__(self) -> None:
        # refused on construction, not after the methods before diffusion have trained; the diffusion sampler's
        # settings are checked by DiffusionConfig itself (ValueError naming the field)
        unknown = [m for m in self.methods if m not in KINDS]
        if unknown:
            raise ValueError(f"unknown toy method(s) {unknown}; choose from {list(KINDS)}")
        DiffusionConfig(**self.diffusion_fields())

    def diffusion_fields(self) -> dict[str, Any]:
        """The :class:`DiffusionConfig` fields these settings set (the MLP widths apart)."""
        return dict(inference_steps=self.diffusion_steps, samples=self.diffusion_samples,
                    timestep_spacing=self.diffusion_spacing, noise_draws=self.diffusion_noise_draws,
                    mean_shift_steps=self.diffusion_mean_shift,
                    mean_shift_bandwidth=self.diffusion_mean_shift_bandwidth)


def toy_policy(kind: str, data: ToyData, s: ToySettings) -> Policy:
    """A fresh policy of ``kind`` for the toy data under settings ``s``."""
    ds = ArrayDataset(data.train_obs, data.train_actions)
    cfg = default_config(kind, "quick")
    if kind in ("bc", "bc-gaussian"):
        cfg = dataclasses.replace(cfg, hidden=s.hidden)
    elif kind == "ibc-dfo":
        cfg = dataclasses.replace(cfg, energy=EnergyConfig(s.hidden), n_negatives=s.dfo_negatives,
                                  dfo=DFOConfig(n_samples=s.dfo_samples, n_iters=s.dfo_iters))
    elif kind == "diffusion":
        cfg = dataclasses.replace(cfg, hidden=s.hidden, **s.diffusion_fields())
    else:
        cfg = dataclasses.replace(cfg, energy=EnergyConfig(s.hidden), n_negatives=s.langevin_negatives,
                                  inference_samples=s.langevin_chains,
                                  langevin=LangevinConfig(n_steps=s.langevin_steps, noise_mode=s.langevin_noise))
    if kind in s.overrides:
        cfg = dataclasses.replace(cfg, **s.overrides[kind])
    return build_policy(kind, ds, config=cfg)


def fit_toy_policy(kind: str, data: ToyData, s: ToySettings, out_dir: str | Path | None = None) -> tuple[Policy, dict]:
    """Train one method on ``data``; returns the final policy and its training log."""
    torch.manual_seed(s.seed)  # the initial weights
    policy = toy_policy(kind, data, s)
    tcfg = TrainConfig(steps=s.steps, batch_size=s.batch_size, lr=s.lr, noise_std=0.0, seed=s.seed,
                       ckpt_every=s.steps, warmup_steps=min(100, s.steps // 10), log_every=max(1, s.steps // 20),
                       tensorboard=False, progress=False, resume=False)
    ds = ArrayDataset(data.train_obs, data.train_actions)
    with tempfile.TemporaryDirectory() as tmp:
        log = train(policy, ds, None, out_dir or tmp, tcfg)
    return policy, log


def run_study(task: str, settings: ToySettings | None = None, out_dir: str | Path | None = None) -> dict[str, Any]:
    """Train every method in ``settings.methods`` on toy task ``task``.

    Returns ``{"task", "settings", "results": {method: metrics}, "predictions": {method: (n_test, A)}}``;
    metrics hold ``test_mse`` (error to the nearest valid action), ``near_discontinuity_mse`` (step,
    particle), ``mode_hit_rate``, ``train_seconds``, ``predict_seconds`` (all test inputs at once); with
    ``settings.diffusion_modes`` also a ``diffusion@mode<N>`` entry per N (the same weights, the mode of N draws),
    and with ``settings.diffusion_mean_shift`` a ``diffusion@meanshift<N>`` entry (the mode refined by mean shift).
    """
    s = settings or ToySettings()
    data = make_task(task, s.n_train, s.n_test, s.seed, s.dim)
    results, preds = {}, {}
    for kind in s.methods:
        t0 = time.perf_counter()
        policy, log = fit_toy_policy(kind, data, s, None if out_dir is None else Path(out_dir) / kind)
        seconds = time.perf_counter() - t0
        variants = [(kind, policy.config)]
        if kind == "diffusion":
            variants += [(f"diffusion@mode{n}", dataclasses.replace(policy.config, samples=n, mean_shift_steps=0))
                         for n in s.diffusion_modes]
            if s.diffusion_mean_shift:
                variants += [(f"diffusion@meanshift{n}", dataclasses.replace(policy.config, samples=n))
                             for n in s.diffusion_modes]
        for name, cfg in variants:
            policy.config = cfg
            t1 = time.perf_counter()
            pred = policy.predict(data.test_obs, generator=torch.Generator().manual_seed(s.seed))
            metrics = evaluate_predictions(data, pred)
            metrics["train_seconds"] = seconds
            metrics["predict_seconds"] = time.perf_counter() - t1
            metrics["final_loss"] = log["history"][-1]["loss"]
            results[name] = metrics
            preds[name] = pred
    return {"task": task, "settings": dataclasses.asdict(s), "results": results, "predictions": preds,
            "data": data}


def write_json(study: dict[str, Any], path: str | Path) -> dict[str, Any]:
    """Write ``{method: metrics}`` plus ``_meta`` (task, settings) as JSON; returns what was written."""
    doc: dict[str, Any] = dict(study["results"])
    doc["_meta"] = {"task": study["task"], "settings": study["settings"]}
    io.write_json(path, doc, indent=2)
    return doc


def plot_study(study: dict[str, Any], path: str | Path) -> None:
    """Plot the fitted functions (1-D tasks: training data + each method's predictions; particle task:
    each method's error map over the particle position for one fixed pair of goals)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data: ToyData = study["data"]
    methods = list(study["results"])
    if study["task"] in ("step", "multimodal"):
        fig, axes = plt.subplots(1, len(methods), figsize=(3.6 * len(methods), 3.2), sharey=True, squeeze=False)
        x = data.test_obs[:, 0]
        for ax, m in zip(axes[0], methods, strict=True):
            ax.scatter(data.train_obs[:, 0], data.train_actions[:, 0], s=4, c="0.7", label="train")
            ax.plot(x, study["predictions"][m][:, 0], ".", ms=2, c="C3", label="prediction")
            r = study["results"][m]
            extra = (f"near-disc MSE {r['near_discontinuity_mse']:.2e}" if "near_discontinuity_mse" in r
                     else f"mode hits {r['mode_hit_rate']:.2f}")
            ax.set_title(f"{m}\nMSE {r['test_mse']:.2e}, {extra}", fontsize=9)
            ax.set_xlabel("observation")
        axes[0][0].set_ylabel("action")
        axes[0][0].legend(fontsize=7, loc="best")
    else:
        fig = _plot_particle(study, methods, plt)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_particle(study: dict[str, Any], methods: list[str], plt):
    """Squared error of each test prediction against its distance to the switching (bisector) plane."""
    data: ToyData = study["data"]
    fig, axes = plt.subplots(1, len(methods), figsize=(3.4 * len(methods), 3.2), sharey=True, squeeze=False)
    for ax, m in zip(axes[0], methods, strict=True):
        err = (study["predictions"][m] - data.modes[:, 0]).square().mean(-1).clamp_min(1e-8)
        ax.scatter(data.disc_dist, err, s=3, c="C0")
        ax.axvline(data.near_threshold, c="0.5", ls="--", lw=0.8)
        ax.set_yscale("log")
        r = study["results"][m]
        ax.set_title(f"{m}\nMSE {r['test_mse']:.2e}, near {r['near_discontinuity_mse']:.2e}", fontsize=9)
        ax.set_xlabel("distance to the switching plane")
    axes[0][0].set_ylabel("squared error (nearest goal)")
    return fig
