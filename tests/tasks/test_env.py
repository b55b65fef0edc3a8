"""The gymnasium env doughlab/RollDough-v0."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import doughlab.tasks as T
from doughlab.tasks.env import RollDoughEnv


@pytest.fixture(scope="module")
def env():
    e = gym.make(T.ENV_ID, preset="tiny", split="train")
    yield e
    e.close()


def test_check_env_passes():
    e = gym.make(T.ENV_ID, preset="tiny", render_mode="rgb_array")
    check_env(e.unwrapped)
    assert isinstance(e.observation_space, gym.spaces.Dict)
    assert e.action_space == gym.spaces.Box(-1, 1, (3,), np.float32)


def test_spaces_and_same_seed_same_observations(env):
    o1, i1 = env.reset(seed=7)
    o2, i2 = env.reset(seed=7)
    assert i1["config"] == i2["config"]
    for k in ("points", "goal", "tool"):
        np.testing.assert_array_equal(o1[k], o2[k])
    assert o1["points"].shape == (128, 3) and o1["goal"].shape == (128, 3) and o1["tool"].shape == (7,)
    assert all(o.dtype == np.float32 for o in o1.values())
    a = np.array([0.3, -0.2, -1.0], np.float32)
    s1, s2 = env.step(a)[0], None
    env.reset(seed=7)
    s2 = env.step(a)[0]
    for k in s1:
        np.testing.assert_array_equal(s1[k], s2[k])
    assert env.observation_space.contains(s1)


def test_observed_points_are_visible_surface(env):
    from doughlab.tasks.camera import visible_mask

    obs, _ = env.reset(seed=1)
    u = env.unwrapped
    x = u.particles()
    vis = x[visible_mask(x, u.camera, u._spacing)].astype(np.float32)
    assert set(map(tuple, obs["points"])) <= set(map(tuple, vis))
    assert len(vis) < 0.7 * len(x)


def test_options_config_and_bad_actions(env):
    cfg = T.heldout_configs()[2]
    _, info = env.reset(seed=0, options={"config": cfg})
    assert info["config"] == "heldout-02" and env.unwrapped.config == cfg
    for bad in ([np.nan, 0, 0], [1.5, 0, 0], [0, -2, 0]):
        with pytest.raises(ValueError):
            env.step(np.array(bad, np.float32))
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(2, np.float32))


def test_noop_episode_scores_zero_and_rewards_telescope(env):
    obs, info0 = env.reset(seed=0, options={"config": "train-062"})
    total = 0.0
    for t in range(T.get_preset("tiny").horizon):
        obs, r, term, trunc, info = env.step(np.zeros(3, np.float32))
        total += r
        assert not term and trunc == (t == 9)
        assert {"loss", "density_loss", "sdf_loss", "contact_loss"} <= info.keys()
        assert ("normalized_emd" in info) == trunc
    assert abs(info["normalized_emd"]) < 0.05
    assert total == pytest.approx(info0["loss"] - info["loss"], rel=1e-5)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(3, np.float32))


def test_perfect_final_state_scores_one():
    from doughlab.sim import SimState

    e = RollDoughEnv(preset="tiny", config="train-010")
    e.reset(seed=0)
    st = e.get_state()
    tgt = e.target.particles
    st.sim_state = SimState.at_rest(tgt[None].clone())
    e.set_state(st)
    info = e._emd_info(e._positions())
    assert info["normalized_emd"] == pytest.approx(1.0, abs=1e-9)
    assert e.loss_terms()["density_loss"] == pytest.approx(0.0, abs=1e-6)


def test_press_and_roll_lowers_loss_and_raises_emd(env):
    cfg = T.load_config("train-062")
    _, info0 = env.reset(seed=0, options={"config": cfg})
    for a in T.scripted_actions(cfg, "tiny"):
        _, r, term, trunc, info = env.step(a.astype(np.float32))
    assert info["loss"] < 0.7 * info0["loss"]
    assert info["normalized_emd"] > 0.3


def test_get_set_state_restores_exactly():
    e = RollDoughEnv(preset="tiny", config="train-030")
    e.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(3):
        e.step(rng.uniform(-1, 1, 3).astype(np.float32))
    st = e.get_state()
    acts = rng.uniform(-1, 1, (4, 3)).astype(np.float32)
    first = [e.step(a) for a in acts]
    e.reset(seed=99, options={"config": "heldout-01"})  # somewhere else entirely
    e.set_state(st)
    second = [e.step(a) for a in acts]
    for (o1, r1, *_), (o2, r2, *_) in zip(first, second, strict=True):
        assert r1 == r2
        for k in o1:
            np.testing.assert_array_equal(o1[k], o2[k])


def test_env_matches_rollout(env):
    """The env (hard contact) and a Rollout with the same softness give the same trajectory."""
    cfg = T.load_config("train-062")
    acts = T.scripted_actions(cfg, "tiny")
    r = T.Rollout(cfg, "tiny", softness=0.0, device="cpu")
    with torch.no_grad():
        res = r.run(torch.tensor(acts, dtype=torch.float32))
    env.reset(seed=0, options={"config": cfg})
    for a in acts:
        _, _, _, _, info = env.step(a.astype(np.float32))
    np.testing.assert_allclose(env.unwrapped.particles(), res.x[-1].numpy(), atol=1e-5)
    assert info["loss"] == pytest.approx(float(res.terms["loss"][-1]), rel=1e-4)


def test_make_vec_and_render():
    venv = gym.make_vec(T.ENV_ID, num_envs=2, vectorization_mode="sync", preset="tiny")
    obs, _ = venv.reset(seed=0)
    assert obs["points"].shape == (2, 128, 3)
    obs, r, te, tr, info = venv.step(np.zeros((2, 3), np.float32))
    assert r.shape == (2,) and obs["tool"].shape == (2, 7)
    venv.close()
    e = gym.make(T.ENV_ID, preset="tiny", render_mode="rgb_array", config="train-062")
    e.reset(seed=0)
    img = e.render()
    assert img.shape == (256, 256, 3) and img.dtype == np.uint8
    assert (img != img[0, -1]).any(axis=-1).mean() > 0.02  # dough / roller drawn on the background


def test_roller_cannot_be_driven_through_the_floor():
    from doughlab.tasks.configs import ROLLER_RADIUS
    from doughlab.tasks.env import RollDoughEnv

    env = RollDoughEnv(preset="tiny", config="train-000")
    env.reset(seed=0)
    for _ in range(env.preset.horizon):
        obs, *_ = env.step(np.array([1.0, 0.0, -1.0], dtype=np.float32))
    assert obs["tool"][1] == pytest.approx(ROLLER_RADIUS, abs=1e-6)
    assert np.isfinite(env.particles()).all() and (env.particles()[:, 1] > -0.05).all()


def test_plasticinelab_reward_is_start_loss_minus_loss():
    cfg = "train-062"
    step, pl = RollDoughEnv(preset="tiny", reward="step"), RollDoughEnv(preset="tiny", reward="pl")
    _, i0 = step.reset(seed=3, options={"config": cfg})
    pl.reset(seed=3, options={"config": cfg})
    acts = T.scripted_actions(T.load_config(cfg), T.get_preset("tiny"))
    cumulative = 0.0
    for a in acts:
        _, r_step, *_ = step.step(a)
        _, r_pl, *_, info_pl = pl.step(a)
        cumulative += r_step
        assert r_pl == pytest.approx(cumulative, rel=1e-6, abs=1e-9)  # L(0) − L(t) = Σ_{s≤t} (L(s−1) − L(s))
        assert r_pl == pytest.approx(i0["loss"] - info_pl["loss"], rel=1e-6, abs=1e-9)
    assert abs(cumulative) > 1e-3  # the scripted plan changes the loss, so the two rewards differ
    with pytest.raises(ValueError, match="reward must be one of"):
        RollDoughEnv(preset="tiny", reward="final")
