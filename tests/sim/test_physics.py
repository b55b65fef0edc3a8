"""Physical behaviour of the engine: conservation, rest, plasticity, robustness, determinism."""

import math
from dataclasses import replace

import pytest
import torch

from doughlab.sim import (
    Material,
    MPMSim,
    SimConfig,
    SimConfigError,
    SimState,
    SimulationError,
    ToolSpec,
    rolling_pin_poses,
)
from tests.sim.conftest import block

F64 = dict(dtype="float64")


def hold(sim, pos, quat=(0.0, 0.0, 0.0, 1.0)):
    """Tool poses (S+1,1,1,·) that keep the tool at pos during one env step."""
    S = sim.S
    p = torch.tensor(pos, dtype=sim.torch_dtype).expand(S + 1, 1, 1, 3)
    q = torch.tensor(quat, dtype=sim.torch_dtype).expand(S + 1, 1, 1, 4)
    return p.clone(), q.clone()


def test_mass_is_conserved_exactly_on_the_grid():
    cfg = SimConfig(grid=(16, 12, 16), dx=1 / 16, dt=4e-4, substeps=10, **F64)
    x0 = block((0.3, 0.2, 0.3), (0.6, 0.45, 0.6), 400, dtype=torch.float64)
    sim = MPMSim(cfg, [], 400)
    sim.set_state(SimState.at_rest(x0))
    for _ in range(5):
        sim.step()
        per_substep = sim.workspace.grid.m.sum(dim=1)
        assert torch.allclose(per_substep, torch.full_like(per_substep, 400 * sim.p_mass), rtol=1e-12)


def test_free_fall_momentum():
    """Away from walls, total momentum changes exactly by M·g·t (APIC conserves momentum)."""
    cfg = SimConfig(grid=(16, 24, 16), dx=1 / 16, dt=4e-4, substeps=10, **F64)
    x0 = block((0.4, 1.0, 0.4), (0.6, 1.2, 0.6), 300, dtype=torch.float64)
    sim = MPMSim(cfg, [], 300)
    sim.set_state(SimState.at_rest(x0))
    for _ in range(3):
        sim.step()
    t = 3 * cfg.substeps * cfg.dt
    v_mean = sim.get_state().v.mean(dim=1)[0]
    assert v_mean[1].item() == pytest.approx(-30.0 * t, rel=1e-9)
    assert abs(v_mean[0].item()) < 1e-12 and abs(v_mean[2].item()) < 1e-12
    x_drop = (sim.positions() - x0).mean(dim=1)[0, 1].item()
    # symplectic Euler: drop = g dt² n(n+1)/2 over n substeps
    n = 3 * cfg.substeps
    assert x_drop == pytest.approx(-30.0 * cfg.dt ** 2 * n * (n + 1) / 2, rel=1e-9)


def test_block_at_rest_on_floor_stays_put():
    cfg = SimConfig(grid=(16, 12, 16), dx=1 / 16, dt=4e-4, substeps=20)
    floor = cfg.bound * cfg.dx
    x0 = block((0.35, floor, 0.35), (0.65, floor + 0.12, 0.65), 1500)
    sim = MPMSim(cfg, [], 1500)
    sim.set_state(SimState.at_rest(x0))
    for _ in range(100):  # 2,000 substeps
        sim.step()
    state = sim.get_state()
    drift = (state.x - x0).norm(dim=-1)
    assert torch.isfinite(state.x).all()
    assert drift.max().item() < 0.25 * cfg.dx, drift.max().item()
    assert state.v.norm(dim=-1).max().item() < 0.05


