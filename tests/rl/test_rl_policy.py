"""The SAC actor behind the common policy interface: same actions as SB3's predict, save → load."""

import dataclasses

import numpy as np
import pytest
import torch

from doughlab.policies import load_policy
from doughlab.rl import SACPolicy, load_sac_policy, sac_config
from doughlab.rl.clouds import subsample_cloud, subsample_indices

torch.set_num_threads(1)


def _model(encoder: str, obs_points: int, obs_goal: int, seed: int = 0):
    """An untrained SB3 SAC on the tiny env (random weights: every output depends on them)."""
    from stable_baselines3 import SAC
    from stable_baselines3.common.vec_env import DummyVecEnv

    from doughlab.rl.buffer import PointCloudReplayBuffer
    from doughlab.rl.clouds import cloud_statistics
    from doughlab.rl.envs import env_cloud_sizes, make_env, sample_observations
    from doughlab.rl.features import PointCloudFeatures

    cfg = sac_config("tiny", encoder, obs_points=obs_points, obs_goal=obs_goal)
    stats = cloud_statistics(sample_observations(cfg, n=4))

    venv = DummyVecEnv([lambda: make_env("tiny", "train", obs_points, obs_goal)])
    model = SAC("MultiInputPolicy", venv, buffer_size=100, learning_starts=10, batch_size=8, seed=seed,
                replay_buffer_class=PointCloudReplayBuffer, device="cpu",
                policy_kwargs={"features_extractor_class": PointCloudFeatures, "net_arch": [32, 32],
                               "features_extractor_kwargs": {"encoder": dataclasses.asdict(cfg.encoder),
                                                             "normalization": stats}})
    n_pts, n_goal = env_cloud_sizes("tiny")
    model.doughlab_meta = {"env_points": n_pts, "env_goal": n_goal}
    return model


@pytest.fixture(scope="module")
def observations():
    """Full-size env observations at several roller heights and configurations."""
    from doughlab.rl.envs import make_env
    from doughlab.tasks.configs import train_configs

    env = make_env("tiny", "train")
    rng = np.random.default_rng(0)
    out = []
    for i in (0, 31, 62, 124):
        obs, _ = env.reset(seed=i, options={"config": train_configs()[i]})
        out.append(obs)
        for _ in range(3):
            obs, *_ = env.step(rng.uniform(-1, 1, 3).astype(np.float32))
            out.append(obs)
    return out


def _batch(obs_list):
    return {k: np.stack([o[k] for o in obs_list]) for k in obs_list[0]}


def test_subsampling_is_even_and_deterministic():
    idx = subsample_indices(128, 32)
    assert idx.tolist() == list(range(0, 128, 4))
    assert subsample_indices(100, 200).tolist() == list(range(100))
    x = np.arange(2 * 10 * 3, dtype=np.float32).reshape(2, 10, 3)
    assert np.array_equal(subsample_cloud(x, 5), x[:, ::2])
    assert torch.equal(subsample_cloud(torch.as_tensor(x), 5), torch.as_tensor(x[:, ::2]))


@pytest.mark.parametrize(("encoder", "obs_points", "obs_goal"), [("pointnet2", 0, 0), ("pointnet", 64, 32)])
def test_wrapper_matches_sb3_predict(observations, encoder, obs_points, obs_goal):
    model = _model(encoder, obs_points, obs_goal)
    policy = SACPolicy.from_sb3(model)
    sub = [{"points": subsample_cloud(o["points"], obs_points), "goal": subsample_cloud(o["goal"], obs_goal),
            "tool": o["tool"]} for o in observations]
    sb3 = model.predict(_batch(sub), deterministic=True)[0]
    ours = policy.predict(_batch(observations))  # full-size clouds: the wrapper subsamples like training
    assert ours.shape == (len(observations), 3) and ours.dtype == np.float32
    np.testing.assert_allclose(ours, sb3, atol=1e-6)
    assert np.ptp(ours, axis=0).max() > 1e-4  # actions depend on the observation
    # one unbatched observation, and torch in → torch out
    np.testing.assert_allclose(policy.predict(observations[0]), sb3[0], atol=1e-6)
    t = policy.predict({k: torch.as_tensor(v) for k, v in _batch(observations).items()})
    assert isinstance(t, torch.Tensor) and torch.allclose(t, torch.as_tensor(sb3), atol=1e-6)


def test_save_load_same_actions(observations, tmp_path):
    from stable_baselines3 import SAC

    model = _model("pointnet2", 64, 64, seed=3)
    policy = SACPolicy.from_sb3(model)
    batch = _batch(observations)
    before = policy.predict(batch)
    policy.save(tmp_path / "policy")
    for loaded in (load_policy(tmp_path / "policy"), load_sac_policy(tmp_path / "policy"),
                   SACPolicy.load(tmp_path / "policy")):
        assert isinstance(loaded, SACPolicy) and loaded.config == policy.config
        np.testing.assert_array_equal(loaded.predict(batch), before)
    # the SB3 model itself survives save → load too (resume path)
    model.save(tmp_path / "sac.zip")
    again = SAC.load(tmp_path / "sac.zip", device="cpu")
    again.doughlab_meta = model.doughlab_meta
    np.testing.assert_array_equal(SACPolicy.from_sb3(again).predict(batch), before)
    # a different initialisation gives different actions (the comparison above can fail)
    other = SACPolicy.from_sb3(_model("pointnet2", 64, 64, seed=4)).predict(batch)
    assert np.abs(other - before).max() > 1e-3


def test_wrong_kind_is_refused(tmp_path):
    from doughlab.policies import CheckpointError
    from doughlab.policies.base import Normalizer, ObsSpec
    from doughlab.policies.explicit import BCPolicy
    from doughlab.policies.presets import default_config

    stats = {"kind": "pointcloud", "action_low": [-1] * 3, "action_high": [1] * 3, "center": [0, 0, 0],
             "scale": 1.0, "cloud_radius": 0.5}
    bc = BCPolicy(ObsSpec("pointcloud", n_points=16, n_goal=16, tool_dim=7), 3, Normalizer(stats),
                  default_config("bc", "tiny"))
    bc.save(tmp_path / "bc")
    with pytest.raises(CheckpointError, match="not 'sac'"):
        load_sac_policy(tmp_path / "bc")
    with pytest.raises(NotImplementedError, match="train_sac"):
        SACPolicy.from_sb3(_model("pointnet", 0, 0)).loss({}, torch.zeros(1, 3))
