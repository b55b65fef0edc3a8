"""The closed-loop runner: the re-planning queue, frame history and previous actions, the batched validation
rollout, and the inference-time executions (another K, ACT's temporal ensembling) through evaluation."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from doughlab.cli.main import app
from doughlab.policies import Execution, ExecutionError, PolicyRunner, Setting


class _CountingPolicy:
    """Stand-in policy: records the windows it sees, returns chunk h·10 + call number per action."""

    def __init__(self, setting: Setting):
        self.setting, self.env_action_dim, self.calls = setting, 3, []

    def predict(self, win, generator=None):
        self.calls.append({k: np.array(v) for k, v in win.items()})
        n, B = len(self.calls), len(win["goal"])
        chunk = np.stack([np.full((B, 3), 10 * h + n, float) for h in range(self.setting.chunk)], 1)
        return chunk.reshape(B, -1)


def test_runner_replans_every_execute_steps_and_feeds_history():
    s = Setting(name="r", obs_frames=2, prev_actions=2, chunk=4, execute=3)
    pol = _CountingPolicy(s)
    runner = PolicyRunner(pol)
    acts = []
    for t in range(7):
        obs = {"points": np.full((1, 5, 3), t, np.float32), "goal": np.zeros((1, 4, 3), np.float32),
               "tool": np.full((1, 7), t, np.float32)}
        acts.append(runner.act_batch(obs)[0, 0])
    assert len(pol.calls) == 3 and runner.replans == 3  # steps 0, 3, 6
    assert acts == [1, 11, 21, 2, 12, 22, 3]  # first K = 3 of each chunk, in order
    first, second = pol.calls[0], pol.calls[1]
    assert first["points"].shape == (1, 2, 5, 3) and (first["points"][0, :, 0, 0] == [0, 0]).all()  # padded
    assert (first["prev_action"] == 0).all()
    assert (second["points"][0, :, 0, 0] == [2, 3]).all()
    assert second["prev_action"][0, :, 0].tolist() == [11, 21]  # the last two executed actions
    runner.reset()
    runner.act_batch({"points": np.zeros((1, 5, 3)), "goal": np.zeros((1, 4, 3)), "tool": np.zeros((1, 7))})
    assert runner.replans == 1 and (pol.calls[-1]["prev_action"] == 0).all()


class _FeedbackPolicy:
    """Stand-in policy whose action depends on the observation (so a closed loop differs from replaying)."""

    setting, env_action_dim, device = Setting(name="f"), 3, torch.device("cpu")

    def predict(self, win, generator=None):
        pts, tool = np.asarray(win["points"]), np.asarray(win["tool"])
        d = pts.mean(1) - tool[:, :3]
        return np.tanh(np.stack([8 * d[:, 0] + 0.5, 4 * d[:, 2], -0.6 + 0 * d[:, 1]], 1))


def test_rollout_scores_batch_equals_single_env_episodes():
    """The trainer's closed-loop validation: B configurations as the scenes of one batched simulator give each
    configuration's single-env episode score exactly (scene i seeded seed + i)."""
    from doughlab.policies import rollout_scores
    from doughlab.tasks import RollDoughEnv, configs_for_split, get_preset

    p, cfgs, seed = get_preset("tiny"), configs_for_split("train")[:2], 5
    batched = rollout_scores(_FeedbackPolicy(), cfgs, "tiny", seed)
    single = []
    for i, cfg in enumerate(cfgs):
        env, runner = RollDoughEnv(preset=p, config=cfg), PolicyRunner(_FeedbackPolicy())
        obs, _ = env.reset(seed=seed + i)
        for _ in range(p.horizon):
            obs, _, terminated, truncated, info = env.step(np.clip(runner.act(obs), -1, 1))
            if terminated or truncated:
                break
        single.append(float(info["normalized_emd"]))
    assert batched == single
    assert len(set(batched)) == 2 and all(-1 < x < 1 for x in batched)


