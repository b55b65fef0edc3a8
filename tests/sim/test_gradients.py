"""Reverse-mode gradients of the checkpointed episode against central finite differences."""

from dataclasses import replace

import pytest
import torch

from doughlab.sim import MPMSim, SimConfig, SimState, ToolSpec, rolling_pin_poses, simulate
from tests.sim.conftest import block

N, T = 150, 4
CFG = SimConfig(grid=(16, 12, 16), dx=1 / 16, dt=4e-4, substeps=5, dtype="float64")
PIN = ToolSpec("capsule", (0.05, 0.15, 0.0), softness=666.0)
X0 = block((0.4, 0.19, 0.4), (0.6, 0.4, 0.6), N, dtype=torch.float64)
WEIGHTS = torch.linspace(0, 1, N, dtype=torch.float64)


def episode_loss(sim, actions, x0):
    pos, quat, *_ = rolling_pin_poses(torch.tensor([[0.5, 0.5, 0.5]], dtype=torch.float64),
                                      torch.zeros(1, dtype=torch.float64), actions, (0.05, 0.1, 0.06),
                                      sim.S, radius=0.05)
    xs = simulate(sim, SimState.at_rest(x0), pos[:, :, None], quat[:, :, None])
    return (xs[1:, 0, :, 1] * WEIGHTS).sum() + (xs[-1, 0, :, 0] ** 2).sum()


@pytest.mark.parametrize("svd,adjoint", [("jacobi-warm", "hand"), ("jacobi", "hand"), ("warp", "hand"),
                                         ("jacobi-warm", "auto"), ("jacobi", "auto")])
def test_gradient_matches_finite_differences(svd, adjoint):
    sim = MPMSim(replace(CFG, svd=svd, adjoint=adjoint), [PIN], N)
    actions = torch.tensor([[0.5, 0.2, -1.0]] * T, dtype=torch.float64)[:, None].requires_grad_(True)
    x0 = X0.clone().requires_grad_(True)
    episode_loss(sim, actions, x0).backward()
    eps = 1e-6
    for t, j in [(0, 2), (1, 0), (3, 1), (2, 2)]:
        ap, am = actions.detach().clone(), actions.detach().clone()
        ap[t, 0, j] += eps
        am[t, 0, j] -= eps
        fd = (episode_loss(sim, ap, X0) - episode_loss(sim, am, X0)).item() / (2 * eps)
        assert abs(actions.grad[t, 0, j].item() - fd) <= 1e-5 * max(1.0, abs(fd)), (t, j)
    for p, j in [(0, 0), (5, 1), (17, 2), (99, 1)]:
        xp, xm = X0.clone(), X0.clone()
        xp[0, p, j] += eps
        xm[0, p, j] -= eps
        fd = (episode_loss(sim, actions.detach(), xp) - episode_loss(sim, actions.detach(), xm)).item() / (2 * eps)
        assert abs(x0.grad[0, p, j].item() - fd) <= 1e-5 * max(1.0, abs(fd)), (p, j)
    # the pin actually touches the dough: the vertical action matters
    assert actions.grad[:, 0, 2].abs().max() > 1e-3


@pytest.mark.parametrize("dtype,rtol", [("float64", 1e-10), ("float32", 1e-4)])
def test_hand_written_adjoints_equal_warps_generated_ones(dtype, rtol):
    """The hand-written P2G/G2P adjoints give Warp's autodiff gradients, w.r.t. actions and every particle."""
    tdt = torch.float64 if dtype == "float64" else torch.float32
    grads = {}
    for adjoint in ("hand", "auto"):
        sim = MPMSim(replace(CFG, dtype=dtype, adjoint=adjoint), [PIN], N)
        actions = torch.tensor([[0.5, 0.2, -1.0], [-0.7, 0.4, -0.6]] * 2, dtype=tdt)[:, None].requires_grad_(True)
        x0 = X0.to(tdt).clone().requires_grad_(True)
        pos, quat, *_ = rolling_pin_poses(torch.tensor([[0.5, 0.5, 0.5]], dtype=tdt), torch.zeros(1, dtype=tdt),
                                          actions, (0.05, 0.1, 0.06), sim.S, radius=0.05)
        xs = simulate(sim, SimState.at_rest(x0), pos[:, :, None], quat[:, :, None])
        ((xs[1:, 0, :, 1] * WEIGHTS.to(tdt)).sum() + (xs[-1, 0, :, 0] ** 2).sum()).backward()
        grads[adjoint] = (actions.grad.clone(), x0.grad.clone())
    for hand, auto in zip(grads["hand"], grads["auto"], strict=True):
        scale = auto.abs().max()
        assert scale > 0
        assert (hand - auto).abs().max() <= rtol * scale


