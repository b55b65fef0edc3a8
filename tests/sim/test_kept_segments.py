"""Kept segments (``simulate(..., keep_segments=True)``): the same gradient to the bit as the replayed ones."""

import json
import os

import pytest
import torch

from doughlab.sim import MPMSim, SimConfig, SimState, ToolSpec, rolling_pin_poses, simulate
from doughlab.sim.autograd import keeps_segments, segment_bytes, segment_memory_budget
from tests.sim.conftest import block

N, T = 150, 4
PIN = ToolSpec("capsule", (0.05, 0.15, 0.0), softness=666.0)


def _sim(dtype: str) -> MPMSim:
    return MPMSim(SimConfig(grid=(16, 12, 16), dx=1 / 16, dt=4e-4, substeps=5, dtype=dtype), [PIN], N)


def _episode(sim: MPMSim, keep: bool | None, scale: float = 1.0):
    tdt = sim.torch_dtype
    actions = (scale * torch.tensor([[0.5, 0.2, -1.0], [-0.7, 0.4, -0.6]] * 2, dtype=tdt))[:, None]
    actions.requires_grad_(True)
    x0 = block((0.4, 0.19, 0.4), (0.6, 0.4, 0.6), N, dtype=tdt).requires_grad_(True)
    pos, quat, *_ = rolling_pin_poses(torch.tensor([[0.5, 0.5, 0.5]], dtype=tdt), torch.zeros(1, dtype=tdt),
                                      actions, (0.05, 0.1, 0.06), sim.S, radius=0.05)
    xs = simulate(sim, SimState.at_rest(x0), pos[:, :, None], quat[:, :, None], keep_segments=keep)
    loss = (xs[1:, 0, :, 1] * torch.linspace(0, 1, N, dtype=tdt)).sum() + (xs[-1, 0, :, 0] ** 2).sum()
    return loss, actions, x0


def _grads(sim: MPMSim, keep: bool | None):
    loss, actions, x0 = _episode(sim, keep)
    loss.backward()
    return actions.grad.clone(), x0.grad.clone(), sim.positions()


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_kept_segments_give_the_replayed_gradient_to_the_bit(dtype):
    sim = _sim(dtype)
    replayed = _grads(sim, False)
    assert sim.workspaces_held == 0  # nothing kept
    kept = _grads(sim, True)
    held = [id(entry[0]) for entry in sim._bank]
    again = _grads(sim, True)  # the workspaces are reused from one pass to the next
    assert sim.workspaces_held == T and [id(entry[0]) for entry in sim._bank] == held
    assert sim.workspace is sim._bank[0][0]  # the simulator's own workspace is active again, holding the end state
    for a, b, c in zip(replayed, kept, again, strict=True):
        assert torch.equal(a, b) and torch.equal(b, c)
    assert replayed[0][:, 0, 2].abs().max() > 1e-3  # the pin touches the dough: there is a gradient to compare


def test_a_later_forward_pass_makes_an_earlier_backward_pass_replay():
    """Two episodes forward, then both backward: the first one's kept copies were overwritten, so it re-runs its
    segments (and the sim's last segment is not its own) — both gradients still equal the replayed ones."""
    sim = _sim("float64")
    ref = []
    for scale in (1.0, 0.5):
        loss, actions, _ = _episode(sim, False, scale)
        loss.backward()
        ref.append(actions.grad.clone())
    first, a1, _ = _episode(sim, True)
    second, a2, _ = _episode(sim, True, scale=0.5)
    first.backward()
    second.backward()
    assert torch.equal(a1.grad, ref[0]) and torch.equal(a2.grad, ref[1])


def test_steps_between_a_kept_forward_pass_and_its_backward_pass_leave_its_segments_alone():
    """Plain steps (an env's rollout on the same simulator) run in the simulator's own workspace: the kept
    segments stay valid, the backward pass re-runs nothing, and the gradient equals the replayed one."""
    sim = _sim("float64")
    loss, actions, _ = _episode(sim, False)
    loss.backward()
    ref = actions.grad.clone()
    loss, actions, _ = _episode(sim, True)
    end = sim.positions()
    pos, quat = sim.workspace.tools.pos, sim.workspace.tools.quat
    for _ in range(3):
        sim.step(pos.reshape(sim.S + 1, 1, 1, 3), quat.reshape(sim.S + 1, 1, 1, 4))
    assert not torch.equal(sim.positions(), end)
    run = sim.segments_run
    loss.backward()
    assert sim.segments_run == run  # nothing re-run
    assert torch.equal(actions.grad, ref) and torch.equal(sim.positions(), end)


def test_the_budget_decides_by_default(monkeypatch):
    sim = _sim("float32")
    per = segment_bytes(sim)
    assert keeps_segments(sim, T, budget=T * per) and not keeps_segments(sim, T, budget=T * per - 1)
    monkeypatch.setenv("DOUGHLAB_SEGMENT_MEMORY_MB", "0")
    assert segment_memory_budget() == 0 and not keeps_segments(sim, T)
    _grads(sim, None)
    assert sim.workspaces_held == 0
    monkeypatch.setenv("DOUGHLAB_SEGMENT_MEMORY_MB", "64")
    assert 0 < segment_memory_budget() <= 64 * 2**20
    with torch.no_grad():  # no gradient wanted: nothing kept
        _episode(sim, None)
    assert sim.workspaces_held == 0
    _grads(sim, None)
    assert sim.workspaces_held == T
    assert keeps_segments(sim, T, budget=1)  # workspaces already held are used whatever is left of the memory
    for bad in ("lots", "-1"):
        monkeypatch.setenv("DOUGHLAB_SEGMENT_MEMORY_MB", bad)
        with pytest.raises(ValueError, match="DOUGHLAB_SEGMENT_MEMORY_MB"):
            segment_memory_budget()


def test_the_cli_sets_the_budget_for_the_command_and_its_workers(monkeypatch, tmp_path):
    from typer.testing import CliRunner

    from doughlab.cli.main import app

    monkeypatch.setenv("DOUGHLAB_SEGMENT_MEMORY_MB", "7")  # restored after the test
    res = CliRunner().invoke(app, ["--segment-memory", "12", "bench", "sim", "--particles", "200", "--grid", "12",
                                   "12", "12", "--substeps", "20", "--segment", "10", "--repeats", "1",
                                   "--keep-segments", "--json", str(tmp_path / "sim.json")])
    assert res.exit_code == 0, res.output
    assert os.environ["DOUGHLAB_SEGMENT_MEMORY_MB"] == "12.0" and segment_memory_budget() <= 12 * 2**20
    out = json.loads((tmp_path / "sim.json").read_text())
    assert out["keep_segments"] is True and out["grad_over_forward"] > 0


def test_an_episode_of_no_steps_keeps_nothing_and_leaves_its_state_in_the_simulator():
    sim = _sim("float64")
    x0 = block((0.4, 0.19, 0.4), (0.6, 0.4, 0.6), N, dtype=torch.float64).requires_grad_(True)
    pos = torch.full((1, 1, 1, 3), 0.5, dtype=torch.float64)
    quat = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64).expand(1, 1, 1, 4).clone()
    xs = simulate(sim, SimState.at_rest(x0), pos, quat, keep_segments=True)
    assert xs.shape == (1, 1, N, 3) and sim.workspaces_held == 0 and torch.equal(sim.positions(), x0.detach())