def _press_and_release(yield_stress):
    """Press a slab with a flat box to half its height, lift the box, let it relax.

    Returns heights (initial, pressed, after)."""
    cfg = SimConfig(grid=(24, 12, 24), dx=1 / 24, dt=2e-4, substeps=10,
                    material=Material(yield_stress=yield_stress))
    floor = cfg.bound * cfg.dx
    h0 = 0.12
    x0 = block((0.35, floor, 0.35), (0.65, floor + h0, 0.65), 3000)
    box = ToolSpec("box", (0.2, 0.05, 0.2), friction=0.0)
    sim = MPMSim(cfg, [box], 3000)
    sim.set_state(SimState.at_rest(x0))
    top = floor + h0 + 0.05 + 0.005
    bottom = floor + 0.5 * h0 + 0.05
    steps_down, steps_hold, steps_up, steps_relax = 20, 10, 10, 40
    centre = lambda x: x[0, ((x[0, :, 0] - 0.5).abs() < 0.08) & ((x[0, :, 2] - 0.5).abs() < 0.08), 1]  # noqa: E731
    height = lambda: (centre(sim.positions()).quantile(0.95) - floor).item()  # noqa: E731
    y = top
    for i in range(steps_down + steps_hold + steps_up):
        if i < steps_down:
            y_next = top + (bottom - top) * (i + 1) / steps_down
        elif i < steps_down + steps_hold:
            y_next = bottom
        else:
            y_next = bottom + 0.3 * (i + 1 - steps_down - steps_hold) / steps_up
        S = sim.S
        ys = torch.linspace(y, y_next, S + 1)
        pos = torch.stack([torch.full_like(ys, 0.5), ys, torch.full_like(ys, 0.5)], -1)[:, None, None]
        sim.step(pos, torch.tensor([0.0, 0.0, 0.0, 1.0]).expand(S + 1, 1, 1, 4))
        if i == steps_down + steps_hold - 1:
            pressed = height()
        y = y_next
    p_far, q_far = hold(sim, (0.5, 0.42, 0.5))
    heights = []
    for _ in range(steps_relax):
        sim.step(p_far, q_far)
        heights.append(height())
    return h0, pressed, sum(heights[-10:]) / 10


def test_plastic_dough_stays_flattened_elastic_rebounds():
    h0, pressed, after = _press_and_release(50.0)
    assert pressed < 0.65 * h0
    assert after < 1.05 * pressed + 0.005, (h0, pressed, after)   # permanent set, little rebound
    h0e, pressed_e, after_e = _press_and_release(math.inf)
    assert pressed_e < 0.65 * h0e
    assert after_e > pressed_e + 0.5 * (h0e - pressed_e), (h0e, pressed_e, after_e)  # springs back


def test_no_nan_under_maximal_actions():
    cfg = SimConfig(grid=(20, 10, 20), dx=1 / 20, dt=3e-4, substeps=10)
    floor = cfg.bound * cfg.dx
    n = 600
    x0 = block((0.4, floor, 0.4), (0.6, floor + 0.1, 0.6), n)
    pin = ToolSpec("capsule", (0.03, 0.15, 0.0))
    sim = MPMSim(cfg, [pin], n)
    sim.set_state(SimState.at_rest(x0))
    g = torch.Generator().manual_seed(1)
    center, yaw, roll = torch.tensor([[0.5, floor + 0.16, 0.5]]), torch.zeros(1), torch.zeros(1)
    lo, hi = torch.tensor([0.3, floor + 0.02, 0.3]), torch.tensor([0.7, 0.35, 0.7])
    for _ in range(1000):  # 10,000 substeps
        a = torch.where(torch.rand(1, 1, 3, generator=g) < 0.5, -1.0, 1.0)
        pos, quat, c, y, r = rolling_pin_poses(center, yaw, a, (0.03, 0.2, 0.03), cfg.substeps, 0.03, roll)
        if ((c[-1] < lo) | (c[-1] > hi)).any():  # bounce back into the workspace: reverse the move
            pos, quat, c, y, r = rolling_pin_poses(center, yaw, -a, (0.03, 0.2, 0.03), cfg.substeps, 0.03, roll)
        sim.step(pos[:, :, None], quat[:, :, None])
        center, yaw, roll = c[-1], y[-1], r[-1]
    s = sim.get_state()
    assert torch.isfinite(s.x).all() and torch.isfinite(s.v).all() and torch.isfinite(s.F).all()
    assert (s.x[..., 1] >= 0).all()


