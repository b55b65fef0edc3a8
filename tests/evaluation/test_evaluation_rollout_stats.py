"""Closed-loop statistics of the evaluation records' actions and roller paths (`doughlab rollout-stats`)."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from doughlab.cli.main import app
from doughlab.evaluation.evaluate import EvaluationError
from doughlab.evaluation.rollout_stats import rollout_stats


def _write(run, method, seed, split, records):
    d = run / "eval" / method / f"seed{seed}" / split
    d.mkdir(parents=True)
    (d / "per_config.json").write_text(json.dumps(records))


def _rec(config, actions, path):
    return {"config": config, "score": 0.5, "actions": actions, "tool_path": path}


@pytest.fixture
def run(tmp_path):
    expert_path = [[0.0, 0.0, 0.1], [0.1, 0.0, 0.1], [0.2, 0.0, 0.1]]
    _write(tmp_path, "expert", 0, "train", [_rec("train-000", [[1.0, 0, 0], [1.0, 0, 0]], expert_path)])
    # roll +0.5 then −0.5 (a flip), yaw 0 then 2.0 (clipped to the bound), the path 0.3 off in y at the end
    learner = _rec("train-000", [[0.5, 0.0, 0.0], [-0.5, 2.0, 0.0]], [[0, 0, 0.1], [0.1, 0.0, 0.1], [0.2, 0.3, 0.1]])
    _write(tmp_path, "bc", 0, "train", [learner])
    _write(tmp_path, "bc", 1, "train", [dict(learner, actions=[[0.5, 0.0, 0.0], [0.5, 0.0, 0.0]])])
    _write(tmp_path, "bc", 0, "heldout", [{"config": "heldout-00", "score": 0.1}])  # an old record: left out
    return tmp_path


def test_statistics_are_the_hand_computed_ones(run):
    stats = rollout_stats(run)
    bc = stats["bc"]["train"]
    assert bc["episodes"] == 2 and bc["vs_expert"] == 2 and "heldout" not in stats["bc"]
    assert bc["step_change"] == [0.5, 1.0, 0.0]  # seed 0: |−1|, |2|; seed 1: 0, 0
    assert bc["sign_flips"] == [0.5, 0.0, 0.0]
    assert bc["at_bound"] == [0.0, 0.25, 0.0]  # one of the four steps at the yaw bound
    assert bc["action_gap"] == [0.75, 0.5, 0.0]  # roll: seed 0 (0.5 + 1.5)/2, seed 1 0.5; yaw: (0 + 2)/2 and 0
    assert bc["path_gap"] == [0.0, 0.0, 0.3] and bc["path_gap_final"] == 0.3 and bc["path_gap_mean"] == 0.1
    assert stats["expert"]["train"]["at_bound"] == [1.0, 0.0, 0.0] and "path_gap" not in stats["expert"]["train"]
    with pytest.raises(EvaluationError, match="no evaluation of 'sac'"):
        rollout_stats(run, ["sac"])


def test_cli_and_a_run_without_actions(run, tmp_path):
    out = tmp_path / "stats.json"
    png = tmp_path / "gap.png"
    r = CliRunner().invoke(app, ["rollout-stats", str(run), "--methods", "bc", "--json", str(out), "--plot", str(png)])
    assert r.exit_code == 0, r.output
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "| bc | train | 2 |" in r.output and list(json.loads(out.read_text())) == ["bc"]
    empty = tmp_path / "empty"
    _write(empty, "bc", 0, "train", [{"config": "train-000", "score": 0.2}])
    r = CliRunner().invoke(app, ["rollout-stats", str(empty)])
    assert r.exit_code == 2 and "no evaluation record holds actions" in r.output
    assert np.isfinite(json.loads(out.read_text())["bc"]["train"]["path_gap_mean"])


def test_the_expert_from_another_run(run, tmp_path):
    other = tmp_path / "ablation"
    learner = json.loads((run / "eval" / "bc" / "seed0" / "train" / "per_config.json").read_text())
    _write(other, "bc", 0, "train", learner)
    alone = rollout_stats(other)
    assert "path_gap" not in alone["bc"]["train"]  # no expert in the ablation run
    borrowed = rollout_stats(other, expert_run=run)["bc"]["train"]
    assert borrowed["path_gap"] == [0.0, 0.0, 0.3] and borrowed["vs_expert"] == 1
    with pytest.raises(EvaluationError, match="no expert evaluation"):
        rollout_stats(other, expert_run=other)
