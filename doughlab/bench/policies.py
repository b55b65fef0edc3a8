"""``doughlab bench policies``: action-selection latency and training throughput of every policy kind.

Latency: one observation per call (512 observed + 256 goal points + tool pose), point-cloud encoding
included, torch on one CPU thread, median over ``calls`` after warm-up. With action chunks (``chunk`` H
actions predicted per call, the first ``execute`` K of them executed before re-planning) the latency per
executed action is the per-inference latency / K (``latency_ms_per_action``; the targets apply to it);
``cpu_ms_*`` are the same in process CPU time (one thread: the wall time less the waits for a core).
Throughput: training samples/s of the full loss + backward + AdamW step at the paper's batch size (100; the quick
study's is 32), with the PointNet++ grouping stored beside each observation as training does
(``train_samples_per_s``) and recomputed in every batch (``train_samples_per_s_online``), in ``float32`` or with the
loss under bfloat16 autocast (``train_precision``).
Roofline (:mod:`doughlab.bench.roofline`): ``train_gflop_per_sample`` (loss + backward, counted op by op) and
``predict_gflop`` (one call) against ``matmul_peak_gflops`` (a large float32 matmul on the same threads) give
``train_roofline_samples_per_s`` and ``latency_roofline_ms``, the fastest the same arithmetic could run here, and
``train_peak_fraction``, the share of that rate the step reaches (under bfloat16 the training roofline is at
``matmul_peak_gflops_bf16``, a bfloat16 matmul's).
Synthetic clouds (a flattened blob and a disc), so the numbers do not depend on the data layer.
"""

from __future__ import annotations

import platform
import statistics
import time
from typing import Any

import torch

from doughlab.bench.results import write_result  # noqa: F401  (the CLI writes through it)
from doughlab.bench.roofline import count_flops, matmul_peak_gflops
from doughlab.errors import ArgumentRangeError
from doughlab.policies import KINDS, ArrayDataset, build_policy, get_setting
from doughlab.policies.batches import with_groupings
from doughlab.policies.precision import PRECISIONS, autocast
from doughlab.policies.presets import check_kind

TARGET_MS = {"bc": 5.0, "ibc-dfo": 15.0, "ibc-langevin": 50.0, "diffusion": 20.0}
"""Latency targets per executed action (ms, one core): issue 11's for BC and IBC, issue 13's for diffusion; Gaussian
BC has none (``target_ms`` null)."""
TARGET_SAMPLES_PER_S = {"bc": 1500.0, "ibc-dfo": 800.0, "ibc-langevin": 400.0}
"""Training-throughput targets (samples/s at batch 100, stored grouping, one core): issue 11's."""


def synthetic_clouds(n: int, n_points: int = 512, n_goal: int = 256, seed: int = 0, chunk: int = 1) -> ArrayDataset:
    """``n`` dough-like observations (blob, goal disc, tool pose) with random chunks of ``chunk`` actions
    in [−1, 1]³ (flat, ``(n, chunk·3)``)."""
    g = torch.Generator().manual_seed(seed)
    centre = torch.rand(n, 1, 3, generator=g) * torch.tensor([0.4, 0.0, 0.4]) + torch.tensor([0.3, 0.05, 0.3])
    pts = centre + torch.randn(n, n_points, 3, generator=g) * torch.tensor([0.06, 0.02, 0.06])
    ang = torch.rand(n, n_goal, generator=g) * 6.2832
    rad = torch.rand(n, n_goal, generator=g).sqrt() * 0.1
    goal_c = torch.rand(n, 1, 3, generator=g) * torch.tensor([0.4, 0.0, 0.4]) + torch.tensor([0.3, 0.01, 0.3])
    goal = goal_c + torch.stack([rad * ang.cos(), torch.zeros_like(rad), rad * ang.sin()], -1)
    yaw = torch.rand(n, generator=g) * 6.2832
    tool = torch.cat([torch.rand(n, 3, generator=g) * 0.5 + 0.25, torch.zeros(n, 1), (yaw / 2).sin()[:, None],
                      torch.zeros(n, 1), (yaw / 2).cos()[:, None]], -1)
    actions = torch.rand(n, 3 * chunk, generator=g) * 2 - 1
    return ArrayDataset({"points": pts, "goal": goal, "tool": tool}, actions)


def _latency(policy, data: ArrayDataset, calls: int, warmup: int,
             precision: str = "float32") -> tuple[list[float], list[float]]:
    """Wall-clock and process-CPU milliseconds per ``predict`` call in ``precision`` (CPU time leaves out the time
    spent waiting for a core, so it is the better number on a shared machine)."""
    gen = torch.Generator().manual_seed(0)
    obs_np = [{k: v[i:i + 1].numpy() for k, v in data.obs.items()} for i in range(len(data))]
    for i in range(warmup):
        with autocast(precision):
            policy.predict(obs_np[i % len(obs_np)], generator=gen)
    times, cpu = [], []
    for i in range(calls):
        t0, c0 = time.perf_counter(), time.process_time()
        with autocast(precision):
            policy.predict(obs_np[i % len(obs_np)], generator=gen)
        times.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.process_time() - c0) * 1e3)
    return times, cpu


def _flops(policy, data: ArrayDataset, batch_size: int) -> tuple[float, float]:
    """GFLOP of one training sample (loss + backward at ``batch_size``, stored grouping) and of one ``predict``."""
    gen = torch.Generator().manual_seed(0)
    obs, act = data.take(torch.arange(batch_size) % len(data))
    policy.train()

    def step() -> None:
        loss, _ = policy.loss(obs, act, generator=gen)
        loss.backward()

    train = count_flops(step) / batch_size
    policy.zero_grad(set_to_none=True)
    one = {k: v[:1].numpy() for k, v in data.obs.items() if k in ("points", "goal", "tool")}
    predict = count_flops(lambda: policy.predict(one, generator=gen))
    return train / 1e9, predict / 1e9