def test_same_seed_is_bit_identical():
    cfg = SimConfig(grid=(16, 12, 16), dx=1 / 16, dt=4e-4, substeps=5)
    runs = []
    for _ in range(2):
        x0 = block((0.3, 0.2, 0.3), (0.6, 0.4, 0.6), 500, seed=3)
        sim = MPMSim(cfg, [ToolSpec("sphere", (0.08, 0, 0))], 500)
        sim.set_state(SimState.at_rest(x0))
        for i in range(6):
            sim.step(*hold(sim, (0.5, 0.5 - 0.02 * i, 0.5)))
        runs.append(sim.get_state())
    for a, b in zip((runs[0].x, runs[0].v, runs[0].F), (runs[1].x, runs[1].v, runs[1].F), strict=True):
        assert torch.equal(a, b)


def test_batched_scenes_match_single_scenes():
    cfg = SimConfig(grid=(16, 12, 16), dx=1 / 16, dt=4e-4, substeps=5, **F64)
    xa = block((0.3, 0.2, 0.3), (0.6, 0.4, 0.6), 200, seed=1, dtype=torch.float64)
    xb = block((0.35, 0.2, 0.25), (0.55, 0.35, 0.6), 200, seed=2, dtype=torch.float64)
    tools = [ToolSpec("capsule", (0.04, 0.12, 0.0))]
    poses = [(0.5, 0.42, 0.5), (0.45, 0.36, 0.4)]
    single = []
    for x, p in zip((xa, xb), poses, strict=True):
        sim = MPMSim(cfg, tools, 200)
        sim.set_state(SimState.at_rest(x))
        for _ in range(4):
            sim.step(*hold(sim, p))
        single.append(sim.positions()[0])
    sim = MPMSim(cfg, tools, 200, batch=2)
    sim.set_state(SimState.at_rest(torch.cat([xa, xb])))
    S = sim.S
    pos = torch.tensor(poses, dtype=torch.float64)[None, :, None].expand(S + 1, 2, 1, 3).clone()
    quat = torch.tensor([0.0, 0, 0, 1], dtype=torch.float64).expand(S + 1, 2, 1, 4).clone()
    for _ in range(4):
        sim.step(pos, quat)
    out = sim.positions()
    assert torch.allclose(out[0], single[0], atol=1e-12) and torch.allclose(out[1], single[1], atol=1e-12)
    assert not torch.allclose(out[0], xa[0], atol=1e-4)  # the tools did act


@pytest.mark.parametrize("shape,size", [("capsule", (0.04, 0.1, 0)), ("cylinder", (0.04, 0.1, 0)),
                                        ("box", (0.05, 0.05, 0.05)), ("sphere", (0.06, 0, 0))])
def test_every_tool_shape_pushes_dough_out_of_itself(shape, size):
    cfg = SimConfig(grid=(16, 12, 16), dx=1 / 16, dt=4e-4, substeps=10)
    floor = cfg.bound * cfg.dx
    x0 = block((0.3, floor, 0.3), (0.7, floor + 0.12, 0.7), 1500)
    tool = ToolSpec(shape, size, friction=0.5)
    sim = MPMSim(cfg, [tool], 1500)
    sim.set_state(SimState.at_rest(x0))
    from doughlab.sim import tool_sdf

    y0, y1 = floor + 0.12 + size[0] + 0.01, floor + 0.08
    for i in range(15):
        ys = torch.linspace(y0 + (y1 - y0) * min(i, 10) / 10, y0 + (y1 - y0) * min(i + 1, 10) / 10, sim.S + 1)
        pos = torch.stack([torch.full_like(ys, 0.5), ys, torch.full_like(ys, 0.5)], -1)[:, None, None]
        sim.step(pos, torch.tensor([0.0, 0, 0, 1]).expand(sim.S + 1, 1, 1, 4))
    d = tool_sdf(sim.positions(), pos[-1, :, 0], torch.tensor([[0.0, 0, 0, 1]]), tool)
    assert (d > -0.75 * cfg.dx).float().mean() > 0.99  # nothing deep inside the tool


