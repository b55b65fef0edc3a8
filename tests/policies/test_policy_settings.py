"""Observation/action settings: windows and padding, tool features, goal frame, checkpoints, configuration split,
demo coverage, epoch budgets (the runner: ``test_policy_runner.py``)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from doughlab.data import DemoStore
from doughlab.data.dataset import DemoDataset, window_indices
from doughlab.data.demos import config_order, demo_jobs
from doughlab.data.synthetic import synthetic_episode, synthetic_jobs
from doughlab.policies import (
    SETTINGS,
    ArrayDataset,
    Setting,
    SettingError,
    TrainConfig,
    build_policy,
    get_setting,
    load_policy,
    train,
)
from doughlab.policies.data import load_demo_splits, split_configurations
from doughlab.policies.processing import as_batch, geometry, goal_center, yaw_from_quat
from doughlab.policies.setting import parse_setting
from doughlab.sim import axis_angle_quat, quat_mul

HIST = Setting(name="h", obs_frames=2, prev_actions=2, chunk=3, execute=2, tool_features="pose", frame="goal")


# ----------------------------------------------------------------------------------------------------
# settings
# ----------------------------------------------------------------------------------------------------
def test_single_frame_is_the_paper_and_overrides_are_named():
    sf = SETTINGS["single-frame"]
    assert (sf.obs_frames, sf.prev_actions, sf.chunk, sf.execute, sf.tool_features, sf.frame) == \
        (1, 0, 1, 1, "quat", "world") and sf.is_paper
    s = get_setting("history", chunk=16, execute=8)
    assert s.chunk == 16 and s.execute == 8 and s.name == "history+chunk=16,execute=8"
    assert get_setting("history", chunk=SETTINGS["history"].chunk) is SETTINGS["history"]
    assert parse_setting("history:chunk=1,execute=1") == get_setting("history", chunk=1, execute=1)
    for bad in (dict(execute=4, chunk=2), dict(obs_frames=0), dict(tool_features="euler"), dict(frame="body")):
        with pytest.raises(SettingError):
            Setting(**bad)
    with pytest.raises(SettingError, match="unknown setting"):
        get_setting("nope")
    assert parse_setting("history:centroids=true").centroids is True
    with pytest.raises(SettingError, match="centroids"):
        parse_setting("history:centroids=maybe")
    with pytest.raises(SettingError, match="centroids"):
        Setting(centroids=1)


def test_action_margin_sets_the_normalized_box_around_the_demonstrated_actions(tmp_path):
    from doughlab.bench.policies import synthetic_clouds
    from doughlab.policies.setting import setting_from_dict

    data = synthetic_clouds(16)
    lo, hi = data.actions.amin(0).double(), data.actions.amax(0).double()
    for text, margin in (("single-frame", 0.05), ("single-frame:action_margin=0", 0.0),
                         ("single-frame:action_margin=0.2", 0.2)):
        setting = parse_setting(text)
        assert setting.action_margin == margin and setting.is_paper == (margin == 0.05)
        policy = build_policy("ibc-dfo", data, preset="tiny", setting=setting)
        norm = policy.normalizer
        low, high = torch.as_tensor(norm.action_low).double(), torch.as_tensor(norm.action_high).double()
        assert torch.allclose(low, lo - margin * (hi - lo)) and torch.allclose(high, hi + margin * (hi - lo))
        policy.save(tmp_path / text)
        assert load_policy(tmp_path / text).config.setting.action_margin == margin
    old = SETTINGS["tool-frame"].to_dict()
    del old["action_margin"]  # a checkpoint saved before the field existed: IBC's margin, as it was trained
    assert setting_from_dict(old) == SETTINGS["tool-frame"]
    for bad in ("x", "-0.1", "nan", "2"):
        with pytest.raises(SettingError, match="action_margin must be a number"):
            parse_setting(f"tool-frame:action_margin={bad}")


# ----------------------------------------------------------------------------------------------------
# windows
# ----------------------------------------------------------------------------------------------------
def test_window_indices_pad_at_both_ends():
    frames, prev, ahead = window_indices([3, 2], obs_frames=2, prev_actions=2, chunk=3)
    assert frames.tolist() == [[0, 0], [0, 1], [1, 2], [3, 3], [3, 4]]
    assert prev.tolist() == [[-1, -1], [-1, 0], [0, 1], [-1, -1], [-1, 3]]
    assert ahead.tolist() == [[0, 1, 2], [1, 2, 2], [2, 2, 2], [3, 4, 4], [4, 4, 4]]
    f1, p0, h1 = window_indices([3], 1, 0, 1)
    assert f1.tolist() == [[0], [1], [2]] and p0.shape == (3, 0) and h1.tolist() == [[0], [1], [2]]


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    path = tmp_path_factory.mktemp("win") / "store"
    with DemoStore(path, mode="w") as s:
        for job in synthetic_jobs(4, seed=3, steps=(4, 6), n_points=16, n_goal=8):
            r = synthetic_episode(job)
            s.append_episode(job.key, r.arrays, r.meta)
    return path


def test_dataset_windows_match_the_stored_steps(store):
    flat = DemoDataset(store)
    win = DemoDataset(store, obs_frames=2, prev_actions=1, chunk=3)
    assert len(win) == len(flat) and win.obs["points"].shape[1:] == (2, 16, 3)
    assert win.obs["tool"].shape[1:] == (2, 7) and win.obs["prev_action"].shape[1:] == (1, 3)
    assert win.actions.shape[1] == 9
    with DemoStore(store) as s:
        b0, b1 = s.episode_range(1)
        ep = s.episode(1).arrays
    n = b1 - b0
    for t in (0, 1, n - 1):
        obs, act = win[b0 + t]
        assert torch.equal(obs["points"][0], torch.from_numpy(ep["points"][max(t - 1, 0)]))
        assert torch.equal(obs["points"][1], torch.from_numpy(ep["points"][t]))
        want_prev = np.zeros(3, np.float32) if t == 0 else ep["action"][t - 1]
        assert torch.equal(obs["prev_action"][0], torch.from_numpy(want_prev))
        want = np.stack([ep["action"][min(t + h, n - 1)] for h in range(3)]).reshape(-1)
        assert torch.equal(act, torch.from_numpy(want))
    # the defaults are today's samples
    obs, act = flat[b0 + 2]
    assert obs["points"].shape == (16, 3) and "prev_action" not in obs
    assert torch.equal(act, torch.from_numpy(ep["action"][2]))


# ----------------------------------------------------------------------------------------------------
# processing
# ----------------------------------------------------------------------------------------------------
def test_yaw_is_decoded_whatever_the_roll():
    yaw = torch.tensor([0.0, 0.4, -1.3, 2.9, -3.0, math.pi / 2])
    for roll in (0.0, 0.7, -2.5, 5.0):
        q = quat_mul(axis_angle_quat(1, yaw), axis_angle_quat(0, torch.full_like(yaw, roll)))
        assert torch.allclose(yaw_from_quat(q), yaw, atol=1e-5)
    # yaw 0 is the capsule axis along +x; +90° about +y turns +x into −z
    assert float(yaw_from_quat(torch.tensor([0.0, 0.0, 0.0, 1.0]))) == 0.0


def _window(B=2, k=2, N=10, M=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    yaw = torch.rand(B, k, generator=g) * 6 - 3
    q = quat_mul(axis_angle_quat(1, yaw), axis_angle_quat(0, torch.rand(B, k, generator=g)))
    tool = torch.cat([torch.rand(B, k, 3, generator=g), q], -1)
    return {"points": torch.rand(B, k, N, 3, generator=g), "goal": torch.rand(B, M, 3, generator=g), "tool": tool,
            "prev_action": torch.rand(B, 2, 3, generator=g)}, yaw


def test_goal_frame_is_translation_invariant_and_pose_features():
    obs, yaw = _window()
    shift = torch.tensor([0.11, 0.0, -0.07])
    moved = {**obs, "points": obs["points"] + shift, "goal": obs["goal"] + shift,
             "tool": torch.cat([obs["tool"][..., :3] + shift, obs["tool"][..., 3:]], -1)}
    a = geometry(as_batch(obs, HIST, 3)[0], HIST)
    b = geometry(as_batch(moved, HIST, 3)[0], HIST)
    for key in ("points", "goal", "tool"):
        assert torch.allclose(a[key], b[key], atol=1e-6), key
    assert torch.allclose(goal_center(a["goal"]), torch.zeros(2, 3), atol=1e-6)
    assert a["tool"].shape == (2, 2, 5)
    assert torch.allclose(a["tool"][..., 3], torch.cos(yaw), atol=1e-5)
    assert torch.allclose(a["tool"][..., 4], torch.sin(yaw), atol=1e-5)
    # heights are kept (the goal frame only moves horizontally)
    assert torch.allclose(a["tool"][..., 1], obs["tool"][..., 1])


def _turned(obs, angle, shift):
    """The whole scene turned by ``angle`` about +y (through the origin), then shifted horizontally."""
    c, s = math.cos(angle), math.sin(angle)
    R = torch.tensor([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])  # yaw by angle: e_x -> (c, 0, -s)
    qy = axis_angle_quat(1, torch.tensor(angle)).expand_as(obs["tool"][..., 3:])
    return {**obs, "points": obs["points"] @ R.T + shift, "goal": obs["goal"] @ R.T + shift,
            "tool": torch.cat([obs["tool"][..., :3] @ R.T + shift, quat_mul(qy, obs["tool"][..., 3:])], -1)}


@pytest.mark.parametrize("features", ["pose", "quat"])
def test_tool_frame_is_invariant_to_a_turn_and_a_shift_of_the_scene(features):
    setting = Setting(name="t", obs_frames=2, prev_actions=2, tool_features=features, frame="tool")
    obs, yaw = _window()
    a = geometry(as_batch(obs, setting, 3)[0], setting)
    b = geometry(as_batch(_turned(obs, 0.9, torch.tensor([0.11, 0.0, -0.07])), setting, 3)[0], setting)
    for key in ("points", "goal", "tool"):
        assert torch.allclose(a[key], b[key], atol=1e-5), key
    # the current roller sits at the origin (its height kept), its axis along +x
    cur = a["tool"][:, -1]
    assert torch.allclose(cur[:, [0, 2]], torch.zeros(2, 2), atol=1e-6)
    assert torch.allclose(cur[:, 1], obs["tool"][:, -1, 1])
    if features == "pose":
        assert torch.allclose(cur[:, 3:], torch.tensor([[1.0, 0.0]] * 2), atol=1e-5)
        # the earlier frame keeps its yaw relative to the current one
        d = yaw[:, 0] - yaw[:, 1]
        assert torch.allclose(a["tool"][:, 0, 3], torch.cos(d), atol=1e-5)
        assert torch.allclose(a["tool"][:, 0, 4], torch.sin(d), atol=1e-5)
    else:  # the current quaternion is a pure roll about +x
        assert torch.allclose(yaw_from_quat(cur[:, 3:]), torch.zeros(2), atol=1e-5)
        assert torch.allclose(cur[:, 3:].norm(dim=-1), torch.ones(2), atol=1e-5)
    # distances within the scene are kept (a rigid motion)
    assert torch.allclose(torch.cdist(a["points"][:, 0], a["goal"]), torch.cdist(obs["points"][:, 0], obs["goal"]),
                          atol=1e-5)
    # the goal frame is not turn-invariant: the test can tell the two apart
    g = Setting(name="g", obs_frames=2, prev_actions=2, tool_features=features, frame="goal")
    ga = geometry(as_batch(obs, g, 3)[0], g)
    gb = geometry(as_batch(_turned(obs, 0.9, torch.tensor([0.11, 0.0, -0.07])), g, 3)[0], g)
    assert not torch.allclose(ga["points"], gb["points"], atol=1e-3)


def test_centroids_join_the_tool_vector():
    # the normalized centroids of each observed frame and of the goal are appended after the previous actions
    setting = Setting(name="c", obs_frames=2, prev_actions=1, tool_features="pose", frame="goal", centroids=True)
    assert setting.tool_input_dim(3) == 2 * 5 + 3 + 3 * 3
    ds = _window_dataset(setting)
    policy = build_policy("bc", ds, "tiny", "pointnet", setting=setting)
    obs, _ = ds.take(torch.arange(4))
    x, _ = policy.prepare_obs(obs)
    without = Setting(**{**setting.to_dict(), "centroids": False})
    plain, _ = build_policy("bc", ds, "tiny", "pointnet", setting=without).prepare_obs(obs)
    assert x["tool"].shape == (4, 2 * 5 + 3 + 9) and plain["tool"].shape == (4, 13)
    assert torch.equal(x["tool"][:, :13], plain["tool"])
    want = torch.cat([x["points"].mean(2).flatten(1), x["goal"].mean(1)], dim=-1)
    assert torch.allclose(x["tool"][:, 13:], want)
    assert policy.predict(obs).shape == (4, 3)


def _window_dataset(setting: Setting, n=24, N=12, M=8, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs, _ = _window(n, setting.obs_frames, N, M, seed)
    if setting.obs_frames == 1:
        obs = {**obs, "points": obs["points"][:, 0], "tool": obs["tool"][:, 0]}
    obs["prev_action"] = torch.rand(n, setting.prev_actions, 3, generator=g) * 2 - 1
    if setting.prev_actions == 0:
        obs.pop("prev_action")
    return ArrayDataset(obs, torch.rand(n, 3 * setting.chunk, generator=g) * 2 - 1)


@pytest.mark.parametrize("kind", ["bc", "ibc-dfo", "ibc-langevin", "bc-gaussian", "diffusion"])
def test_checkpoint_round_trip_keeps_the_setting(kind, tmp_path):
    ds = _window_dataset(HIST)
    policy = build_policy(kind, ds, "tiny", "pointnet", setting=HIST)
    assert policy.setting == HIST and policy.chunk == 3 and policy.action_dim == 9 and policy.env_action_dim == 3
    policy.save(tmp_path / "p")
    loaded = load_policy(tmp_path / "p")
    assert loaded.setting == HIST
    obs, _ = ds.take(torch.arange(4))
    a = policy.predict(obs, generator=torch.Generator().manual_seed(1))
    b = loaded.predict(obs, generator=torch.Generator().manual_seed(1))
    assert a.shape == (4, 9) and torch.allclose(a, b)
    # the normalizer's bounds are per env action dimension, tiled over the chunk
    assert torch.equal(loaded.normalizer.action_low[:3], loaded.normalizer.action_low[3:6])


def test_checkpoint_without_a_setting_loads_as_single_frame(tmp_path):
    ds = _window_dataset(SETTINGS["single-frame"])
    policy = build_policy("bc", ds, "tiny", "pointnet")
    policy.save(tmp_path / "old")
    meta = json.loads((tmp_path / "old" / "config.json").read_text())
    del meta["config"]["setting"]  # a checkpoint written before settings existed
    (tmp_path / "old" / "config.json").write_text(json.dumps(meta))
    loaded = load_policy(tmp_path / "old")
    assert loaded.setting == SETTINGS["single-frame"] and loaded.chunk == 1
    obs, _ = ds.take(torch.arange(3))
    assert torch.allclose(loaded.predict(obs), policy.predict(obs))


# ----------------------------------------------------------------------------------------------------
# data: configuration split, coverage
# ----------------------------------------------------------------------------------------------------
def test_validation_split_has_no_configuration_overlap(tmp_path):
    path = tmp_path / "store"
    with DemoStore(path, mode="w") as s:
        for i, job in enumerate(synthetic_jobs(9, seed=2, steps=(3, 4), n_points=8, n_goal=8)):
            r = synthetic_episode(job)
            s.append_episode(job.key, r.arrays, {**r.meta, "config_name": f"cfg-{i % 3}"})
    _, va, info = load_demo_splits(path, val_fraction=0.34, seed=0)
    assert len(info["val_config_names"]) == 1
    val_cfg = info["val_config_names"][0]
    assert set(info["train_configs"]).isdisjoint(info["val_config_names"])
    assert info["val_episodes"] == [i for i in range(9) if f"cfg-{i % 3}" == val_cfg]
    assert len(info["val_episodes"]) == 3 and va is not None
    tr_names, va_names = split_configurations([f"c{i}" for i in range(125)], 0.1)
    assert len(va_names) == 12 and len(tr_names) == 113 and not set(tr_names) & set(va_names)


def test_demos_cover_every_configuration_before_repeating():
    order = [config_order(125, i, seed=0) for i in range(150)]
    assert sorted(order[:125]) == list(range(125))
    assert len(set(order[125:])) == 25
    jobs = demo_jobs("quick", episodes=150)
    names = [j.args.config["name"] for j in jobs]
    assert len(set(names[:125])) == 125
    repeat = names.index(names[125])
    assert jobs[125].args.seed != jobs[repeat].args.seed  # a repeat has its own env sampling seed
    assert [j.key for j in demo_jobs("quick", episodes=30)] == [j.key for j in jobs[:30]]
    assert names[:30] == [j.args.config["name"] for j in demo_jobs("quick", episodes=30)]


# ----------------------------------------------------------------------------------------------------
# training budget
# ----------------------------------------------------------------------------------------------------
def test_epochs_budget_warmup_cap_and_train_step_hook(tmp_path):
    ds = _window_dataset(HIST, n=40)
    policy = build_policy("bc", ds, "tiny", "pointnet", setting=HIST)
    calls = []
    policy.on_train_step = lambda: calls.append(1)
    cfg = TrainConfig(epochs=3, batch_size=8, warmup_steps=100, ckpt_every=5, tensorboard=False, progress=False,
                      noise_std=0.0)
    r = cfg.resolved(len(ds))
    assert r.steps == 15 and r.warmup_steps == 0  # 5 % of 15 steps rounds down to none
    assert TrainConfig(steps=1000).resolved(10).warmup_steps == 50
    log = train(policy, ds, None, tmp_path, cfg)
    assert len(calls) == 15 and log["train_config"]["steps"] == 15 and log["setting"]["name"] == "h"
    with pytest.raises(Exception, match="warmup_fraction"):
        TrainConfig(warmup_fraction=0.2)


def test_plateau_stops_training(tmp_path):
    ds = _window_dataset(SETTINGS["single-frame"], n=32)
    policy = build_policy("bc", ds, "tiny", "pointnet")
    values = iter([1.0, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0])
    cfg = TrainConfig(steps=70, batch_size=8, ckpt_every=10, plateau_patience=2, tensorboard=False, progress=False)
    log = train(policy, ds, None, tmp_path, cfg, val_metric=lambda p: next(values))
    assert log["plateau_stop"]["step"] == 40 and log["best"]["step"] == 20
    assert [v["step"] for v in log["val"]] == [10, 20, 30, 40]


@pytest.mark.parametrize("after, stop", [(0.0, 20), (0.5, 40), (1.0, None)])
def test_no_plateau_stop_before_plateau_after(tmp_path, after, stop):
    # a closed-loop score at its floor from the first validation: the stop waits for `after` of the 70 steps
    ds = _window_dataset(SETTINGS["single-frame"], n=32)
    policy = build_policy("bc", ds, "tiny", "pointnet")
    cfg = TrainConfig(steps=70, batch_size=8, ckpt_every=10, plateau_patience=1, plateau_after=after,
                      tensorboard=False, progress=False)
    log = train(policy, ds, None, tmp_path, cfg, val_metric=lambda p: 0.0)
    assert (log.get("plateau_stop") or {}).get("step") == stop
    assert log["val"][-1]["step"] == (stop or 70)
    with pytest.raises(Exception, match="plateau_after"):
        TrainConfig(plateau_after=1.5)
