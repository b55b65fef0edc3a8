"""`doughlab bench sim`: forward speed, gradient cost and gradient memory of the MPM engine.

The scene is a block of dough on the floor under a rolling pin that rolls and presses (the dough
task's regime). Forward speed counts substeps of ``MPMSim.step``; the gradient is a whole episode of
``substeps`` substeps through :func:`doughlab.sim.simulate` with checkpoints every
``segment`` substeps, and ``grad_over_forward`` = (forward + backward time) / forward time.
The ``cpu_*`` fields are the same figures in CPU seconds of the benchmark's thread (Warp runs CPU
kernels in the calling thread), which other processes' load inflates far less than wall time;
``load_avg_1min`` is the machine's load while it ran. ``p2g_ms`` (of which ``stress_ms``: the return
mapping and stress), ``grid_ms``, ``g2p_ms`` and ``clear_ms`` split a forward substep by phase (each kernel
launch timed on its own, CPU time, in a separate pass); ``other_ms`` is the rest of a substep's CPU time
(Python, launch overhead, the per-step checks); ``adj_p2g_ms``, ``adj_grid_ms``, ``adj_g2p_ms`` (sum
``adjoint_ms``) the same for the adjoint kernels. :func:`compare_variants` runs the benchmark for both SVD
methods or both adjoints (hand-written, Warp's), interleaved.
"""

from __future__ import annotations

import os
import platform
import threading
import time
from dataclasses import asdict, dataclass

import torch

from doughlab.bench.results import write_result  # noqa: F401  (the CLI writes through it)
from doughlab.sim import MPMSim, SimConfig, SimConfigError, SimState, ToolSpec, rolling_pin_poses, simulate


@dataclass
class SimBenchResult:
    n_particles: int
    grid: list[int]
    batch: int
    device: str
    dtype: str
    svd: str
    adjoint: str
    keep_segments: bool
    substeps: int
    segment: int
    repeats: int
    substeps_per_s: float
    particle_substeps_per_s: float
    forward_episode_s: float
    grad_episode_s: float
    grad_over_forward: float
    cpu_substeps_per_s: float
    cpu_forward_episode_s: float
    cpu_grad_episode_s: float
    cpu_grad_over_forward: float
    load_avg_1min: float
    p2g_ms: float
    stress_ms: float
    grid_ms: float
    g2p_ms: float
    clear_ms: float
    other_ms: float
    adjoint_ms: float
    adj_p2g_ms: float
    adj_grid_ms: float
    adj_g2p_ms: float
    peak_rss_mb: float
    grad_rss_increase_mb: float
    workspace_mb: float
    machine: str


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


class _PeakRSS:
    """Samples the process's resident memory every 2 ms while active."""

    def __enter__(self):
        self.peak, self._stop = _rss_mb(), False
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()
        return self

    def _run(self):
        while not self._stop:
            self.peak = max(self.peak, _rss_mb())
            time.sleep(0.002)

    def __exit__(self, *exc):
        self._stop = True
        self._t.join()


def _scene(n: int, grid: tuple[int, int, int], batch: int, device: str | None, dtype: str, segment: int,
           svd: str = "jacobi-warm", adjoint: str = "hand"):
    nx, ny, nz = grid
    dx = 1.0 / max(grid)
    wave = 74.5  # PL material
    cfg = SimConfig(grid=grid, dx=dx, dt=min(2e-4, 0.45 * dx / wave), substeps=segment, device=device, dtype=dtype,
                    svd=svd, adjoint=adjoint)
    sim = MPMSim(cfg, [ToolSpec("capsule", (0.03, 0.15, 0.0), softness=666.0)], n, batch=batch)
    g = torch.Generator().manual_seed(0)
    floor = cfg.bound * dx
    lo = torch.tensor([0.5 * nx * dx - 0.15, floor, 0.5 * nz * dx - 0.15])
    ext = torch.tensor([0.3, min(0.12, (ny - 2 * cfg.bound - 4) * dx), 0.3])
    x0 = (lo + ext * torch.rand(batch, n, 3, generator=g)).to(sim.torch_dtype).to(sim.torch_device)
    centre = torch.tensor([[0.5 * nx * dx, floor + ext[1].item() + 0.035, 0.5 * nz * dx - 0.1]] * batch)
    return sim, SimState.at_rest(x0), centre.to(sim.torch_dtype).to(sim.torch_device)