def test_invalid_parameters_are_rejected_with_a_message():
    with pytest.raises(SimConfigError, match="CFL"):
        MPMSim(SimConfig(grid=(16, 12, 16), dx=1 / 16, dt=5e-3), [], 10)
    with pytest.raises(SimConfigError, match="material.E"):
        MPMSim(SimConfig(material=Material(E=-1.0)), [], 10)
    with pytest.raises(SimConfigError, match="grid"):
        MPMSim(SimConfig(grid=(4, 4, 4)), [], 10)
    sim = MPMSim(SimConfig(grid=(16, 12, 16), dx=1 / 16, dt=4e-4, substeps=5), [ToolSpec()], 10)
    with pytest.raises(SimConfigError, match=r"state.x must have shape \(1, 10, 3\)"):
        sim.set_state(SimState.at_rest(torch.rand(1, 11, 3)))
    sim.set_state(SimState.at_rest(0.3 + 0.2 * torch.rand(1, 10, 3)))
    with pytest.raises(SimConfigError, match="tool poses"):
        sim.step(torch.zeros(3, 1, 1, 3), torch.zeros(3, 1, 1, 4))
    bad = torch.full((6, 1, 1, 3), float("nan"))
    with pytest.raises(SimulationError, match="NaN"):
        sim.step(bad, torch.tensor([0.0, 0, 0, 1]).expand(6, 1, 1, 4))


def test_divergence_and_escape_raise_simulation_error():
    cfg = SimConfig(grid=(16, 12, 16), dx=1 / 16, dt=4e-4, substeps=5)
    sim = MPMSim(cfg, [], 10)
    sim.set_state(SimState.at_rest(block((0.49, 0.49, 0.49), (0.51, 0.51, 0.51), 10)))
    v = torch.zeros(1, 10, 3)
    v[0, 3, 0] = 1e5
    st = sim.get_state()
    sim.set_state(SimState(st.x, v, st.C, st.F))
    with pytest.raises(SimulationError, match=r"particle \d+ of scene 0 left the simulation grid during env step 0"):
        sim.step()
    unstable = SimConfig(grid=(16, 12, 16), dx=1 / 16, dt=2e-2, substeps=5, cfl=1e9)
    sim = MPMSim(unstable, [], 200)
    x = block((0.3, 0.2, 0.3), (0.6, 0.4, 0.6), 200)
    st = SimState.at_rest(x)
    st.F[:] = torch.diag(torch.tensor([1.5, 0.6, 1.2]))
    sim.set_state(st)
    with pytest.raises(SimulationError, match="env step"):
        for _ in range(50):
            sim.step()


@pytest.mark.cuda
def test_cpu_and_cuda_agree():
    import warp as wp

    if wp.get_cuda_device_count() == 0:
        pytest.skip("no CUDA device on this machine: the CPU/CUDA agreement test needs one")
    x0 = block((0.3, 0.2, 0.3), (0.6, 0.4, 0.6), 500)
    out = []
    for device in ("cpu", "cuda:0"):
        cfg = SimConfig(grid=(16, 12, 16), dx=1 / 16, dt=4e-4, substeps=5, device=device)
        sim = MPMSim(cfg, [ToolSpec("capsule", (0.04, 0.12, 0))], 500)
        sim.set_state(SimState.at_rest(x0.to(sim.torch_device)))
        for _ in range(5):
            sim.step(*(t.to(sim.torch_device) for t in hold(sim, (0.5, 0.42, 0.5))))
        out.append(sim.positions().cpu())
    assert torch.allclose(out[0], out[1], atol=1e-4)


