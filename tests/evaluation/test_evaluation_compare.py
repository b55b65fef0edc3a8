"""`doughlab compare`: paired differences between two reproduce runs, the settings that differ, refusals."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from doughlab.cli.main import app
from doughlab.evaluation.compare import compare_markdown, compare_runs
from doughlab.evaluation.context import ReproduceError
from doughlab.io import write_json


def _run(root, settings: dict, scores: dict[str, dict[int, dict[str, list[float]]]]):
    """A run directory: ``scores[method][seed][split]`` = one score per configuration c0, c1, …"""
    write_json(root / "settings.json", {"settings": settings})
    for m, per_seed in scores.items():
        for sd, splits in per_seed.items():
            for split, vals in splits.items():
                d = root / "eval" / m / f"seed{sd}" / split
                write_json(d / "per_config.json", [{"config": f"c{i}", "score": v} for i, v in enumerate(vals)])
                write_json(d / "summary.json", {"n": len(vals)})
    return root


def test_paired_difference_per_method_and_split_with_the_settings_that_differ(tmp_path):
    a = _run(tmp_path / "a", {"train_epochs": 6.0, "batch_size": 32},
             {"bc": {0: {"heldout": [0.1, 0.2, 0.3], "train": [0.5, 0.5, 0.5]},
                     1: {"heldout": [0.0, 0.4, 0.2], "train": [0.4, 0.4, 0.4]}},
              "expert": {0: {"heldout": [0.6, 0.6, 0.6]}}})
    b = _run(tmp_path / "b", {"train_epochs": 24.0, "batch_size": 32},
             {"bc": {0: {"heldout": [0.3, 0.4, -3.0], "train": [0.5, 0.5, 0.5]},  # -3 is floored at -1
                     2: {"heldout": [0.9, 0.9, 0.9]}}})  # seed 2 is in B only: not paired
    res = compare_runs(a, b)
    assert res["settings_differ"] == {"train_epochs": [6.0, 24.0]}
    rows = {(r["method"], r["split"]): r for r in res["rows"]}
    assert set(rows) == {("bc", "heldout"), ("bc", "train")}  # the expert is in A only
    h = rows["bc", "heldout"]
    assert h["n"] == 3 and h["seeds"] == 1  # seed 0 only
    assert h["a_mean"] == pytest.approx(0.2) and h["b_mean"] == pytest.approx((0.3 + 0.4 - 1.0) / 3)
    assert h["mean"] == pytest.approx(np.mean([0.2, 0.2, -1.3]))
    assert rows["bc", "train"]["mean"] == 0 and not rows["bc", "train"]["resolved"]


def test_a_published_study_pairs_with_a_run(tmp_path):
    """``doughlab publish``'s per_config_scores.json stands in for the run directory that is gone."""
    a = _run(tmp_path / "a", {"expert_iterations": None},
             {"bc": {0: {"heldout": [0.1, 0.2], "train": [0.5, 0.5]}, 1: {"heldout": [0.3, 0.3]}}})
    pub = tmp_path / "published"
    write_json(pub / "settings.json", {"settings": {"expert_iterations": 20}})
    write_json(pub / "per_config_scores.json", {"bc": {"heldout": {"0": {"c0": 0.4, "c1": 0.1},
                                                                   "1": {"c0": 0.5, "c1": None}}, "train": {}}})
    res = compare_runs(a, pub)
    assert res["settings_differ"] == {"expert_iterations": [None, 20]}
    # a setting one side predates is read at its default, not as None
    write_json(pub / "settings.json", {"settings": {"expert_iterations": None, "eval_checkpoint": "last"}})
    assert compare_runs(a, pub)["settings_differ"] == {"eval_checkpoint": ["best", "last"]}
    write_json(pub / "settings.json", {"settings": {"expert_iterations": 20}})
    (row,) = res["rows"]  # no training split in the published one
    assert (row["method"], row["split"], row["seeds"]) == ("bc", "heldout", 2)
    assert row["a_mean"] == pytest.approx(0.225) and row["b_mean"] == pytest.approx(1.0 / 3)
    (pub / "settings.json").unlink()  # published before settings.json was kept: the difference is unknown
    res = compare_runs(a, pub)
    assert res["settings_differ"] is None and len(res["rows"]) == 1
    assert "Settings that differ: unknown" in compare_markdown(res)
    write_json(pub / "per_config_scores.json", {"bc": {"heldout": {"zero": {"c0": 0.4}}}})
    with pytest.raises(ReproduceError, match="per_config_scores.json: malformed"):
        compare_runs(a, pub)