def _throughput(policy, data: ArrayDataset, batch_size: int, steps: int, precision: str = "float32") -> float:
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-4, foreach=True)  # as doughlab.policies.train
    gen = torch.Generator().manual_seed(0)
    policy.train()

    def one(i: int) -> None:
        idx = torch.arange(i * batch_size, (i + 1) * batch_size) % len(data)
        obs, act = data.take(idx)
        with autocast(precision):
            loss, _ = policy.loss(obs, act, generator=gen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        policy.on_train_step()

    one(0)  # warm-up
    t0 = time.perf_counter()
    for i in range(steps):
        one(i + 1)
    return steps * batch_size / (time.perf_counter() - t0)


def run_policies_bench(preset: str = "quick", encoder: str = "pointnet2", kinds: tuple[str, ...] = KINDS,
                       n_points: int = 512, n_goal: int = 256, calls: int = 50, warmup: int = 5,
                       train_steps: int = 3, batch_size: int = 100, threads: int = 1, chunk: int = 1,
                       execute: int = 1, precision: str = "float32",
                       predict_precision: str = "float32") -> dict[str, Any]:
    """Measure every kind; returns a JSON-ready dict (latencies in ms, throughput in samples/s).

    ``chunk`` H: actions per inference (every kind predicts the flat ``(H·3)`` chunk: the ``single-frame``
    setting with ``chunk=H, execute=K``); ``execute`` K ≤ H: actions executed per inference; ``precision``: of
    the timed training steps (:attr:`doughlab.policies.TrainConfig.precision`); ``predict_precision``: of the timed
    ``predict`` calls (:attr:`doughlab.policies.runner.Execution.precision`).
    """
    if chunk < 1 or not 1 <= execute <= chunk:
        raise ArgumentRangeError(f"need chunk ≥ 1 and 1 ≤ execute ≤ chunk, got chunk={chunk}, execute={execute}")
    if calls < 1 or train_steps < 1 or batch_size < 1 or threads < 1:
        raise ArgumentRangeError(f"calls, train_steps, batch_size and threads must be ≥ 1, got {calls}, {train_steps}, "
                                 f"{batch_size} and {threads}")
    for p in (precision, predict_precision):
        if p not in PRECISIONS:
            raise ArgumentRangeError(f"precision must be one of {list(PRECISIONS)}, got {p!r}")
    for kind in kinds:  # before the seconds of peak measurements
        check_kind(kind)
    setting = get_setting("single-frame", chunk=chunk, execute=execute)
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    data = synthetic_clouds(max(batch_size * (train_steps + 1), 64), n_points, n_goal, chunk=chunk)
    out: dict[str, Any] = {"preset": preset, "encoder": encoder, "n_points": n_points, "n_goal": n_goal,
                           "obs_per_call": 1, "chunk": chunk, "execute": execute, "threads": threads,
                           "train_batch_size": batch_size, "train_precision": precision,
                           "predict_precision": predict_precision,
                           "torch": torch.__version__, "machine": platform.processor() or platform.machine(),
                           "matmul_peak_gflops": matmul_peak_gflops(), "methods": {}}
    peak = out["matmul_peak_gflops"]
    if "bfloat16" in (precision, predict_precision):  # the rooflines of bfloat16 work at a bfloat16 matmul's peak
        out["matmul_peak_gflops_bf16"] = matmul_peak_gflops(dtype=torch.bfloat16)
    for kind in kinds:
        policy = build_policy(kind, data, preset=preset, encoder=encoder, setting=setting)
        ms, cpu = _latency(policy, data, calls, warmup, predict_precision)
        row: dict[str, Any] = {"latency_ms_median": statistics.median(ms), "latency_ms_mean": statistics.fmean(ms),
                               "latency_ms_p90": sorted(ms)[int(0.9 * (len(ms) - 1))],
                               "latency_ms_per_action": statistics.median(ms) / execute,
                               "cpu_ms_median": statistics.median(cpu),
                               "cpu_ms_per_action": statistics.median(cpu) / execute,
                               "target_ms": TARGET_MS.get(kind)}
        if kind == "diffusion":
            row["denoiser"] = policy.denoiser_kind
        row["meets_target"] = None if row["target_ms"] is None else row["latency_ms_per_action"] <= row["target_ms"]
        grouped = with_groupings(policy, data)
        row["train_samples_per_s"] = _throughput(policy, grouped, batch_size, train_steps, precision)
        row["train_target_samples_per_s"] = TARGET_SAMPLES_PER_S.get(kind)
        row["meets_train_target"] = (None if kind not in TARGET_SAMPLES_PER_S
                                     else row["train_samples_per_s"] >= TARGET_SAMPLES_PER_S[kind])
        row["train_samples_per_s_online"] = _throughput(policy, data, batch_size, train_steps, precision)
        row["train_gflop_per_sample"], row["predict_gflop"] = _flops(policy, grouped, batch_size)
        train_peak = out["matmul_peak_gflops_bf16"] if precision == "bfloat16" else peak
        row["train_roofline_samples_per_s"] = train_peak / row["train_gflop_per_sample"]
        row["train_peak_fraction"] = row["train_samples_per_s"] / row["train_roofline_samples_per_s"]
        predict_peak = out["matmul_peak_gflops_bf16"] if predict_precision == "bfloat16" else peak
        row["latency_roofline_ms"] = 1e3 * row["predict_gflop"] / predict_peak / execute
        row["train_batch_size"] = batch_size
        row["parameters"] = sum(p.numel() for p in policy.parameters())
        out["methods"][kind] = row
    return out

