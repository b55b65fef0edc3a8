"""`doughlab demos generate --batch` and `doughlab bench expert --batch` on tiny, 1-iteration experts."""

import json

import numpy as np
from typer.testing import CliRunner

from doughlab.cli.main import app
from doughlab.data import DemoStore
from doughlab.data.demos import demo_jobs
from doughlab.expert import env_score


def test_generate_batched_demos_and_resume(tmp_path):
    runner = CliRunner()
    base = ["demos", "generate", "--preset", "tiny", "--workers", "1", "--iterations", "1"]
    one, two = tmp_path / "one", tmp_path / "batched"
    assert runner.invoke(app, [*base, "--episodes", "3", "--out", str(one)]).exit_code == 0
    res = runner.invoke(app, [*base, "--episodes", "2", "--out", str(two), "--batch", "2"])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, [*base, "--episodes", "3", "--out", str(two), "--batch", "2"])  # resume: adds 1
    assert res.exit_code == 0, res.output
    assert '"skipped": 2' in res.output and '"written": 1' in res.output
    with DemoStore(one) as a, DemoStore(two) as b:
        assert b.episode_keys == a.episode_keys == [j.key for j in demo_jobs("tiny", episodes=3)]
        assert [b.meta(i)["batch"] for i in range(3)] == [2, 2, 1]
        for i in range(3):
            ma, mb = a.meta(i), b.meta(i)
            assert mb["config_name"] == ma["config_name"]
            assert np.allclose(b.episode(i).arrays["action"], a.episode(i).arrays["action"], atol=1e-4)
            assert abs(mb["expert_score"] - ma["expert_score"]) < 2e-3
            assert mb["expert_score"] == env_score(mb["config"], b.episode(i).arrays["action"], "tiny")
    assert runner.invoke(app, [*base, "--episodes", "1", "--out", str(two), "--batch", "0"]).exit_code == 2


def test_bench_expert_batched_against_one_at_a_time(tmp_path):
    out = tmp_path / "expert.json"
    res = CliRunner().invoke(app, ["bench", "expert", "--preset", "tiny", "--configs", "2", "--batch", "2",
                                   "--iterations", "1", "--score-every", "1", "--json", str(out)])
    assert res.exit_code == 0, res.output
    d = json.loads(out.read_text())
    assert d["complete"] and d["batch"] == 2 and d["configs"] == 2 and d["iterations"] == 1
    assert d["seconds_per_demo"] > 0 and d["seconds_per_demo_one_at_a_time"] > 0
    assert d["host"]["cpu_count"] >= 1  # the machine it ran on
    assert d["score_max_abs_diff"] < 2e-3
    assert abs(d["score_mean"] - d["score_mean_one_at_a_time"]) < 2e-3
    for row in d["rows"]:
        assert [it for it, _ in row["batched"]["score_curve"]] == [0, 1]
        assert row["batched"]["score"] == max(s for _, s in row["batched"]["score_curve"])
    assert len(d["mean_score_curve"]) == 2
    # scored at every iteration: what sparser scoring would have kept (here T = 1: the best of 0 and 1 for every k)
    kept = d["sparser_scoring"]
    assert set(kept) == {f"T1_every{k}" for k in range(1, 6)}
    assert kept["T1_every3"]["per_config"] == [r["batched"]["score"] for r in d["rows"]]