TOOLS = {"cylinder": [ToolSpec("cylinder", (0.05, 0.12, 0.0), softness=666.0)],
         "box, hard contact": [ToolSpec("box", (0.12, 0.04, 0.06), friction=0.5)],
         "sphere and capsule": [ToolSpec("sphere", (0.06, 0.0, 0.0), softness=300.0), PIN]}


@pytest.mark.parametrize("tools", TOOLS.values(), ids=TOOLS.keys())
def test_hand_written_grid_adjoint_equals_warps_for_every_tool_shape(tools):
    """The grid update's hand-written adjoint (contact with each SDF, friction, walls) gives Warp's gradients."""
    K = len(tools)
    grads = {}
    for adjoint in ("hand", "auto"):
        sim = MPMSim(replace(CFG, adjoint=adjoint), tools, N)
        actions = torch.tensor([[0.5, 0.3, -1.0], [-0.7, 0.4, -0.6]] * 2, dtype=torch.float64)[:, None]
        actions = actions.repeat(1, K, 1).reshape(T, K, 3).requires_grad_(True)
        x0 = X0.clone().requires_grad_(True)
        centre = torch.tensor([[0.5, 0.47, 0.5], [0.45, 0.5, 0.55]][:K], dtype=torch.float64)
        pos, quat, *_ = rolling_pin_poses(centre, torch.tensor([0.0, 0.7][:K], dtype=torch.float64), actions,
                                          (0.05, 0.1, 0.06), sim.S, radius=0.05)
        # (T·S+1, K, ...) poses of the K tools of the one scene: (T·S+1, 1, K, ...)
        xs = simulate(sim, SimState.at_rest(x0), pos[:, None], quat[:, None])
        ((xs[1:, 0, :, 1] * WEIGHTS).sum() + (xs[-1, 0, :, 0] ** 2).sum()).backward()
        grads[adjoint] = (actions.grad.clone(), x0.grad.clone())
    for hand, auto in zip(grads["hand"], grads["auto"], strict=True):
        assert torch.isfinite(auto).all() and auto.abs().max() > 0
        assert (hand - auto).abs().max() <= 1e-10 * auto.abs().max()
    # every tool pushes the dough: its vertical action moves the loss
    assert (grads["hand"][0][:, :, 2].abs().amax(0) > 1e-4).all()


def test_checkpointed_equals_single_segment():
    """Segments of 5 substeps (checkpointed) and one 20-substep segment give the same gradient."""
    actions = torch.tensor([[0.5, 0.2, -1.0]] * T, dtype=torch.float64)[:, None]
    pos, quat, *_ = rolling_pin_poses(torch.tensor([[0.5, 0.5, 0.5]], dtype=torch.float64),
                                      torch.zeros(1, dtype=torch.float64), actions, (0.05, 0.1, 0.06), 5,
                                      radius=0.05)
    grads = []
    for cfg in (CFG, SimConfig(**{**CFG.__dict__, "substeps": 20})):
        sim = MPMSim(cfg, [PIN], N)
        p = pos[:, :, None].clone().requires_grad_(True)
        x0 = X0.clone().requires_grad_(True)
        xs = simulate(sim, SimState.at_rest(x0), p, quat[:, :, None])
        (xs[-1, 0, :, 1] * WEIGHTS).sum().backward()
        grads.append((p.grad, x0.grad, xs[-1].detach()))
    assert torch.allclose(grads[0][2], grads[1][2], atol=1e-12)
    assert torch.allclose(grads[0][0], grads[1][0], rtol=1e-8, atol=1e-10)
    assert torch.allclose(grads[0][1], grads[1][1], rtol=1e-8, atol=1e-10)
    assert grads[0][0].abs().sum() > 0


