"""Scenes of the batched simulator split over worker processes: the same episodes as one batched simulator;
SAC on it; its settings checked; ``doughlab bench sac``."""

import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from doughlab.rl import sac_config
from doughlab.rl.sharded_vec_env import ShardedBatchedVecEnv
from doughlab.rl.vec_env import BatchedRollDoughVecEnv
from doughlab.tasks import get_preset

torch.set_num_threads(1)


def test_shards_step_the_scenes_of_one_batched_simulator():
    p, B = get_preset("tiny"), 3
    one = BatchedRollDoughVecEnv(B, "tiny", obs_points=32, obs_goal=16)
    split = ShardedBatchedVecEnv(B, 2, "tiny", obs_points=32, obs_goal=16)
    try:
        assert split.sizes == [2, 1] and split.observation_space == one.observation_space
        one.seed(7)
        split.seed(7)
        obs_a, obs_b = one.reset(), split.reset()
        assert [i["config"] for i in one.reset_infos] == [i["config"] for i in split.reset_infos]
        for k in obs_a:
            np.testing.assert_array_equal(obs_a[k], obs_b[k])
        rng = np.random.default_rng(0)
        for t in range(p.horizon + 2):  # past one autoreset
            a = rng.uniform(-1, 1, (B, 3)).astype(np.float32)
            ra, rb = one.step(a), split.step(a)
            for k in ra[0]:
                np.testing.assert_array_equal(ra[0][k], rb[0][k])
            np.testing.assert_array_equal(ra[1], rb[1])
            assert ra[2].tolist() == rb[2].tolist() == [t == p.horizon - 1] * B
            for ia, ib in zip(ra[3], rb[3], strict=True):
                assert sorted(ia) == sorted(ib) and ia["step"] == ib["step"]
                if "terminal_observation" in ia:
                    assert ia["normalized_emd"] == ib["normalized_emd"]
                    np.testing.assert_array_equal(ia["terminal_observation"]["points"],
                                                  ib["terminal_observation"]["points"])
            if t == p.horizon - 1:  # a new episode began in the same step, with a new configuration each
                assert [i["config"] for i in one.reset_infos] == [i["config"] for i in split.reset_infos]
        assert split.get_attr("render_mode") == [None] * B
    finally:
        one.close()
        split.close()
    assert all(not proc.is_alive() for proc in split.procs)


def test_sharded_settings_are_checked():
    assert sac_config("tiny", n_envs=4, env_processes=2).vec_env == "batched"  # implied
    with pytest.raises(ValueError, match=r"env_processes = 3: must be in \[1, n_envs = 2\]"):
        sac_config("quick", env_processes=3)
    with pytest.raises(ValueError, match="needs vec_env 'batched'"):
        sac_config("tiny", n_envs=4, env_processes=2, vec_env="dummy")
    with pytest.raises(ValueError, match="processes must be in"):
        ShardedBatchedVecEnv(2, 3, "tiny")


def test_bench_sac_times_sac_on_sharded_scenes(tmp_path):
    from doughlab.cli.main import app

    path = tmp_path / "sac.json"
    res = CliRunner().invoke(app, ["bench", "sac", "--preset", "tiny", "--steps", "120", "--n-envs", "4",
                                   "--env-processes", "2", "--updates-per-step", "0.25", "--learning-starts", "40",
                                   "--json", str(path)])
    assert res.exit_code == 0, res.output
    r = json.loads(path.read_text())
    assert (r["n_envs"], r["env_processes"], r["vec_env"], r["train_freq"], r["gradient_steps"]) == (4, 2, "batched",
                                                                                                     1, 1)
    assert r["updates"] == (120 - 40) // 4  # one gradient step per vectorised step of 4 scenes after the warm-up
    assert r["learn_time_s"] >= r["collect_time_s"] > 0 and r["update_time_s"] > 0
    assert r["env_steps_per_s"] == pytest.approx(120 / r["learn_time_s"])
    # after the warm-up every vectorised step also pays an update: slower than the whole run's average
    assert 0 < r["learning_env_steps_per_s"] < r["env_steps_per_s"]
    assert r["target_env_steps_per_s"] == 50 and r["meets_target"] == (r["learning_env_steps_per_s"] >= 50)
    assert np.isfinite(r["final_normalized_emd"]) and r["host"]["cpu"]
    bad = CliRunner().invoke(app, ["bench", "sac", "--preset", "tiny", "--steps", "0"])
    assert bad.exit_code == 2 and "steps must be ≥ 1" in bad.output
