"""Did the budget suffice: each run classified from its learning curve (plateau stop, budget-bound, first pick)."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from doughlab.cli.main import app
from doughlab.evaluation.convergence import add_evaluated_scores, convergence, convergence_markdown, run_convergence


def _curve(val, best, steps, budget):
    return {"val": [[s, v] for s, v in val], "best": {"step": best}, "steps": steps, "budget_steps": budget}


def test_a_run_is_budget_bound_plateau_stopped_or_picked_at_its_first_validation():
    rising = _curve([(100, 0.1), (200, 0.3), (300, 0.5)], best=300, steps=300, budget=300)
    early = _curve([(100, 0.4), (200, 0.1), (300, 0.2)], best=100, steps=300, budget=600)
    past = _curve([(100, 0.1), (200, 0.6), (300, 0.5)], best=200, steps=300, budget=300)
    r = run_convergence(rising)
    assert r == {"stopped_by": "budget", "best_step": 300, "steps": 300, "budget_steps": 300, "best_fraction": 1.0,
                 "best_at_end": True, "best_at_first": False, "val_score": None, "max_swing": 0.2}
    e = run_convergence(early)
    assert e["stopped_by"] == "plateau" and e["best_at_first"] and not e["best_at_end"]
    assert abs(e["best_fraction"] - 1 / 3) < 1e-3
    p = run_convergence(past)
    assert p["stopped_by"] == "budget" and not p["best_at_end"] and not p["best_at_first"]
    # a best checkpoint just before a short final interval is at the end; one a full interval earlier is not
    assert run_convergence(_curve([(100, 0.1), (200, 0.5), (210, 0.4)], best=200, steps=210, budget=210))["best_at_end"]
    assert not run_convergence(_curve([(100, 0.5), (200, 0.1), (210, 0.4)], best=100, steps=210, budget=210))[
        "best_at_end"]
    # no validation (an MSE-chosen or unvalidated run) or no kept checkpoint: not classified
    assert run_convergence({"val": [], "best": {"step": 5}, "steps": 5}) is None
    assert run_convergence({"val": [[5, 0.1]], "best": None, "steps": 5}) is None

    conv = convergence({"bc": {"0": rising, "1": early, "2": past}, "sac": {"0": {"val": []}}})
    assert set(conv) == {"bc"}  # a method without classified runs is left out
    c = conv["bc"]
    assert (c["runs"], c["plateau"], c["budget_bound"], c["best_at_first"]) == (3, 1, 1, 1)
    # a plateau-stopped run whose best is its last validation is not budget-bound
    stopped_at_best = _curve([(100, 0.1), (200, 0.3)], best=200, steps=200, budget=400)
    assert convergence({"x": {"0": stopped_at_best}})["x"]["budget_bound"] == 0
    md = convergence_markdown(conv, {"bc": "Explicit BC"})
    assert "| Explicit BC | 3 | 1 | 1 | 1 | 300/300, 100/300, 200/300 | 0.20 / 0.30 / 0.50 |" in md
    assert run_convergence(_curve([(100, 0.1)], best=100, steps=100, budget=100))["max_swing"] is None
    assert convergence_markdown({}, {}) == ""


def test_the_kept_checkpoints_validation_score_beside_its_evaluated_scores():
    curve = _curve([(100, 0.2), (200, 0.6)], best=200, steps=200, budget=200)
    curve["best"]["score"] = 0.6
    other = _curve([(100, 0.5), (200, 0.1)], best=100, steps=200, budget=400)
    other["best"]["score"] = 0.5
    conv = convergence({"bc": {"0": curve, "1": other}})
    scores = {"bc": {"heldout": {"0": {"h0": 0.4, "h1": -3.0, "h2": None}, "1": {"h0": 0.3}},
                     "train": {"0": {"t0": 0.5}}}}
    add_evaluated_scores(conv, scores)
    r0, r1 = conv["bc"]["per_seed"]["0"], conv["bc"]["per_seed"]["1"]
    assert r0["val_score"] == 0.6 and abs(r0["heldout_mean"] - (0.4 - 1.0) / 2) < 1e-12  # floored at −1, failed out
    assert r0["train_mean"] == 0.5 and r1["train_mean"] is None
    assert abs(conv["bc"]["val_optimism"] - ((0.6 + 0.3) + (0.5 - 0.3)) / 2) < 1e-12
    assert "| validation − held-out score (mean) |" in convergence_markdown(conv, {})
    assert "+0.55 |" in convergence_markdown(conv, {})


def test_convergence_cli_reads_a_study_and_names_a_bad_one(tmp_path):
    study = tmp_path / "study"
    study.mkdir()
    curves = {"ibc-dfo": {"0": _curve([(100, 0.1), (200, 0.4)], best=200, steps=200, budget=200),
                          "1": _curve([(100, 0.3), (200, 0.1)], best=100, steps=200, budget=400)}}
    (study / "training_logs.json").write_text(json.dumps(curves))
    (study / "results.json").write_text(json.dumps({"ibc-dfo": {"label": "IBC (grad-free, DFO)"}, "_meta": {}}))
    r = CliRunner().invoke(app, ["convergence", str(study), "--json", str(tmp_path / "c.json")])
    assert r.exit_code == 0, r.output
    assert "| IBC (grad-free, DFO) | 2 | 1 | 1 | 1 | 200/200, 100/200 |" in r.output
    saved = json.loads((tmp_path / "c.json").read_text())
    assert saved["ibc-dfo"]["per_seed"]["1"]["stopped_by"] == "plateau"
    r = CliRunner().invoke(app, ["convergence", str(tmp_path / "nowhere")])
    assert r.exit_code == 2 and "training_logs.json does not exist" in r.output
    (study / "training_logs.json").write_text(json.dumps({"bc": [1, 2]}))
    r = CliRunner().invoke(app, ["convergence", str(study)])
    assert r.exit_code == 2 and "is not {method: {seed: learning curve}}" in r.output
    bad_curve = {"val": [[1]], "best": {"step": 1}, "steps": 1}  # a validation without its score
    (study / "training_logs.json").write_text(json.dumps({"bc": {"0": bad_curve}}))
    r = CliRunner().invoke(app, ["convergence", str(study)])
    assert r.exit_code == 2 and "malformed learning curve" in r.output
    (study / "training_logs.json").write_text("{")
    r = CliRunner().invoke(app, ["convergence", str(study)])
    assert r.exit_code == 2 and "is not valid JSON" in r.output