def _rolling_episode(svd, steps=8):
    cfg = SimConfig(grid=(20, 12, 20), dx=1 / 20, dt=3e-4, substeps=10, svd=svd)
    floor = cfg.bound * cfg.dx
    x0 = block((0.4, floor, 0.4), (0.6, floor + 0.1, 0.6), 800, seed=4)
    sim = MPMSim(cfg, [ToolSpec("capsule", (0.03, 0.15, 0.0), softness=666.0)], 800)
    sim.set_state(SimState.at_rest(x0))
    actions = torch.tensor([[0.8, 0.2, -1.0]] * steps)[:, None]
    pos, quat, *_ = rolling_pin_poses(torch.tensor([[0.5, floor + 0.12, 0.45]]), torch.zeros(1), actions,
                                      (0.01, 0.05, 0.01), cfg.substeps, 0.03)
    S = cfg.substeps
    for t in range(steps):
        sim.step(pos[t * S:(t + 1) * S + 1, :, None], quat[t * S:(t + 1) * S + 1, :, None])
    return x0, sim.get_state()


@pytest.mark.parametrize("svd", ["jacobi", "jacobi-warm"])
def test_jacobi_svd_episode_matches_warp_svd_in_float32(svd):
    """The fast SVD paths reproduce the builtin one over a rolling episode to float32 rounding."""
    x0, a = _rolling_episode("warp")
    _, b = _rolling_episode(svd)
    assert (a.x - x0).abs().max() > 0.01  # the pin did press the dough
    assert (a.x - b.x).abs().max().item() < 1e-4
    assert (a.F - b.F).abs().max().item() < 1e-3


def test_warm_started_svd_decomposes_every_substep_to_float32_rounding():
    """jacobi-warm's stored SVD reconstructs every substep's trial F as well as cold Jacobi (≈1e-6), and the
    episode stays within float32 rounding of cold Jacobi's."""
    errors, states = {}, {}
    for svd in ("jacobi", "jacobi-warm"):
        cfg = SimConfig(grid=(20, 12, 20), dx=1 / 20, dt=3e-4, substeps=10, svd=svd)
        floor = cfg.bound * cfg.dx
        x0 = block((0.4, floor, 0.4), (0.6, floor + 0.1, 0.6), 800, seed=4)
        sim = MPMSim(cfg, [ToolSpec("capsule", (0.03, 0.15, 0.0), softness=666.0)], 800)
        sim.set_state(SimState.at_rest(x0))
        actions = torch.tensor([[0.8, 0.2, -1.0]] * 8)[:, None]
        pos, quat, *_ = rolling_pin_poses(torch.tensor([[0.5, floor + 0.12, 0.45]]), torch.zeros(1), actions,
                                          (0.01, 0.05, 0.01), cfg.substeps, 0.03)
        S, worst = cfg.substeps, 0.0
        for t in range(8):
            sim.load_tool_poses(pos[t * S:(t + 1) * S + 1, :, None], quat[t * S:(t + 1) * S + 1, :, None])
            sim.run_segment()
            sim.check_segment(t)
            w = sim.workspace  # the segment's slots, before roll_over moves its end state to slot 0
            F_tr = (torch.eye(3) + cfg.dt * w.particles.C[:S]) @ w.particles.F[:S]
            rec = w.stress.U @ torch.diag_embed(w.stress.sigma) @ w.stress.V.transpose(-1, -2)
            worst = max(worst, ((rec - F_tr).abs().amax(dim=(-1, -2)) / F_tr.abs().amax(dim=(-1, -2))).max().item())
            sim.roll_over()
        errors[svd], states[svd] = worst, sim.get_state()
    assert errors["jacobi"] < 3e-6
    assert errors["jacobi-warm"] < 1e-5
    assert (states["jacobi"].x - states["jacobi-warm"].x).abs().max().item() < 2e-5