def test_refusals_name_the_problem(tmp_path):
    a = _run(tmp_path / "a", {}, {"bc": {0: {"heldout": [0.1]}}})
    b = _run(tmp_path / "b", {}, {"sac": {0: {"heldout": [0.1]}}})
    with pytest.raises(ReproduceError, match="neither a reproduce run directory"):
        compare_runs(tmp_path / "missing", a)
    with pytest.raises(ReproduceError, match="no finished evaluation of a common method"):
        compare_runs(a, b)
    with pytest.raises(ReproduceError, match=r"not evaluated in both runs: bc .*\['sac'\]"):
        compare_runs(a, b, ["bc"])


def test_cli_writes_json_and_markdown(tmp_path):
    a = _run(tmp_path / "a", {"seedling": 1}, {"bc": {0: {"heldout": [0.1, 0.3]}}})
    b = _run(tmp_path / "b", {"seedling": 2}, {"bc": {0: {"heldout": [0.2, 0.5]}}})
    out = tmp_path / "out" / "cmp.json"
    res = CliRunner().invoke(app, ["compare", str(a), str(b), "--methods", "bc", "--json", str(out),
                                   "--md", str(tmp_path / "out" / "cmp.md")])
    assert res.exit_code == 0, res.output
    assert "| bc | heldout | 0.200 | 0.350 | +0.150" in res.output and "`seedling` 1 → 2" in res.output
    assert json.loads(out.read_text())["rows"][0]["mean"] == pytest.approx(0.15)
    assert (tmp_path / "out" / "cmp.md").read_text().startswith("A = ")
    bad = CliRunner().invoke(app, ["compare", str(a), str(tmp_path / "none")])
    assert bad.exit_code == 2 and "error: " in bad.output and "Traceback" not in bad.output
    assert "With 1 seed(s) paired the bootstrap CI leaves out all" in res.output  # bc has one seed here


def test_one_run_compares_its_own_rows_with_both_intervals(tmp_path):
    """``doughlab compare RUN``: the study's pairs (IBC-Langevin − IBC-DFO, …) from its episode scores, each with the
    bootstrap CI and the t interval over seeds."""
    base = [0.1, 0.5, 0.3, 0.7]
    run = _run(tmp_path / "a", {}, {
        "ibc-langevin": {0: {"heldout": [v + 0.2 for v in base]}, 1: {"heldout": [v + 0.21 for v in base]}},
        "ibc-dfo": {0: {"heldout": base}, 1: {"heldout": base}},
        "sac": {0: {"heldout": base}}})
    res = CliRunner().invoke(app, ["compare", str(run), "--json", str(tmp_path / "own.json")])
    assert res.exit_code == 0, res.output
    rows = json.loads((tmp_path / "own.json").read_text())["rows"]
    assert [(r["a"], r["b"], r["split"]) for r in rows] == [("ibc-langevin", "ibc-dfo", "heldout")]
    assert rows[0]["mean"] == pytest.approx(0.205) and rows[0]["resolved"] and rows[0]["resolved_seeds"]
    row = "| ibc-langevin − ibc-dfo | heldout | +0.20 [+0.20, +0.21] | 8 | yes: A > B | [+0.14, +0.27] | yes: A > B |"
    assert row in res.output  # t over the seed means 0.20, 0.21 (df = 1)
    none = CliRunner().invoke(app, ["compare", str(run), "--methods", "sac"])
    assert none.exit_code == 2 and "no pair of the study's rows" in none.output


def test_float_rounding_is_a_tie_not_a_resolved_difference(tmp_path):
    """The same scores summed in another order differ by ~1e-17: no interval resolves that (a t over three equal
    per-seed differences would)."""
    x = 0.1 + 0.2  # 0.30000000000000004
    a = _run(tmp_path / "a", {}, {"sac": {sd: {"train": [0.3, 0.5]} for sd in range(3)}})
    b = _run(tmp_path / "b", {}, {"sac": {sd: {"train": [x, 0.5]} for sd in range(3)}})
    row = compare_runs(a, b)["rows"][0]
    assert row["mean"] == 0 and row["ci95"] == [0, 0] and row["ci95_seeds"] == [0, 0]
    assert not row["resolved"] and not row["resolved_seeds"]
