"""The vector env: B scenes in one batched simulator equal B single envs stepped alike (tiny preset)."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.vector import AutoresetMode

import doughlab.tasks  # noqa: F401  (registers the env)
from doughlab.tasks import RollDoughEnv, get_preset, train_configs
from doughlab.tasks.vector_env import RollDoughVectorEnv

PRESET = "tiny"


def _configs(b):
    return [c.name for c in train_configs()[:b]]


def _assert_obs_equal(vobs, i, obs):
    for k in ("points", "goal", "tool"):
        np.testing.assert_allclose(vobs[k][i], obs[k], atol=1e-5, err_msg=k)


def test_make_vec_equals_single_envs_across_the_next_step_autoreset():
    p, B = get_preset(PRESET), 3
    venv = gym.make_vec("doughlab/RollDough-v0", num_envs=B, vectorization_mode="vector_entry_point", preset=PRESET)
    assert isinstance(venv, RollDoughVectorEnv) and venv.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    assert venv.observation_space["points"].shape == (B, p.n_obs, 3) and venv.action_space.shape == (B, 3)
    envs = [RollDoughEnv(PRESET) for _ in range(B)]
    cfgs = _configs(B)
    vobs, vinfo = venv.reset(seed=7, options={"configs": cfgs})
    for i, env in enumerate(envs):
        obs, info = env.reset(seed=7 + i, options={"config": cfgs[i]})
        _assert_obs_equal(vobs, i, obs)
        assert vinfo["config"][i] == cfgs[i] and vinfo["loss"][i] == pytest.approx(info["loss"], abs=1e-6)
    rng = np.random.default_rng(0)
    seen_truncation = seen_autoreset = False
    for t in range(p.horizon + 2):  # one episode, then the autoreset step, then one step of the next episode
        a = rng.uniform(-1, 1, (B, 3))
        vobs, vrew, vterm, vtrunc, vinfo = venv.step(a)
        for i, env in enumerate(envs):
            if env.t >= p.horizon:  # NEXT_STEP: this step resets the scene, its action ignored
                obs, info = env.reset()
                rew, term, trunc = 0.0, False, False
                seen_autoreset = True
                assert vinfo["config"][i] == info["config"] and vinfo["step"][i] == 0
            else:
                obs, rew, term, trunc, info = env.step(a[i])
            _assert_obs_equal(vobs, i, obs)
            assert vrew[i] == pytest.approx(rew, abs=1e-5), (t, i)
            assert (vterm[i], vtrunc[i]) == (term, trunc)
            assert vinfo["loss"][i] == pytest.approx(info["loss"], rel=1e-5, abs=1e-6)
            if trunc:
                seen_truncation = True
                assert vinfo["normalized_emd"][i] == pytest.approx(info["normalized_emd"], abs=1e-6)
                assert vinfo["_normalized_emd"][i]
    assert seen_truncation and seen_autoreset
    np.testing.assert_allclose(venv.particles()[0], envs[0].particles(), atol=1e-5)
    assert venv.steps == p.horizon + 2 and venv.timings["simulation"] > 0 and venv.timings["observation"] > 0


def test_same_step_autoreset_returns_final_obs_and_the_next_episode():
    p, B = get_preset(PRESET), 2
    venv = RollDoughVectorEnv(B, PRESET, autoreset_mode="SameStep")
    envs = [RollDoughEnv(PRESET) for _ in range(B)]
    cfgs = _configs(B)
    venv.reset(seed=3, options={"configs": cfgs})
    for i, env in enumerate(envs):
        env.reset(seed=3 + i, options={"config": cfgs[i]})
    a = np.tile([[0.5, 0.1, -0.3]], (B, 1))
    for _ in range(p.horizon):
        vobs, vrew, vterm, vtrunc, vinfo = venv.step(a)
        singles = [env.step(a[i]) for i, env in enumerate(envs)]
    assert vtrunc.all() and not vterm.any()
    for i, (obs, rew, _, _, info) in enumerate(singles):
        _assert_obs_equal({k: np.stack([f[k] for f in vinfo["final_obs"]]) for k in obs}, i, obs)
        assert vinfo["final_info"]["normalized_emd"][i] == pytest.approx(info["normalized_emd"], abs=1e-6)
        assert vrew[i] == pytest.approx(rew, abs=1e-5)
        obs0, info0 = envs[i].reset()  # the returned observation already belongs to the next episode
        _assert_obs_equal(vobs, i, obs0)
        assert vinfo["step"][i] == 0 and vinfo["config"][i] == info0["config"]
    vobs, *_ = venv.step(a)  # and the episode goes on from there
    _assert_obs_equal(vobs, 0, envs[0].step(a[0])[0])


def test_a_failing_scene_terminates_alone():
    B = 2
    venv = RollDoughVectorEnv(B, PRESET)
    env = RollDoughEnv(PRESET)
    cfgs = _configs(B)
    venv.reset(seed=0, options={"configs": cfgs})
    env.reset(seed=0, options={"config": cfgs[0]})
    state = venv.sim.get_state()
    state.v[1] = torch.tensor([0.0, 0.0, 1e4])  # scene 1 shoots out of the grid in the first substep
    venv.sim.set_state(state)
    before = venv.particles()[1]
    a = np.array([[0.3, 0.0, -0.2], [0.3, 0.0, -0.2]])
    vobs, vrew, vterm, vtrunc, vinfo = venv.step(a)
    obs, rew, term, _, info = env.step(a[0])
    assert not vterm[0] and not term and vrew[0] == pytest.approx(rew, abs=1e-5)
    _assert_obs_equal(vobs, 0, obs)
    assert vterm[1] and vrew[1] == 0.0 and vinfo["_sim_error"][1] and not vinfo["_sim_error"][0]
    assert "left the simulation grid" in vinfo["sim_error"][1]
    np.testing.assert_array_equal(venv.particles()[1], before)  # the failed scene keeps its pre-step state


def test_bad_input_is_refused():
    venv = RollDoughVectorEnv(2, PRESET)
    with pytest.raises(RuntimeError, match="reset"):
        venv.step(np.zeros((2, 3)))
    venv.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        venv.step(np.zeros(3))
    with pytest.raises(ValueError, match="NaN"):
        venv.step(np.full((2, 3), np.nan))
    with pytest.raises(ValueError, match="one configuration per scene"):
        venv.reset(options={"configs": _configs(3)})
    with pytest.raises(ValueError, match="num_envs"):
        RollDoughVectorEnv(0, PRESET)


def test_plasticinelab_reward_matches_single_envs():
    names = _configs(2)
    venv = RollDoughVectorEnv(2, PRESET, reward="pl")
    singles = [RollDoughEnv(preset=PRESET, reward="pl") for _ in names]
    venv.reset(seed=5, options={"configs": names})
    for i, (e, c) in enumerate(zip(singles, names, strict=True)):
        e.reset(seed=5 + i, options={"config": c})
    rng = np.random.default_rng(0)
    for _ in range(3):
        a = rng.uniform(-1, 1, (2, 3)).astype(np.float32)
        _, rewards, *_ = venv.step(a)
        expected = [e.step(a[i])[1] for i, e in enumerate(singles)]
        np.testing.assert_allclose(rewards, expected, rtol=1e-4, atol=1e-6)
    with pytest.raises(ValueError, match="reward must be one of"):
        RollDoughVectorEnv(1, PRESET, reward="bogus")