@pytest.mark.parametrize("keep,expected", [(False, [T - 1, T]), (True, [0, 0])])
def test_backward_replays_the_last_segment_only_when_the_sim_ran_since(keep, expected):
    """The last segment's slots are reused from the forward pass, unless the sim stepped before the backward; with
    kept segments nothing is re-run (their copies are restored)."""
    grads, replays = [], []
    for step_between in (False, True):
        sim = MPMSim(CFG, [PIN], N)
        actions = torch.tensor([[0.5, 0.2, -1.0]] * T, dtype=torch.float64)[:, None].requires_grad_(True)
        pos, quat, *_ = rolling_pin_poses(torch.tensor([[0.5, 0.5, 0.5]], dtype=torch.float64),
                                          torch.zeros(1, dtype=torch.float64), actions, (0.05, 0.1, 0.06),
                                          sim.S, radius=0.05)
        xs = simulate(sim, SimState.at_rest(X0), pos[:, :, None], quat[:, :, None], keep_segments=keep)
        if step_between:  # another scene through the same sim: the workspace no longer holds the last segment
            sim.set_state(SimState.at_rest(X0 + 0.01))
            sim.step(pos[:sim.S + 1, :, None].detach() + 0.02, quat[:sim.S + 1, :, None].detach())
        before = sim.segments_run
        ((xs[1:, 0, :, 1] * WEIGHTS).sum() + (xs[-1, 0, :, 0] ** 2).sum()).backward()
        grads.append(actions.grad.clone())
        replays.append(sim.segments_run - before)
    assert replays == expected
    assert torch.allclose(grads[0], grads[1], rtol=1e-12, atol=1e-14)
    assert grads[0].abs().max() > 1e-3


def test_the_sim_holds_the_final_state_after_the_backward_pass():
    """The backward pass replays segments from their start states; afterwards the sim is back at the episode's end,
    so a step continues the episode, not its first segment."""
    sim = MPMSim(CFG, [PIN], N)
    actions = torch.tensor([[0.5, 0.2, -1.0]] * T, dtype=torch.float64)[:, None].requires_grad_(True)
    pos, quat, *_ = rolling_pin_poses(torch.tensor([[0.5, 0.5, 0.5]], dtype=torch.float64),
                                      torch.zeros(1, dtype=torch.float64), actions, (0.05, 0.1, 0.06), sim.S,
                                      radius=0.05)
    xs = simulate(sim, SimState.at_rest(X0), pos[:, :, None], quat[:, :, None])
    end = sim.get_state()
    assert torch.equal(sim.positions()[0], xs[-1, 0])
    (xs[-1, 0, :, 1] * WEIGHTS).sum().backward()
    after = sim.get_state()
    for n in ("x", "v", "C", "F"):
        assert torch.equal(getattr(after, n), getattr(end, n)), n
    assert not torch.equal(sim.positions()[0], X0) and sim.steps_taken == T


@pytest.mark.parametrize("adjoint", ["hand", "auto"])
def test_a_second_backward_pass_through_the_same_sim_gives_the_same_gradient(adjoint):
    """The hand-written adjoints assign most adjoint buffers instead of zeroing them first: what an earlier backward
    pass left there (here: of other actions) must not leak into the next one."""
    sim = MPMSim(replace(CFG, adjoint=adjoint), [PIN], N)
    grads = []
    for scale in (1.0, -0.5, 1.0):
        actions = (scale * torch.tensor([[0.5, 0.2, -1.0]] * T, dtype=torch.float64)[:, None]).requires_grad_(True)
        x0 = X0.clone().requires_grad_(True)
        episode_loss(sim, actions, x0).backward()
        grads.append((actions.grad.clone(), x0.grad.clone()))
    assert not torch.allclose(grads[0][0], grads[1][0])
    for first, again in zip(grads[0], grads[2], strict=True):
        assert torch.equal(first, again)


def test_rolling_pin_bounds_clip_the_centre_and_the_roll():
    actions = torch.tensor([[1.0, 0.0, -1.0]] * 5)[:, None]
    lo, hi = (0.0, 0.05, 0.0), (1.0, 1.0, 0.62)
    pos, quat, c, y, r = rolling_pin_poses(torch.tensor([[0.5, 0.2, 0.5]]), torch.zeros(1), actions, (0.05, 0.1, 0.06),
                                           4, radius=0.05, bounds=(lo, hi))
    assert c[-1, 0, 1].item() == pytest.approx(0.05) and c[-1, 0, 2].item() == pytest.approx(0.62)
    assert r[-1, 0].item() == pytest.approx(0.12 / 0.05)  # rolled only as far as it travelled
    assert (pos[..., 1] >= 0.05 - 1e-7).all()
