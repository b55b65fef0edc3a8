"""SB3's view of the batched vector env: same-step autoreset, terminal observations, subsampled clouds, SAC."""

import json

import numpy as np
import pytest
import torch

from doughlab.rl.vec_env import BatchedRollDoughVecEnv
from doughlab.tasks import RollDoughEnv, get_preset

torch.set_num_threads(1)


def test_sb3_adapter_matches_single_envs_and_reports_episode_ends():
    p, B = get_preset("tiny"), 2
    venv = BatchedRollDoughVecEnv(B, "tiny", obs_points=32, obs_goal=16)
    assert venv.observation_space["points"].shape == (32, 3) and venv.observation_space["goal"].shape == (16, 3)
    venv.seed(5)
    obs = venv.reset()
    assert obs["points"].shape == (B, 32, 3) and obs["goal"].shape == (B, 16, 3)
    envs = [RollDoughEnv("tiny") for _ in range(B)]
    cfg = [info["config"] for info in venv.reset_infos]
    for i, env in enumerate(envs):
        env.reset(seed=5 + i, options={"config": cfg[i]})
    a = np.tile([[0.4, 0.0, -0.5]], (B, 1)).astype(np.float32)
    for t in range(p.horizon):
        obs, rew, dones, infos = venv.step(a)
        singles = [env.step(a[i]) for i, env in enumerate(envs)]
        np.testing.assert_allclose(rew, [s[1] for s in singles], atol=1e-5)
        assert dones.tolist() == [t == p.horizon - 1] * B
    for i, info in enumerate(infos):
        assert info["TimeLimit.truncated"] and info["step"] == p.horizon
        assert info["normalized_emd"] == pytest.approx(singles[i][4]["normalized_emd"], abs=1e-6)
        term = info["terminal_observation"]
        assert term["points"].shape == (32, 3) and term["tool"].shape == (7,)
        np.testing.assert_allclose(term["tool"], singles[i][0]["tool"], atol=1e-6)
        assert venv.reset_infos[i]["step"] == 0  # the returned obs starts the next episode
    assert venv.get_attr("render_mode") == [None, None]


def test_sac_trains_on_the_batched_env(tmp_path):
    from doughlab.rl import train_sac

    out = tmp_path / "sac"
    train_sac("tiny", out=out, progress=False, log=lambda s: None, encoder="pointnet", obs_points=16, obs_goal=16,
              steps=80, n_envs=4, vec_env="batched", eval_every=0, eval_configs=1, ckpt_every=0,
              learning_starts=40)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["steps"] == 80 and summary["n_envs"] == 4
    episodes = json.loads((out / "train_log.json").read_text())["episodes"]
    assert len(episodes) == 80 // get_preset("tiny").horizon  # 4 scenes × 2 episodes, all logged
    assert all(np.isfinite(e["normalized_emd"]) for e in episodes)
