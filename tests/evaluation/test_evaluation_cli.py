"""``doughlab evaluate`` / ``doughlab reproduce`` wiring and their error messages."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from doughlab.cli.main import app
from doughlab.evaluation import ReproduceError, reproduce

runner = CliRunner()


def test_evaluate_cli_json_summary(tmp_path):
    r = runner.invoke(app, ["evaluate", "--policy", "oracle", "--out", str(tmp_path / "o"), "--preset", "tiny",
                            "--configs", "heldout-02,heldout-07", "--workers", "1", "--videos", "0", "--json"])
    assert r.exit_code == 0, r.output
    s = json.loads(r.output[r.output.index("{"):])
    assert s["n"] == 2 and s["score_mean"] == 1.0 and s["split"] == "heldout"
    recs = json.loads((tmp_path / "o" / "per_config.json").read_text())
    assert [x["config"] for x in recs] == ["heldout-02", "heldout-07"]


def test_evaluate_cli_errors_name_the_problem(tmp_path):
    r = runner.invoke(app, ["evaluate", "--policy", str(tmp_path / "nope"), "--out", str(tmp_path / "o"),
                            "--preset", "tiny"])
    assert r.exit_code == 2 and "neither a checkpoint directory nor one of" in r.output
    r = runner.invoke(app, ["evaluate", "--policy", "noop", "--out", str(tmp_path / "o"), "--preset", "tiny",
                            "--configs", "train-003"])
    assert r.exit_code == 2 and "not in the heldout split" in r.output
    r = runner.invoke(app, ["evaluate", "--policy", "noop", "--out", str(tmp_path / "o"), "--split", "test"])
    assert r.exit_code == 2 and "split must be" in r.output
    r = runner.invoke(app, ["evaluate", "--policy", "noop", "--out", str(tmp_path / "o"), "--preset", "tiny",
                            "--policy-set", "samples"])
    assert r.exit_code == 2 and "key=value" in r.output
    r = runner.invoke(app, ["evaluate", "--policy", "noop", "--out", str(tmp_path / "o"), "--preset", "tiny",
                            "--policy-set", "samples=16"])
    assert r.exit_code == 2 and "apply to a checkpoint, not to 'noop'" in r.output


def test_reproduce_refuses_a_directory_of_other_settings(tmp_path):
    reproduce(tmp_path / "run", preset="tiny", overrides={"demo_episodes": 4}, stages=(), progress=False)
    reproduce(tmp_path / "run", preset="tiny", seeds=2, overrides={"demo_episodes": 4, "workers": 1}, stages=(),
              progress=False)  # more seeds and other workers are fine
    with pytest.raises(ReproduceError, match=r"other settings \(demo_episodes: 4 → 5\)"):
        reproduce(tmp_path / "run", preset="tiny", overrides={"demo_episodes": 5}, stages=(), progress=False)
    r = runner.invoke(app, ["reproduce", "--preset", "tiny", "--out", str(tmp_path / "run"), "--set", "demo_episodes=6",
                            "--stages", "", "--quiet"])
    assert r.exit_code == 2 and "other settings" in r.output
    r = runner.invoke(app, ["reproduce", "--preset", "tiny", "--out", str(tmp_path / "x"), "--set", "bogus=1"])
    assert r.exit_code == 2 and "unknown reproduce setting 'bogus'" in r.output


def test_reproduce_rerun_may_add_methods_not_drop_them(tmp_path):
    run = tmp_path / "run"
    base = {"demo_episodes": 4, "methods": "bc,expert"}
    reproduce(run, preset="tiny", overrides=base, stages=(), progress=False)
    reproduce(run, preset="tiny", overrides={**base, "methods": "expert,bc,ibc-dfo"}, stages=(), progress=False)
    recorded = json.loads((run / "settings.json").read_text())["settings"]
    assert recorded["methods"] == ["expert", "bc", "ibc-dfo"] and recorded["demo_episodes"] == 4
    with pytest.raises(ReproduceError, match=r"other settings \(methods: \['expert', 'bc', 'ibc-dfo'\] → \['bc'\]\)"):
        reproduce(run, preset="tiny", overrides={**base, "methods": "bc"}, stages=(), progress=False)
    with pytest.raises(ReproduceError, match=r"other settings \(demo_episodes: 4 → 5\)"):  # growth excuses only methods
        reproduce(run, preset="tiny", overrides={"demo_episodes": 5, "methods": "expert,bc,ibc-dfo,sac"}, stages=(),
                  progress=False)
    assert json.loads((run / "settings.json").read_text())["settings"]["methods"] == ["expert", "bc", "ibc-dfo"]