def test_segment_api_reproduces_step():
    """load_tool_poses → run_segment → check_segment → roll_over is step(); segment_end is slot S."""
    cfg = SimConfig(grid=(16, 12, 16), dx=1 / 16, dt=4e-4, substeps=5)
    x0 = block((0.3, 0.2, 0.3), (0.6, 0.4, 0.6), 300, seed=2)
    sims = [MPMSim(cfg, [ToolSpec("sphere", (0.08, 0, 0))], 300) for _ in range(2)]
    for sim in sims:
        sim.set_state(SimState.at_rest(x0))
    for i in range(3):
        p, q = hold(sims[0], (0.5, 0.45 - 0.02 * i, 0.5))
        sims[0].step(p, q)
        sims[1].load_tool_poses(p, q)
        sims[1].run_segment()
        sims[1].check_segment(i)
        end = sims[1].segment_end()
        sims[1].roll_over()
        assert torch.equal(end.x, sims[1].get_state().x)
    assert torch.equal(sims[0].get_state().x, sims[1].get_state().x)
    assert torch.equal(sims[0].get_state().F, sims[1].get_state().F)
    assert sims[0].workspace.particles.x.shape == (cfg.substeps + 1, 300, 3)


def test_unknown_svd_method_is_rejected():
    with pytest.raises(SimConfigError, match="svd must be"):
        MPMSim(SimConfig(grid=(16, 12, 16), dx=1 / 16, dt=4e-4, svd="qr"), [], 10)


def test_hand_adjoints_keep_no_adjoint_buffers_for_the_stored_svd():
    """With the hand-written adjoints the SVD's adjoints are empty (they are never read) and the grid's have one slot;
    Warp's need them all."""
    cfg = SimConfig(grid=(16, 12, 16), dx=1 / 16, dt=4e-4, substeps=5)
    hand = MPMSim(cfg, [ToolSpec("sphere", (0.08, 0, 0))], 300)
    auto = MPMSim(replace(cfg, adjoint="auto"), [ToolSpec("sphere", (0.08, 0, 0))], 300)
    for name in ("U", "sigma", "V"):
        assert getattr(hand.adjoint.stress, name).numel() == 0
        assert getattr(auto.adjoint.stress, name).shape == getattr(auto.workspace.stress, name).shape
    assert hand.adjoint.stress.affine.shape == hand.workspace.stress.affine.shape
    for name in ("mv", "m", "v"):  # the grid's adjoints: one slot, reused by every substep
        assert getattr(hand.adjoint.grid, name).shape == (1, *getattr(hand.workspace.grid, name).shape[1:])
        assert getattr(auto.adjoint.grid, name).shape == getattr(auto.workspace.grid, name).shape
    svd_bytes = sum(getattr(auto.workspace.stress, n).numel() * 4 for n in ("U", "sigma", "V"))
    grid_bytes = sum(getattr(auto.workspace.grid, n).numel() * 4 * (cfg.substeps - 1) // cfg.substeps
                     for n in ("mv", "m", "v"))
    assert auto.memory_bytes() - hand.memory_bytes() == svd_bytes + grid_bytes


def test_the_cli_and_the_task_presets_import_without_the_metric_or_the_env():
    """``doughlab.tasks`` loads its submodules on first use: the CLI starts without POT, SciPy or torch."""
    import subprocess
    import sys

    code = ("import sys, doughlab.cli.main, doughlab.tasks.presets; "
            "print(sorted(m for m in ('ot', 'scipy', 'torch', 'doughlab.tasks.env') if m in sys.modules)); "
            "from doughlab.tasks import normalized_emd, ENV_ID; import gymnasium as gym; "
            "print(ENV_ID in gym.registry, 'ot' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split("\n")
    assert out[0] == "[]"
    assert out[1] == "True True"
