"""`doughlab calibrate` and the t interval over seeds: variance components, seed-pair nulls, simulated rates."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy import stats
from typer.testing import CliRunner

from doughlab.cli.main import app
from doughlab.evaluation.calibration import calibrate, seed_pair_nulls, simulate, variance_components
from doughlab.evaluation.comparisons import comparisons_markdown, paired_difference
from doughlab.evaluation.stats import seed_t_interval
from doughlab.io import write_json


def _recs(values):
    return [{"config": f"c{i}", "score": float(v)} for i, v in enumerate(values)]


def test_seed_t_interval_is_students_t_over_the_seed_means():
    x = np.array([[0.1, 0.3, np.nan], [0.5, 0.7, 0.6], [0.2, 0.2, 0.2]])
    means = np.array([0.2, 0.6, 0.2])
    half = stats.t.ppf(0.975, 2) * means.std(ddof=1) / math.sqrt(3)
    assert seed_t_interval(x) == pytest.approx((means.mean() - half, means.mean() + half))
    assert seed_t_interval(x[:1]) is None  # one seed: no spread between seeds to estimate
    assert seed_t_interval(np.array([[0.1, 0.2], [np.nan, np.nan]])) is None


def test_two_seeds_that_disagree_resolve_by_the_bootstrap_but_not_by_the_seeds():
    """Seed 0 gains +0.30 on every configuration, seed 1 +0.01: the two-level bootstrap (over 2 seeds) excludes
    0, the t interval over the two seed means (df = 1) does not; the table shows both verdicts."""
    base = [0.1 * i for i in range(10)]
    data = {"a": {"heldout": {0: _recs(np.add(base, 0.30)), 1: _recs(np.add(base, 0.01))}},
            "b": {"heldout": {0: _recs(base), 1: _recs(base)}}}
    d = paired_difference(data, "a", "b", "heldout")
    assert d["resolved"] and d["ci95"][0] > 0
    assert d["resolved_seeds"] is False and d["ci95_seeds"][0] < 0 < d["ci95_seeds"][1]
    table = comparisons_markdown([d], {})
    assert "| yes: A > B |" in table and table.rstrip().endswith("| no |")
    one = paired_difference({"a": {"heldout": {0: _recs(base)}}, "b": {"heldout": {0: _recs(base)}}},
                            "a", "b", "heldout")
    assert one["ci95_seeds"] is None and one["resolved_seeds"] is None
    assert comparisons_markdown([one], {}).rstrip().endswith("| – | – |")


def test_variance_components_recover_the_run_and_cell_spread():
    rng = np.random.default_rng(0)
    n_s, n_c = 400, 30
    x = 0.4 + rng.normal(0, 0.2, (1, n_c)) + rng.normal(0, 0.1, (n_s, 1)) + rng.normal(0, 0.3, (n_s, n_c))
    c = variance_components(x)
    assert c["sd_run"] == pytest.approx(0.1, abs=0.015) and c["sd_cell"] == pytest.approx(0.3, abs=0.01)
    assert (c["seeds"], c["configs"]) == (n_s, n_c)
    x[0, 0] = np.nan  # a failed episode drops its configuration
    assert variance_components(x)["configs"] == n_c - 1
    assert variance_components(x[:1]) is None


def test_seed_pairs_are_compared_as_one_seed_runs():
    per_seed = {0: _recs([0.1, 0.2, 0.3, 0.4]), 1: _recs([0.6, 0.7, 0.8, 0.9]), 2: _recs([0.1, 0.3, 0.3, 0.3])}
    pairs = {tuple(p["seeds"]): p for p in seed_pair_nulls(per_seed, "heldout")}
    assert set(pairs) == {(0, 1), (0, 2), (1, 2)}
    assert pairs[0, 1]["mean"] == pytest.approx(0.5) and pairs[0, 1]["resolved"]  # every configuration +0.5
    assert pairs[0, 2]["mean"] == pytest.approx(0.0) and not pairs[0, 2]["resolved"]


def test_simulated_one_seed_comparisons_miss_the_run_spread_and_the_t_interval_does_not():
    rng = np.random.default_rng(1)
    rows = {r["seeds"]: r for r in simulate(0.3, 0.1, [1, 3], 10, 0.0, 200, rng, n_boot=500)}
    assert rows[1]["bootstrap"]["null"] > 0.5  # σ_run ≫ σ_cell/√10: one seed's CI sees none of it
    assert rows[1]["t_over_seeds"]["null"] is None
    assert rows[3]["t_over_seeds"]["null"] < 0.12  # nominal 0.05
    rows = {r["seeds"]: r for r in simulate(0.0, 0.1, [3], 10, 0.5, 100, rng, n_boot=500)}
    assert rows[3]["bootstrap"]["effect"] > 0.95 and rows[3]["bootstrap"]["null"] < 0.1


def _published(root, seeds: int, rng):
    scores = {"bc": {"heldout": {str(s): {f"c{i}": float(rng.normal(0.3, 0.2)) for i in range(6)}
                                 for s in range(seeds)}, "train": {}},
              "expert": {"heldout": {"0": {f"c{i}": 0.7 for i in range(6)}}, "train": {}}}
    write_json(root / "per_config_scores.json", scores)
    return root


def test_calibrate_a_published_study_and_the_cli_files(tmp_path):
    study = _published(tmp_path / "study", 3, np.random.default_rng(2))
    res = calibrate(study, seeds=(1, 3), effect=0.2, sims=20, n_boot=200)
    assert [(r["method"], r["split"]) for r in res["components"]] == [("bc", "heldout")]  # the expert has one seed
    assert res["components"][0]["seed_pairs"] == 3 and len(res["seed_pair_nulls"]) == 3
    assert [r["seeds"] for r in res["simulation"]["pooled"]["rates"]] == [1, 3]
    assert res["simulation"]["largest_sd_run"]["method"] == "bc"
    out = CliRunner().invoke(app, ["calibrate", str(study), "--seeds", "1,2", "--sims", "10",
                                   "--json", str(tmp_path / "c.json"), "--md", str(tmp_path / "c.md")])
    assert out.exit_code == 0, out.output
    saved = json.loads((tmp_path / "c.json").read_text())
    assert [r["seeds"] for r in saved["simulation"]["pooled"]["rates"]] == [1, 2]
    assert "| bc | heldout | 3 | 6 |" in (tmp_path / "c.md").read_text()


def test_calibrate_refusals_are_one_line(tmp_path):
    one = _published(tmp_path / "one", 1, np.random.default_rng(3))
    for args, needle in ((["calibrate", str(one)], "no method with 2 or more seeds"),
                         (["calibrate", str(one), "--seeds", "1,x"], "--seeds must be"),
                         (["calibrate", str(one), "--seeds", "0"], "seed counts ≥ 1"),
                         (["calibrate", str(tmp_path / "nothing")], "neither a reproduce run")):
        out = CliRunner().invoke(app, args)
        assert out.exit_code == 2 and needle in out.output and "Traceback" not in out.output, (args, out.output)
