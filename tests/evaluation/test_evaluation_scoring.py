"""The common scoring path: oracle scores exactly 1, no-op ≈ 0, and the score is the env's own metric."""

from __future__ import annotations

import json
import math

import imageio.v3 as iio
import numpy as np
import pytest

from doughlab.evaluation import AgentError, evaluate, score_final
from doughlab.evaluation.agents import agent_spec, resolve_checkpoint
from doughlab.evaluation.episodes import EpisodeJob, run_episode
from doughlab.evaluation.scoring import initial_cloud, target_cloud
from doughlab.tasks import get_preset, load_config


def test_score_final_is_one_at_the_target_and_zero_at_the_start():
    cfg = load_config("heldout-03")
    p = get_preset("tiny")
    assert score_final(cfg, p, target_cloud(cfg, p))["score"] == 1.0
    s0 = score_final(cfg, p, initial_cloud(cfg, p))
    assert s0["score"] == 0.0 and s0["emd"] == s0["emd_initial"] > 0.05
    # a dough moved away from the target scores below 0: 1 − D(P_T)/D(P_0)
    far = initial_cloud(cfg, p) - np.r_[cfg.target_center - cfg.dough_center][None] * np.array([1, 0, 1])
    s = score_final(cfg, p, far)
    assert s["score"] < 0 and math.isclose(s["score"], 1 - s["emd"] / s["emd_initial"], rel_tol=1e-12)


def test_score_final_rejects_wrong_shape_and_marks_nan_as_failed():
    cfg = load_config("heldout-00")
    with pytest.raises(ValueError, match="shape"):
        score_final(cfg, "tiny", np.zeros((10, 3)))
    bad = initial_cloud(cfg, "tiny").copy()
    bad[3, 1] = np.nan
    assert math.isnan(score_final(cfg, "tiny", bad)["score"])


def test_oracle_scores_one_and_noop_zero_through_the_evaluation(tmp_path):
    oracle = evaluate("oracle", tmp_path / "oracle", preset="tiny", split="heldout", episodes=3, videos=0, workers=1)
    noop = evaluate("noop", tmp_path / "noop", preset="tiny", split="train", episodes=3, videos=0, workers=1)
    assert oracle["n"] == 3 and oracle["score_mean"] == 1.0 and oracle["score_std"] == 0.0
    assert noop["n"] == 3 and abs(noop["score_mean"]) < 0.005 and noop["score_max"] < 0.005
    recs = json.loads((tmp_path / "noop" / "per_config.json").read_text())
    assert [r["config"] for r in recs] == ["train-000", "train-061", "train-122"]
    for r in recs:  # the no-op's score is the env's own metric on the same final state
        assert r["score"] == pytest.approx(r["env_normalized_emd"], abs=1e-12)
        assert r["steps"] == get_preset("tiny").horizon and r["sim_error"] is None


def test_scripted_episode_matches_env_metric_and_writes_video(tmp_path):
    job = EpisodeJob(agent=agent_spec("scripted"), preset="tiny", config="heldout-01", seed=0,
                     video=str(tmp_path / "v.mp4"), video_size=96)
    rec = run_episode(job)
    T = get_preset("tiny").horizon
    assert rec["score"] == pytest.approx(rec["env_normalized_emd"], abs=1e-12)
    assert 0.1 < rec["score"] < 1.0  # the scripted press-and-roll moves dough towards the target
    assert rec["_final"].shape == (get_preset("tiny").n_particles, 3)
    # the record keeps the episode's actions (the scripted plan, to the record's 4 decimals) and the roller's path
    from doughlab.tasks.scripted import scripted_actions

    plan = np.clip(np.asarray(scripted_actions(load_config("heldout-01"), "tiny")), -1, 1)
    assert np.abs(np.asarray(rec["actions"]) - plan).max() <= 5e-5
    path = np.asarray(rec["tool_path"])
    assert path.shape == (T + 1, 3) and np.abs(np.diff(path, axis=0)).max() > 0  # the roller moved
    frames = iio.imread(rec["video_file"])
    assert frames.shape == (T + 1, 96, 96, 3)
    assert not list(tmp_path.glob(".*partial*"))


def test_bad_policy_names_are_refused_clearly(tmp_path):
    with pytest.raises(AgentError, match="neither a checkpoint directory nor one of"):
        agent_spec(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(AgentError, match="holds no policy checkpoint"):
        resolve_checkpoint(tmp_path / "empty")


def test_non_finite_action_fails_the_episode_not_the_evaluation():
    import json
    from dataclasses import asdict

    from doughlab.evaluation import agents, summarize_records

    class NanAgent(agents.NoopAgent):
        def plan(self, config, preset):
            a = np.zeros((preset.horizon, 3))
            a[3, 1] = np.nan
            return a

    spec = agents.AgentSpec(kind="noop", label="nan-test")
    agents._CACHE.agents[json.dumps(asdict(spec), sort_keys=True)] = NanAgent()
    rec = run_episode(EpisodeJob(agent=spec, preset="tiny", config="heldout-00", seed=0))
    assert math.isnan(rec["score"]) and rec["steps"] == 3 and "non-finite action" in rec["sim_error"]
    ok = run_episode(EpisodeJob(agent=agent_spec("scripted"), preset="tiny", config="heldout-00", seed=0))
    s = summarize_records([rec, ok])
    assert s["n"] == 2 and s["n_failed"] == 1 and s["score_mean"] == pytest.approx(ok["score"])