def test_closed_loop_tells_a_failed_simulation_by_the_env_not_by_its_score(monkeypatch):
    """A scene whose simulation fails ends there, marked ``failed`` with score −1 and zeros for the steps it
    did not run; the other scene runs its whole episode, unmarked, with its single-env score."""
    from doughlab.policies import closed_loop, rollout_scores
    from doughlab.tasks import configs_for_split, get_preset
    from doughlab.tasks.vector_env import RollDoughVectorEnv

    p, cfgs = get_preset("tiny"), configs_for_split("train")[:2]
    healthy = rollout_scores(_FeedbackPolicy(), cfgs[:1], "tiny", 5)
    reset = RollDoughVectorEnv.reset

    def reset_then_break_scene_1(self, *args, **kwargs):
        out = reset(self, *args, **kwargs)
        state = self.sim.get_state()
        state.v[1] = torch.tensor([0.0, 0.0, 1e4])  # leaves the grid in the first substep
        self.sim.set_state(state)
        return out

    monkeypatch.setattr(RollDoughVectorEnv, "reset", reset_then_break_scene_1)
    run = closed_loop(_FeedbackPolicy(), cfgs, "tiny", 5)
    assert run.failed.tolist() == [False, True] and run.steps.tolist() == [p.horizon, 1]
    assert run.scores[1] == -1.0 and run.scores[0] == healthy[0]
    assert run.actions.shape == (2, p.horizon, 3) and not run.actions[1, 1:].any() and run.actions[1, 0].any()


def _run(setting: Setting, execution: Execution, steps: int = 6) -> tuple[list[float], int]:
    pol = _CountingPolicy(setting)
    runner = PolicyRunner(pol, execution=execution)
    obs = {"points": np.zeros((1, 5, 3), np.float32), "goal": np.zeros((1, 4, 3), np.float32),
           "tool": np.zeros((1, 7), np.float32)}
    return [float(runner.act_batch(obs)[0, 0]) for _ in range(steps)], runner.replans


def test_execute_overrides_the_settings_k():
    s = Setting(name="c", chunk=4, execute=4)
    assert _run(s, Execution()) == ([1, 11, 21, 31, 2, 12], 2)
    assert _run(s, Execution(execute=1)) == ([1, 2, 3, 4, 5, 6], 6)  # the first action of a fresh chunk each step
    assert _run(s, Execution(execute=2)) == ([1, 11, 2, 12, 3, 13], 3)


def test_temporal_ensemble_averages_the_chunks_covering_each_step():
    s = Setting(name="c", chunk=3, execute=3)
    acts, replans = _run(s, Execution(ensemble=0.0), steps=5)
    # step t: query t+1 predicts 10·0 + (t+1); the chunk of query q predicted step t as its entry t − q + 1
    assert replans == 5
    assert acts == pytest.approx([1, (11 + 2) / 2, (21 + 12 + 3) / 3, (22 + 13 + 4) / 3, (23 + 14 + 5) / 3])
    m = 0.5
    acts, _ = _run(s, Execution(ensemble=m), steps=3)
    w = np.exp(-m * np.arange(3))  # i = 0 the oldest chunk (ACT)
    assert acts[2] == pytest.approx(float(w @ [21, 12, 3] / w.sum()))
    # a one-action setting is not changed by ensembling
    assert _run(Setting(name="one"), Execution(ensemble=0.01), steps=3)[0] == [1, 2, 3]


@pytest.mark.parametrize("bad", [dict(execute=0), dict(execute=1.5), dict(ensemble=-0.1), dict(ensemble=float("nan")),
                                 dict(execute=2, ensemble=0.01), dict(precision="float16")])
def test_bad_executions_are_refused(bad):
    with pytest.raises(ExecutionError):
        Execution(**bad)


def test_execute_beyond_the_chunk_is_refused():
    with pytest.raises(ExecutionError, match="exceeds the chunk"):
        PolicyRunner(_CountingPolicy(Setting(name="c", chunk=2, execute=2)), execution=Execution(execute=3))


