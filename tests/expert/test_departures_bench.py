"""`doughlab bench departures`: rows per (variant, configuration), paired differences, resume, CLI errors."""

from __future__ import annotations

import json
import math

from typer.testing import CliRunner

from doughlab.bench.departures import run_departures_bench, summarize
from doughlab.cli.main import app


def test_departures_rows_summary_and_resume(tmp_path):
    path = tmp_path / "dep.json"
    out = run_departures_bench("tiny", ("base", "vertical-half"), train=1, heldout=0, sigmas=(0.3,), draws=1,
                               json_path=path)
    rows = out["rows"]
    assert sorted(r["variant"] for r in rows) == ["base", "vertical-half"]
    assert {r["config"] for r in rows} == {"train-000"}
    for r in rows:
        assert math.isfinite(r["score"]) and r["score"] >= r["warm_start_score"] - 1e-9  # warm start among the kept
        assert len(r["noisy_scores"]["0.3"]) == 1 and r["support_nodes"] > 0
    half = out["variants"]["vertical-half"]
    base = {r["variant"]: r for r in rows}
    assert half["expert_score_vs_base"]["mean"] == (base["vertical-half"]["score"] - base["base"]["score"])
    assert out["variants"]["base"]["expert_score_vs_base"] is None
    assert json.loads(path.read_text())["rows"] == rows and out["host"]["cpu_count"] >= 1
    again = run_departures_bench("tiny", ("base", "vertical-half"), train=1, heldout=0, sigmas=(0.3,), draws=1,
                                 json_path=path)
    assert again["rows"] == rows  # nothing re-run: every item was in the file


def test_summary_noise_loss_is_score_minus_noisy_mean():
    rows = [{"variant": "base", "config": "c", "split": "train", "score": 0.5, "warm_start_score": 0.2,
             "expert_seconds": 1.0, "support_nodes": 3, "noisy_scores": {"0.1": [0.4, 0.2]}}]
    s = summarize(rows)["base"]
    assert abs(s["score_lost_to_noise"]["0.1"] - 0.2) < 1e-12 and math.isnan(s["expert_score_heldout"])


def test_cli_refuses_unknown_variant_in_one_line():
    res = CliRunner().invoke(app, ["bench", "departures", "--variants", "base,bogus"], env={"DOUGHLAB_DEBUG": ""})
    assert res.exit_code == 2 and res.output.strip().startswith("error: unknown variant 'bogus'"), res.output
    assert len(res.output.strip().splitlines()) == 1
