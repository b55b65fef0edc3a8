"""SAC configuration, step budgets, the compact replay buffer and its memory refusal (no training)."""

import numpy as np
import pytest
import torch
from gymnasium import spaces

from doughlab.rl import BUDGETS, SACConfig, sac_budget, sac_config
from doughlab.rl.buffer import (
    BufferTooLargeError,
    PointCloudReplayBuffer,
    available_memory,
    check_buffer_fits,
    estimate_buffer,
)

torch.set_num_threads(1)


def _spaces(n_points=128, n_goal=96):
    obs = spaces.Dict({"points": spaces.Box(-1, 1, (n_points, 3), np.float32),
                       "goal": spaces.Box(-1, 1, (n_goal, 3), np.float32),
                       "tool": spaces.Box(-2, 3, (7,), np.float32)})
    return obs, spaces.Box(-1, 1, (3,), np.float32)


def test_budgets_and_presets():
    assert sac_budget("paper") == 1_000_000  # the paper's 1M steps
    assert sac_budget("tiny") < sac_budget("quick") < sac_budget("paper")
    assert BUDGETS["quick"] == sac_config("quick").steps
    paper = sac_config("paper")
    # PlasticineLab's SAC (DESIGN §8)
    assert (paper.gamma, paper.learning_rate, paper.tau, paper.batch_size, paper.learning_starts, paper.net_arch) == \
        (0.99, 3e-4, 0.005, 256, 2500, (256, 256))
    assert paper.encoder.kind == "pointnet2" and sac_config("quick", "pointnet").encoder.kind == "pointnet"
    with pytest.raises(ValueError, match="unknown preset"):
        sac_budget("huge")


def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match="batch_size"):
        sac_config("tiny", batch_size=0)
    with pytest.raises(ValueError, match="buffer_size"):
        sac_config("tiny", buffer_size=10, batch_size=64)
    with pytest.raises(ValueError, match="buffer_dtype"):
        sac_config("tiny", buffer_dtype="int8")
    with pytest.raises(ValueError, match="unknown SAC settings"):
        sac_config("tiny", learning_rte=1e-3)
    with pytest.raises(ValueError, match="encoder"):
        sac_config("tiny", "pointnet3")
    assert SACConfig.from_dict(sac_config("quick").to_dict()) == sac_config("quick")


@pytest.mark.parametrize(("ups", "n_envs", "expected"), [(0.5, 2, (1, 1)), (1.0, 2, (1, 2)), (0.25, 2, (2, 1)),
                                                         (1.0, 8, (1, 8)), (0.5, 1, (2, 1))])
def test_train_schedule(ups, n_envs, expected):
    cfg = SACConfig(updates_per_step=ups, n_envs=n_envs)
    tf, gs = cfg.train_schedule()
    assert (tf, gs) == expected
    assert gs / (tf * n_envs) == pytest.approx(ups)


def test_estimate_matches_allocated_arrays():
    obs_space, act_space = _spaces()
    for dtype, itemsize in (("float32", 4), ("float16", 2)):
        buf = PointCloudReplayBuffer(1000, obs_space, act_space, device="cpu", n_envs=2, cloud_dtype=dtype)
        est = estimate_buffer(obs_space, act_space, 1000, dtype, available=None)
        assert est.total == buf.nbytes
        # points twice (obs, next obs), goal once, tool twice (float32), action 3 + reward/done/timeout
        assert est.per_transition == (2 * 128 * 3 + 96 * 3) * itemsize + 2 * 7 * 4 + 3 * 4 + 3 * 4
        assert "goal" not in buf.next_observations


def test_buffer_round_trip_shares_goal_and_rounds_float16():
    obs_space, act_space = _spaces(32, 16)
    rng = np.random.default_rng(0)
    buf = PointCloudReplayBuffer(50, obs_space, act_space, device="cpu", n_envs=2, cloud_dtype="float16")
    added = []
    for _ in range(10):
        o = {k: rng.uniform(-1, 1, (2, *s.shape)).astype(np.float32) for k, s in obs_space.spaces.items()}
        n = {k: (v if k == "goal" else rng.uniform(-1, 1, v.shape).astype(np.float32)) for k, v in o.items()}
        a = rng.uniform(-1, 1, (2, 3)).astype(np.float32)
        buf.add(o, n, a, np.ones(2, np.float32), np.zeros(2, np.float32), [{}, {}])
        added.append((o, n, a))
    s = buf.sample(64)
    assert s.observations["points"].shape == (64, 32, 3) and s.next_observations["goal"].shape == (64, 16, 3)
    assert torch.equal(s.next_observations["goal"], s.observations["goal"])
    # every sampled transition is one that was added (to float16 rounding), next obs paired with its obs
    tools = np.stack([o["tool"] for o, _, _ in added]).reshape(-1, 7)
    nxt = np.stack([n["points"] for _, n, _ in added]).reshape(-1, 32, 3)
    for i in range(64):
        j = int(np.argmin(np.abs(tools - s.observations["tool"][i].numpy()).sum(1)))
        assert np.allclose(tools[j], s.observations["tool"][i].numpy())
        assert np.abs(nxt[j] - s.next_observations["points"][i].float().numpy()).max() < 1e-3


def test_impossible_buffer_is_refused_with_a_message():
    obs_space, act_space = _spaces(1024, 1024)
    est = estimate_buffer(obs_space, act_space, 1_000_000, "float32", available=8 * 2**30)
    with pytest.raises(BufferTooLargeError, match=r"at most [\d,]+ transitions") as e:
        check_buffer_fits(est)
    assert "36.94 GB" in str(e.value) and "float16" in str(e.value)
    assert est.max_fitting is not None and est.max_fitting * est.per_transition <= 0.8 * 8 * 2**30
    check_buffer_fits(estimate_buffer(obs_space, act_space, est.max_fitting, "float32", available=8 * 2**30))


@pytest.mark.skipif(available_memory() is None, reason="available memory unknown on this system")
def test_train_sac_refuses_before_training(tmp_path):
    from doughlab.rl import train_sac

    logs = []
    with pytest.raises(BufferTooLargeError, match="replay buffer"):
        train_sac("tiny", steps=10**10, out=tmp_path / "run", buffer_size=10**10, progress=False, log=logs.append)
    assert any("replay buffer: 10,000,000,000 transitions" in m for m in logs)  # reported first
    assert not (tmp_path / "run" / "checkpoints").exists() and not (tmp_path / "run" / "tb").exists()
