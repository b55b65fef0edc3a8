"""`doughlab demos generate | info | view` on real (tiny, 1-iteration) expert demonstrations."""

import json

import imageio.v3 as iio
import pytest
from typer.testing import CliRunner

from doughlab.cli.main import app
from doughlab.data import DemoStore
from doughlab.data.demos import demo_jobs


def test_generate_info_view_and_resume(tmp_path):
    out = tmp_path / "demos"
    runner = CliRunner()
    args = ["demos", "generate", "--preset", "tiny", "--episodes", "2", "--out", str(out), "--workers", "1",
            "--iterations", "1"]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    with DemoStore(out) as store:
        assert store.n_episodes == 2 and store.n_steps == 20
        first = [store.episode(i).arrays["action"].copy() for i in range(2)]
        names = [store.meta(i)["config_name"] for i in range(2)]
    assert names == [j.args.config["name"] for j in demo_jobs("tiny", episodes=2)]
    # rerun with more episodes: the two finished ones are kept, one is added
    res = runner.invoke(app, [*args[:5], "3", *args[6:]])
    assert res.exit_code == 0, res.output
    with DemoStore(out) as store:
        assert store.n_episodes == 3
        assert all((store.episode(i).arrays["action"] == first[i]).all() for i in range(2))
    info = json.loads(runner.invoke(app, ["demos", "info", str(out), "--json"]).output)
    assert info["episodes"] == 3 and info["steps"] == 30 and -1 <= info["expert_score_mean"] <= 1
    video = tmp_path / "ep1.gif"
    res = runner.invoke(app, ["demos", "view", str(out), "--episode", "1", "--out", str(video)])
    assert res.exit_code == 0, res.output
    frames = iio.imread(video, index=None)
    assert frames.shape[0] == 11 and frames.shape[-1] in (3, 4)


def test_view_of_a_missing_store_fails_clearly(tmp_path):
    res = CliRunner().invoke(app, ["demos", "view", str(tmp_path / "nope"), "--out", str(tmp_path / "v.gif")])
    assert res.exit_code == 2 and "error" in res.output


@pytest.mark.parametrize("option, value, message", [
    ("--lr", "0", "lr must be a finite number > 0"), ("--lr", "inf", "lr must be a finite number > 0"),
    ("--iterations", "-2", "iterations and score_every must be ≥ 0"),
    ("--softness", "-1", "softness must be a finite number ≥ 0"),
    ("--emd-weight", "-1", "emd_weight must be a finite number ≥ 0"),
    ("--episodes", "0", "--episodes must be ≥ 1"), ("--split", "nope", "--split must be train or heldout"),
    ("--batch", "0", "--batch must be ≥ 1")])
def test_a_bad_generation_option_is_one_error_line(tmp_path, option, value, message):
    res = CliRunner().invoke(app, ["demos", "generate", "--preset", "tiny", "--episodes", "1", "--out",
                                   str(tmp_path / "d"), option, value])
    assert res.exit_code == 2 and message in res.output
    assert "Traceback" not in res.output and not (tmp_path / "d").exists()
