"""Evaluation of checkpoints and of the expert; per-configuration resume; refusal of foreign directories."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from doughlab.evaluation import EvaluationError, evaluate
from doughlab.evaluation.agents import agent_spec, config_key, load_plan_cache
from doughlab.tasks import RollDoughEnv, get_preset, load_config, scripted_actions


@pytest.fixture(scope="module")
def bc_checkpoint(tmp_path_factory) -> Path:
    """A small explicit-BC policy fitted to scripted episodes (real env observations)."""
    import torch

    from doughlab.policies import ArrayDataset, TrainConfig, build_policy, train

    torch.set_num_threads(1)
    obs = {"points": [], "goal": [], "tool": []}
    acts = []
    for name in ("train-000", "train-031", "train-062"):
        cfg = load_config(name)
        env = RollDoughEnv("tiny", config=cfg)
        o, _ = env.reset(seed=0)
        for a in scripted_actions(cfg, "tiny"):
            for k in obs:
                obs[k].append(o[k])
            acts.append(a)
            o, *_ = env.step(a)
    ds = ArrayDataset({k: torch.as_tensor(np.stack(v)) for k, v in obs.items()},
                      torch.as_tensor(np.stack(acts), dtype=torch.float32))
    policy = build_policy("bc", ds, preset="tiny")
    out = tmp_path_factory.mktemp("bc")
    train(policy, ds, None, out, TrainConfig(steps=30, batch_size=16, ckpt_every=30, progress=False, tensorboard=False))
    return out


@pytest.fixture(scope="module")
def demo_store(tmp_path_factory) -> tuple[Path, dict]:
    from doughlab.data import DemoStore
    from doughlab.data.demos import generate_demos
    from doughlab.expert import expert_settings

    path = tmp_path_factory.mktemp("demos") / "store"
    settings = expert_settings("tiny", iterations=2)
    generate_demos(path, preset="tiny", episodes=2, workers=1, settings=settings, progress=False)
    with DemoStore(path, mode="r") as st:
        scores = {st.meta(i)["config_name"]: st.meta(i)["expert_score"] for i in range(st.n_episodes)}
    return path, {"settings": settings, "scores": scores}


def test_checkpoint_policy_runs_closed_loop_with_timing(bc_checkpoint, tmp_path):
    s = evaluate(bc_checkpoint, tmp_path / "ev", preset="tiny", split="heldout", episodes=2, videos=1, workers=1)
    recs = json.loads((tmp_path / "ev" / "per_config.json").read_text())
    assert s["label"] == "bc" and s["n"] == 2 and s["n_failed"] == 0
    assert np.isfinite(s["score_mean"]) and -1 < s["score_mean"] < 1
    T = get_preset("tiny").horizon
    for r in recs:
        assert r["steps"] == T
        assert r["act_ms_per_step"] > 0.1  # a PointNet++ forward pass per step, measured
        assert r["score"] == pytest.approx(r["env_normalized_emd"], abs=1e-12)
        x = np.load(tmp_path / "ev" / r["final"])["x"]
        assert x.shape == (get_preset("tiny").n_particles, 3) and np.isfinite(x).all()
    assert (tmp_path / "ev" / recs[0]["video"]).is_file() and "video" not in recs[1]
    # the run directory resolves to its best/ checkpoint
    assert agent_spec(bc_checkpoint).path.endswith("best")


def test_expert_replays_demonstrated_plans_and_optimises_the_rest(demo_store, tmp_path):
    path, info = demo_store
    demonstrated = sorted(info["scores"])
    cache = load_plan_cache(path, "tiny", vars(info["settings"]))
    assert {config_key(load_config(c)) for c in demonstrated} == set(cache)
    assert load_plan_cache(path, "tiny", {**vars(info["settings"]), "iterations": 3}) == {}  # other settings
    others = [c for c in ("train-010", "train-020") if c not in demonstrated][:1]
    s = evaluate("expert", tmp_path / "ex", preset="tiny", split="train", configs=demonstrated + others, videos=0,
                 workers=1, expert_settings=info["settings"], plan_cache=path)
    recs = {r["config"]: r for r in json.loads((tmp_path / "ex" / "per_config.json").read_text())}
    assert s["n"] == len(demonstrated) + len(others)
    for c in demonstrated:  # the stored plan replayed gives exactly the demonstration's score
        assert recs[c]["agent_info"]["plan_source"] == "demos"
        assert recs[c]["score"] == info["scores"][c]
    for c in others:
        assert recs[c]["agent_info"]["plan_source"] == "optimized"
        assert recs[c]["plan_seconds"] > 0.2 and recs[c]["inference_ms_per_step"] > 20


def test_evaluation_resumes_per_configuration(tmp_path):
    out = tmp_path / "ev"
    evaluate("scripted", out, preset="tiny", split="heldout", episodes=3, videos=0, workers=1)
    recs = json.loads((out / "per_config.json").read_text())
    # simulate an interruption after two configurations: the third record and the summary are missing
    (out / "per_config.json").write_text(json.dumps(recs[:2]))
    (out / "summary.json").unlink()
    s = evaluate("scripted", out, preset="tiny", split="heldout", episodes=3, videos=0, workers=1)
    again = json.loads((out / "per_config.json").read_text())
    assert [r["config"] for r in again] == [r["config"] for r in recs]
    assert again[:2] == recs[:2]  # the finished configurations were not re-run (same wall times)
    assert again[2]["episode_seconds"] != recs[2]["episode_seconds"]  # the missing one was
    assert again[2]["score"] == recs[2]["score"]  # deterministic
    assert s["n"] == 3 and s["complete"] is True


def test_foreign_evaluation_directory_is_refused(tmp_path):
    evaluate("noop", tmp_path / "ev", preset="tiny", split="heldout", episodes=1, videos=0, workers=1)
    with pytest.raises(EvaluationError, match="another evaluation.*agent"):
        evaluate("scripted", tmp_path / "ev", preset="tiny", split="heldout", episodes=1, videos=0, workers=1)
    with pytest.raises(EvaluationError, match="configs"):
        evaluate("noop", tmp_path / "ev", preset="tiny", split="heldout", episodes=2, videos=0, workers=1)


def test_batched_evaluation_scores_as_one_episode_at_a_time(bc_checkpoint, tmp_path):
    names = ["heldout-00", "heldout-03", "heldout-07", "heldout-09"]
    solo = evaluate(bc_checkpoint, tmp_path / "solo", preset="tiny", configs=names, videos=1, workers=1)
    both = evaluate(bc_checkpoint, tmp_path / "batch", preset="tiny", configs=names, videos=1, workers=1, batch=3)
    a = json.loads((tmp_path / "solo" / "per_config.json").read_text())
    b = json.loads((tmp_path / "batch" / "per_config.json").read_text())
    assert [r["config"] for r in b] == names and both["n"] == solo["n"] == 4
    assert "batch" not in b[0]["agent_info"] and all(r["agent_info"]["batch"] == 3 for r in b[1:])  # video: alone
    for ra, rb in zip(a, b, strict=True):
        assert rb["steps"] == ra["steps"] == get_preset("tiny").horizon and rb["sim_error"] is None
        # a deterministic policy: the same episode up to the rounding of batched products
        assert rb["score"] == pytest.approx(ra["score"], abs=2e-3)
        assert rb["score"] == pytest.approx(rb["env_normalized_emd"], abs=1e-12)
        xa, xb = (np.load(tmp_path / d / r["final"])["x"] for d, r in (("solo", ra), ("batch", rb)))
        assert np.abs(xa - xb).max() < 1e-3
        # the same actions and roller path recorded both ways
        T = get_preset("tiny").horizon
        assert np.asarray(rb["actions"]).shape == (T, 3) and np.asarray(rb["tool_path"]).shape == (T + 1, 3)
        assert np.abs(np.asarray(ra["actions"]) - np.asarray(rb["actions"])).max() < 2e-2
        assert np.abs(np.asarray(ra["tool_path"]) - np.asarray(rb["tool_path"])).max() < 1e-3
    with pytest.raises(ValueError, match="batch must be ≥ 1"):
        evaluate(bc_checkpoint, tmp_path / "zero", preset="tiny", configs=names, workers=1, batch=0)
    assert not (tmp_path / "zero").exists()  # refused before anything is written


def test_batched_episode_with_a_non_finite_action_fails_alone(bc_checkpoint, monkeypatch):
    from doughlab.evaluation.episodes import EpisodeJob, run_episode_batch
    from doughlab.policies.runner import PolicyRunner

    real = PolicyRunner.act_batch

    def broken(self, obs):  # the second scene's policy output turns NaN at step 2
        a = real(self, obs)
        if self.replans == 3:
            a = a.copy()
            a[1] = np.nan
        return a

    monkeypatch.setattr(PolicyRunner, "act_batch", broken)
    spec = agent_spec(bc_checkpoint)
    recs = run_episode_batch(tuple(EpisodeJob(spec, "tiny", c, 0) for c in ("heldout-01", "heldout-02")))
    assert np.isnan(recs[1]["score"]) and "non-finite action" in recs[1]["sim_error"] and recs[1]["steps"] == 2
    assert np.isfinite(recs[0]["score"]) and recs[0]["sim_error"] is None
    assert recs[0]["steps"] == get_preset("tiny").horizon


def test_rollouts_average_the_evaluations_of_consecutive_seeds(bc_checkpoint, tmp_path):
    kw = dict(preset="tiny", split="heldout", episodes=2, videos=0, workers=1)
    combined = evaluate(bc_checkpoint, tmp_path / "r", seed=3, rollouts=2, **kw)
    singles = [evaluate(bc_checkpoint, tmp_path / f"s{s}", seed=s, **kw) for s in (3, 4)]
    per = [{r["config"]: r["score"] for r in json.loads((tmp_path / f"s{s}" / "per_config.json").read_text())}
           for s in (3, 4)]
    assert combined["seeds"] == [3, 4] and combined["rollouts"] == 2
    for name, row in combined["per_config"].items():
        assert row["scores"] == pytest.approx([per[0][name], per[1][name]], abs=1e-9)
        assert row["mean"] == pytest.approx((per[0][name] + per[1][name]) / 2, abs=1e-9)
        assert row["std"] == pytest.approx(abs(per[0][name] - per[1][name]) / 2, abs=1e-9)
    assert combined["rollout_means"] == pytest.approx([s["score_mean"] for s in singles], abs=1e-9)
    assert json.loads((tmp_path / "r" / "rollouts.json").read_text())["score_mean"] == combined["score_mean"]
    assert evaluate(bc_checkpoint, tmp_path / "r", seed=3, rollouts=2, **kw) == combined  # resumed: nothing new
    with pytest.raises(EvaluationError, match="several rollouts"):
        evaluate(bc_checkpoint, tmp_path / "r", seed=3, **kw)
    with pytest.raises(EvaluationError, match="a single evaluation"):
        evaluate(bc_checkpoint, tmp_path / "s3", seed=3, rollouts=2, **kw)
    with pytest.raises(ValueError, match="rollouts must be a positive integer"):
        evaluate(bc_checkpoint, tmp_path / "x", rollouts=0, **kw)


def test_policy_overrides_are_applied_and_part_of_the_evaluation(bc_checkpoint, tmp_path):
    from doughlab.policies.overrides import OverrideError

    kw = dict(preset="tiny", split="heldout", configs=["heldout-01"], videos=0, workers=1)
    plain = evaluate(bc_checkpoint, tmp_path / "plain", **kw)
    other = evaluate(bc_checkpoint, tmp_path / "elu", overrides={"activation": "elu"}, **kw)
    assert other["label"] == "bc [activation=elu]" and plain["label"] == "bc"
    assert other["score_mean"] != pytest.approx(plain["score_mean"], abs=1e-9)  # the same weights, another net
    ident = json.loads((tmp_path / "elu" / "eval.json").read_text())["agent"]
    assert ident["overrides"] == {"activation": "elu"} and "overrides" not in json.loads(
        (tmp_path / "plain" / "eval.json").read_text())["agent"]
    with pytest.raises(EvaluationError, match="another evaluation"):
        evaluate(bc_checkpoint, tmp_path / "elu", **kw)  # resuming without the override is refused
    with pytest.raises(OverrideError, match="no field 'activaton'"):
        evaluate(bc_checkpoint, tmp_path / "typo", overrides={"activaton": "elu"}, **kw)
    assert not (tmp_path / "typo").exists()  # refused before anything is written