def _poses(sim: MPMSim, centre: torch.Tensor, steps: int, requires_grad: bool = False):
    a = torch.tensor([0.6, 0.1, -0.8], dtype=sim.torch_dtype, device=sim.torch_device)
    actions = a.expand(steps, sim.B, 3).clone().requires_grad_(requires_grad)
    pos, quat, *_ = rolling_pin_poses(centre, torch.zeros(sim.B, dtype=sim.torch_dtype, device=sim.torch_device),
                                      actions, (0.01, 0.02, 0.002), sim.S, 0.03)
    return actions, pos[:, :, None], quat[:, :, None]


def run_sim_bench(particles: int = 5000, grid: tuple[int, int, int] = (32, 32, 32), substeps: int = 500,
                  segment: int = 20, batch: int = 1, device: str | None = "cpu", dtype: str = "float32",
                  repeats: int = 3, svd: str = "jacobi-warm", adjoint: str = "hand",
                  keep_segments: bool = False) -> SimBenchResult:
    """Measure the engine; see the module docstring. Pins torch to one thread (one core); the episode times are
    the best of ``repeats`` alternating forward and gradient episodes. ``keep_segments``: the gradient keeps every
    segment's workspace instead of re-running it (``simulate``'s memory for speed; off: bounded memory)."""
    if segment < 1 or substeps < segment or substeps % segment:
        raise SimConfigError(f"substeps must be a positive multiple of segment, got substeps={substeps}, "
                             f"segment={segment}")
    torch.set_num_threads(1)
    steps = substeps // segment
    sim, state0, centre = _scene(particles, grid, batch, device, dtype, segment, svd, adjoint)
    _, pos, quat = _poses(sim, centre, steps)
    sim.set_state(state0)
    sim.step(pos[:segment + 1], quat[:segment + 1])  # compile / load kernels
    sim.set_state(state0)
    phases: dict[str, float] = {}
    adj_phases: dict[str, float] = {}
    for t in range(steps):  # the forward pass once, each launch (and each adjoint launch) timed on its own
        sim.load_tool_poses(pos[t * segment:(t + 1) * segment + 1], quat[t * segment:(t + 1) * segment + 1])
        sim.run_segment(timings=phases)
        sim.check_segment(t)
        end = sim.segment_end()
        sim.backward_segment(SimState(*(torch.ones_like(getattr(end, n)) for n in ("x", "v", "C", "F"))),
                             timings=adj_phases)
        sim.roll_over()
    load_before = os.getloadavg()[0]
    rss_before = _rss_mb()
    best_fwd = best_fwd_cpu = best_grad = best_grad_cpu = float("inf")
    with _PeakRSS() as peak:
        for _ in range(repeats):  # forward and gradient episodes alternate, so a slow spell slows both
            sim.set_state(state0)
            t0, c0 = time.perf_counter(), time.thread_time()
            for t in range(steps):
                sim.step(pos[t * segment:(t + 1) * segment + 1], quat[t * segment:(t + 1) * segment + 1])
            best_fwd = min(best_fwd, time.perf_counter() - t0)
            best_fwd_cpu = min(best_fwd_cpu, time.thread_time() - c0)
            actions, grad_pos, grad_quat = _poses(sim, centre, steps, requires_grad=True)
            t0, c0 = time.perf_counter(), time.thread_time()
            xs = simulate(sim, state0, grad_pos, grad_quat, keep_segments=keep_segments)
            (xs[-1, ..., 1].mean() + xs[1:, ..., 0].var()).backward()
            best_grad = min(best_grad, time.perf_counter() - t0)
            best_grad_cpu = min(best_grad_cpu, time.thread_time() - c0)
            assert torch.isfinite(actions.grad).all()
    total = steps * segment
    ms = {k: 1e3 * v / total for k, v in phases.items()}
    adj_ms = {k: 1e3 * v / total for k, v in adj_phases.items()}
    return SimBenchResult(
        n_particles=particles, grid=list(grid), batch=batch, device=sim.device, dtype=dtype, svd=svd, adjoint=adjoint,
        keep_segments=keep_segments, substeps=total, segment=segment, repeats=repeats,
        p2g_ms=ms["stress"] + ms["p2g"], stress_ms=ms["stress"],
        grid_ms=ms["grid"], g2p_ms=ms["g2p"], clear_ms=ms["clear"], adjoint_ms=sum(adj_ms.values()),
        adj_p2g_ms=adj_ms["stress"] + adj_ms["p2g"], adj_grid_ms=adj_ms["grid"], adj_g2p_ms=adj_ms["g2p"],
        other_ms=1e3 * best_fwd_cpu / total - sum(ms.values()), substeps_per_s=total / best_fwd,
        particle_substeps_per_s=total * particles * batch / best_fwd,
        forward_episode_s=best_fwd, grad_episode_s=best_grad, grad_over_forward=best_grad / best_fwd,
        cpu_substeps_per_s=total / best_fwd_cpu, cpu_forward_episode_s=best_fwd_cpu, cpu_grad_episode_s=best_grad_cpu,
        cpu_grad_over_forward=best_grad_cpu / best_fwd_cpu, load_avg_1min=max(load_before, os.getloadavg()[0]),
        peak_rss_mb=peak.peak, grad_rss_increase_mb=peak.peak - rss_before,
        workspace_mb=sim.memory_bytes() / 2**20, machine=f"{platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} cores")