def test_evaluation_runs_a_checkpoint_with_another_execution(tmp_path):
    """``evaluate(..., execution=)``: the runner re-plans as asked (replans per episode in agent_info), the label
    and fingerprint say so, a chunk it cannot run is one AgentError before anything is written."""
    from doughlab.evaluation import AgentError, evaluate
    from doughlab.evaluation.agents import agent_spec
    from doughlab.policies import ArrayDataset, build_policy
    from doughlab.tasks import get_preset

    s = Setting(name="c4", chunk=4, execute=4)
    g = torch.Generator().manual_seed(0)
    obs = {"points": torch.rand(16, 12, 3, generator=g), "goal": torch.rand(16, 8, 3, generator=g),
           "tool": torch.rand(16, 7, generator=g)}
    build_policy("bc", ArrayDataset(obs, torch.rand(16, 12, generator=g) * 2 - 1), "tiny", "pointnet",
                 setting=s).save(tmp_path / "p")
    with pytest.raises(AgentError, match="exceeds the chunk"):
        agent_spec(tmp_path / "p", execution={"execute": 5})
    with pytest.raises(AgentError, match="applies to a checkpoint"):
        agent_spec("scripted", execution={"execute": 1})
    r = CliRunner().invoke(app, ["evaluate", "--policy", str(tmp_path / "p"), "--out", str(tmp_path / "cli"),
                                 "--preset", "tiny", "--execute", "9"])
    assert r.exit_code == 2 and "execute 9 exceeds the chunk H = 4" in r.output and not (tmp_path / "cli").exists()
    spec = agent_spec(tmp_path / "p", execution={"ensemble": 0.01})
    assert spec.label.endswith("[ensemble=0.01]") and spec.fingerprint()["execution"] == {"ensemble": 0.01}
    T = get_preset("tiny").horizon  # 10
    for execution, want, batch in ((None, 3, 1), ({"execute": 2}, 5, 1), ({"ensemble": 0.01}, T, 2)):
        out = tmp_path / f"eval-{want}"
        evaluate(tmp_path / "p", out, preset="tiny", configs=["heldout-00", "heldout-01"], videos=0, workers=1,
                 batch=batch, execution=execution)
        recs = json.loads((out / "per_config.json").read_text())
        assert [r["agent_info"]["replans"] for r in recs] == [want, want]
        assert all(r["agent_info"].get("execution") == execution for r in recs)


def test_bfloat16_queries_act_like_float32_ones_to_its_rounding(tmp_path):
    """``Execution(precision="bfloat16")``: each query under bfloat16 autocast (other actions than float32's, by
    bfloat16's rounding only); float32 is the default's one spelling; the CLI refuses another precision."""
    from doughlab.policies import ArrayDataset, build_policy

    assert Execution(precision="float32") == Execution() and Execution(precision="float32").is_default
    assert Execution(precision="bfloat16").to_dict() == {"precision": "bfloat16"}
    g = torch.Generator().manual_seed(0)
    obs = {"points": torch.rand(16, 12, 3, generator=g), "goal": torch.rand(16, 8, 3, generator=g),
           "tool": torch.rand(16, 7, generator=g)}
    policy = build_policy("bc", ArrayDataset(obs, torch.rand(16, 3, generator=g) * 2 - 1), "tiny", "pointnet")
    env_obs = {k: v[:4].numpy() for k, v in obs.items()}
    acts = {p: PolicyRunner(policy, execution=Execution(precision=p)).act_batch(env_obs) for p in ("float32",
                                                                                                  "bfloat16")}
    assert not np.array_equal(acts["float32"], acts["bfloat16"])
    np.testing.assert_allclose(acts["bfloat16"], acts["float32"], atol=0.05)
    policy.save(tmp_path / "p")
    r = CliRunner().invoke(app, ["evaluate", "--policy", str(tmp_path / "p"), "--out", str(tmp_path / "cli"),
                                 "--preset", "tiny", "--precision", "half"])
    assert r.exit_code == 2 and "precision must be one of" in r.output and not (tmp_path / "cli").exists()
