"""Benchmark of the task presets: episode forward / forward+backward time, and the scripted policy's
flattening at each preset (to check that a coarse preset behaves like ``paper`` qualitatively)."""

from __future__ import annotations

import json
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from doughlab.tasks.configs import load_config
from doughlab.tasks.metric import normalized_emd
from doughlab.tasks.presets import get_preset
from doughlab.tasks.rollout import Rollout
from doughlab.tasks.scripted import scripted_actions


def flattening(x0: np.ndarray, xT: np.ndarray) -> dict[str, float]:
    """Shape statistics of a final state: 95th-percentile height ratio and horizontal spread ratio."""
    def spread(x):
        return float(np.sqrt(((x[:, [0, 2]] - x[:, [0, 2]].mean(0)) ** 2).sum(1).mean()))
    return {"height_ratio": float(np.percentile(xT[:, 1], 95) / np.percentile(x0[:, 1], 95)),
            "spread_ratio": spread(xT) / spread(x0)}


def bench_preset(preset: str, config: str = "train-062", device: str = "cpu",
                 repeats: int = 2) -> dict[str, Any]:
    """Times (best of ``repeats``, one thread) and scripted-policy outcome of one preset."""
    torch.set_num_threads(1)
    p = get_preset(preset)
    cfg = load_config(config)
    r = Rollout(cfg, p, device=device)
    a_np = scripted_actions(cfg, p)
    fwd, fb, fwd_cpu, fb_cpu = [], [], [], []
    for _ in range(repeats):
        a = torch.tensor(a_np, dtype=torch.float32)
        t0, c0 = time.perf_counter(), time.process_time()
        with torch.no_grad():
            out = r.run(a)
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        fwd.append(time.perf_counter() - t0)
        fwd_cpu.append(time.process_time() - c0)
        a = a.clone().requires_grad_(True)
        t0, c0 = time.perf_counter(), time.process_time()
        loss = r.loss(a)
        loss.backward()
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        fb.append(time.perf_counter() - t0)
        fb_cpu.append(time.process_time() - c0)
    x0, xT = out.x[0].cpu().numpy(), out.x[-1].cpu().numpy()
    tgt = r.target.particles.cpu().numpy()
    s = p.summary()
    return {**{k: s[k] for k in ("grid", "cells", "dx", "dt", "substeps", "horizon", "substeps_per_episode",
                                 "episode_time_s")},
            "particles": p.n_particles, "forward_s": min(fwd), "forward_backward_s": min(fb),
            "forward_cpu_s": min(fwd_cpu), "forward_backward_cpu_s": min(fb_cpu),
            "loss_initial": float(out.terms["loss"][0]), "loss_final": float(out.terms["loss"][-1]),
            "loss_ratio": float(out.terms["loss"][-1] / out.terms["loss"][0]),
            "scripted_nemd": normalized_emd(x0, xT, tgt, p.emd_samples, cfg.seed),
            "grad_norm": float(a.grad.norm()), **flattening(x0, xT)}


def compare_flattening(presets: list[str], configs: list[str], device: str = "cpu") -> dict[str, Any]:
    """Scripted policy at each preset on each configuration: normalized EMD, height and spread ratios,
    final/initial loss — the same open-loop roller path (actions rescaled per horizon) at every preset."""
    out: dict[str, Any] = {}
    for name in configs:
        cfg = load_config(name)
        row = {}
        for pn in presets:
            p = get_preset(pn)
            r = Rollout(cfg, p, device=device)
            with torch.no_grad():
                res = r.run(torch.tensor(scripted_actions(cfg, p), dtype=torch.float32))
            x0, xT = res.x[0].cpu().numpy(), res.x[-1].cpu().numpy()
            tgt = r.target.particles.cpu().numpy()
            row[pn] = {"nemd": normalized_emd(x0, xT, tgt, p.emd_samples, cfg.seed),
                       "loss_ratio": float(res.terms["loss"][-1] / res.terms["loss"][0]),
                       **flattening(x0, xT)}
        out[name] = row
    return out


def bench_presets(presets: list[str], config: str = "train-062", device: str = "cpu", repeats: int = 2,
                  out: str | Path | None = None, compare_configs: list[str] | None = None) -> dict[str, Any]:
    """:func:`bench_preset` for each preset (and :func:`compare_flattening` over ``compare_configs``);
    written to ``out`` as JSON when given."""
    result: dict[str, Any] = {
        "config": config, "device": device, "machine": platform.processor() or platform.machine(),
        "torch_threads": 1, "load_average_1min": _loadavg(),
        "presets": {p: bench_preset(p, config, device, repeats) for p in presets}}
    if compare_configs:
        result["flattening"] = compare_flattening(presets, compare_configs, device)
    if out is not None:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(json.dumps(result, indent=1))
    return result


def _loadavg() -> float | None:
    try:
        import os

        return os.getloadavg()[0]
    except (OSError, AttributeError):
        return None