COMPARISONS = {"svd": ("svd", "warp", "jacobi"), "warm": ("svd", "jacobi", "jacobi-warm"),
               "adjoint": ("adjoint", "auto", "hand")}
"""What ``bench sim --compare-…`` can set side by side: comparison → (``run_sim_bench`` field, baseline, candidate)."""


def compare_variants(option: str, particles: int = 5000, grid: tuple[int, int, int] = (32, 32, 32),
                     substeps: int = 500, segment: int = 20, batch: int = 1, device: str | None = "cpu",
                     dtype: str = "float32", rounds: int = 2) -> dict:
    """Both values of the comparison ``option`` (:data:`COMPARISONS`), interleaved (baseline, candidate,
    baseline, …), each keeping its best round.

    Returns ``{baseline: {...}, candidate: {...}, "speedup_forward": …, "speedup_grad": …}`` (baseline time /
    candidate time); ``peak_rss_mb`` is the process's peak so far, so it never decreases from one entry to the next.
    """
    field, baseline, candidate = COMPARISONS[option]
    best: dict[str, SimBenchResult] = {}
    best_grad: dict[str, float] = {}
    best_grad_cpu: dict[str, float] = {}
    for _ in range(rounds):
        for value in (baseline, candidate):
            r = run_sim_bench(particles, grid, substeps, segment, batch, device, dtype, repeats=1, **{field: value})
            if value not in best or r.forward_episode_s < best[value].forward_episode_s:
                best[value] = r
            best_grad[value] = min(best_grad.get(value, float("inf")), r.grad_episode_s)
            best_grad_cpu[value] = min(best_grad_cpu.get(value, float("inf")), r.cpu_grad_episode_s)
    for value, r in best.items():
        r.grad_episode_s = best_grad[value]
        r.grad_over_forward = r.grad_episode_s / r.forward_episode_s
        r.cpu_grad_episode_s = best_grad_cpu[value]
        r.cpu_grad_over_forward = r.cpu_grad_episode_s / r.cpu_forward_episode_s
    out = {value: asdict(r) for value, r in best.items()}
    b, c = best[baseline], best[candidate]
    out["speedup_forward"] = b.forward_episode_s / c.forward_episode_s
    out["speedup_grad"] = b.grad_episode_s / c.grad_episode_s
    out["cpu_speedup_forward"] = b.cpu_forward_episode_s / c.cpu_forward_episode_s
    out["cpu_speedup_grad"] = b.cpu_grad_episode_s / c.cpu_grad_episode_s
    return out


def compare_svd(*args, **kwargs) -> dict:
    """:func:`compare_variants` of the SVD methods (``warp`` baseline, ``jacobi``)."""
    return compare_variants("svd", *args, **kwargs)
