"""Training on a real demonstration store written by the data layer's writer; `doughlab train` CLI."""

import json

import pytest
import torch
from typer.testing import CliRunner

from doughlab.cli.main import app
from doughlab.data import DemoStore
from doughlab.data.synthetic import synthetic_episode, synthetic_jobs
from doughlab.policies import TrainConfig, TrainDataError, load_policy
from doughlab.policies.data import load_demo_splits, train_from_store


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    path = tmp_path_factory.mktemp("demos") / "store"
    with DemoStore(path, mode="w") as s:
        for job in synthetic_jobs(6, seed=1, steps=(5, 8), n_points=48, n_goal=24):
            r = synthetic_episode(job)
            s.append_episode(job.key, r.arrays, r.meta)
    return path


def test_split_holds_out_whole_episodes(store):
    tr, va, info = load_demo_splits(store, val_fraction=0.34, seed=0)
    assert len(info["val_episodes"]) == 2 and len(info["train_episodes"]) == 4
    assert set(info["val_episodes"]).isdisjoint(info["train_episodes"])
    with DemoStore(store) as s:
        lengths = {i: s.episode_range(i)[1] - s.episode_range(i)[0] for i in range(s.n_episodes)}
        val_actions = torch.cat([torch.from_numpy(s.episode(i)["action"]) for i in info["val_episodes"]])
    assert len(va) == sum(lengths[i] for i in info["val_episodes"])
    assert len(tr) + len(va) == sum(lengths.values())
    assert torch.equal(va.actions, val_actions)


def test_train_a_few_steps_on_a_store(store, tmp_path):
    cfg = TrainConfig(steps=6, batch_size=8, ckpt_every=3, tensorboard=False, progress=False)
    policy, log = train_from_store("ibc-dfo", store, tmp_path, cfg, val_fraction=0.34, preset="tiny",
                                   encoder="pointnet")
    assert log["data"]["val_episodes"] and log["n_val"] == log["data"]["val_samples"]
    loaded = load_policy(tmp_path / "best")
    assert loaded.spec.kind == "pointcloud" and loaded.spec.n_points == 48 and loaded.spec.n_goal == 24
    tr, _, _ = load_demo_splits(store, 0.34)
    obs = {k: v[:4].numpy() for k, v in tr.obs.items()}
    assert loaded.predict(obs).shape == (4, 3)
    # resuming with another kind into the same run directory is refused before training
    with pytest.raises(Exception, match="cannot resume it as 'bc'"):
        train_from_store("bc", store, tmp_path, cfg, 0.34, "tiny")


def test_missing_and_empty_stores_fail_clearly(tmp_path):
    with pytest.raises(TrainDataError, match="does not exist"):
        load_demo_splits(tmp_path / "nothing")
    cfg = TrainConfig(steps=1)
    for val_fraction, val_rollouts, message in ((1.5, 0, "val_fraction must be in"), (float("nan"), 0, "val_fraction"),
                                                (0.1, -1, "val_rollouts must be ≥ 0")):
        with pytest.raises(TrainDataError, match=message):  # before the store is read or the run directory made
            train_from_store("bc", tmp_path / "nothing", tmp_path / "run", cfg, val_fraction, "tiny",
                             val_rollouts=val_rollouts)
        assert not (tmp_path / "run").exists()
    with DemoStore(tmp_path / "empty", mode="w"):
        pass
    with pytest.raises(TrainDataError, match="no episodes"):
        load_demo_splits(tmp_path / "empty")
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "file.txt").write_text("x")
    with pytest.raises(TrainDataError, match="not a doughlab demo store"):
        load_demo_splits(tmp_path / "junk")


def test_train_cli(store, tmp_path):
    out = tmp_path / "run"
    res = CliRunner().invoke(app, ["train", "bc", "--data", str(store), "--out", str(out), "--steps", "4",
                                   "--batch-size", "8", "--ckpt-every", "2", "--encoder", "pointnet",
                                   "--preset", "tiny", "--val-fraction", "0.34", "--noise-std", "0.01",
                                   "--precision", "bfloat16", "--action-margin", "0"])
    assert res.exit_code == 0, res.output
    log = json.loads((out / "train_log.json").read_text())
    assert log["history"][-1]["step"] == 4 and log["train_config"]["noise_std"] == 0.01
    assert log["train_config"]["precision"] == "bfloat16"
    assert json.loads((out / "best" / "config.json").read_text())["config"]["setting"]["action_margin"] == 0.0
    assert (out / "best" / "config.json").is_file() and (out / "last" / "train_state.pt").is_file()
    res = CliRunner().invoke(app, ["train", "bc", "--data", str(store), "--out", str(out), "--steps", "4"])
    assert res.exit_code == 2 and "cannot resume it with 'single-frame'" in res.output  # the margin is the setting's
    res = CliRunner().invoke(app, ["train", "bc", "--data", str(tmp_path / "nope"), "--out", str(tmp_path / "new")])
    assert res.exit_code != 0 and "does not exist" in res.output


def test_first_n_episodes_only(store):
    tr, va, info = load_demo_splits(store, val_fraction=0.34, seed=0, episodes=3)
    assert info["episodes"] == 3 and sorted(info["train_episodes"] + info["val_episodes"]) == [0, 1, 2]
    with DemoStore(store) as s:
        assert len(tr) + len(va) == s.episode_range(2)[1] - s.episode_range(0)[0]
    with pytest.raises(TrainDataError, match="first 7 episodes of a store of 6"):
        load_demo_splits(store, episodes=7)
