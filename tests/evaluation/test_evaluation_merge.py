"""`doughlab merge`: parts of one study that ran other seeds give the table of the whole; refusals."""

from __future__ import annotations

import json
from dataclasses import asdict

import numpy as np
import pytest
from typer.testing import CliRunner

from doughlab.cli.main import app
from doughlab.evaluation.context import ReproduceError
from doughlab.evaluation.merge import merge_studies
from doughlab.evaluation.methods import REGISTRY
from doughlab.evaluation.settings import reproduce_settings
from doughlab.evaluation.tables import build_results
from doughlab.io import read_json, write_json

METHODS = ("expert", "bc", "ibc-dfo", "scripted")
HELDOUT = [f"heldout-{i:02d}" for i in range(4)]
TRAIN = ["train-000", "train-042", "train-080"]


def _scores(seeds: list[int], rng: np.random.Generator) -> dict:
    """``{method: {split: {seed: {config: score}}}}``; the seedless methods at seed 0 with fixed scores."""
    out = {}
    for m in METHODS:
        seedless = REGISTRY[m].seedless
        out[m] = {split: {str(sd): {c: (0.7 - 0.01 * i if seedless else float(rng.uniform(-0.2, 0.8)))
                                    for i, c in enumerate(names)} for sd in ([0] if seedless else seeds)}
                  for split, names in (("heldout", HELDOUT), ("train", TRAIN))}
    return out


def _part(root, seeds: list[int], scores: dict, **settings_overrides) -> object:
    """A published study (per_config_scores.json, run.json, training_logs.json) of ``seeds``."""
    s = asdict(reproduce_settings("tiny", {"methods": ",".join(METHODS), **settings_overrides}))
    write_json(root / "per_config_scores.json", scores)
    write_json(root / "training_logs.json",
               {m: {str(sd): {"loss": [[1, 1.0], [2, 0.5]], "val": [[2, 0.3]], "best": {"step": 2, "score": 0.3},
                              "steps": 2, "budget_steps": 4} for sd in seeds} for m in ("bc", "ibc-dfo")})
    write_json(root / "run.json", {
        "preset": "tiny", "seeds": seeds, "settings": s, "expert_settings": {"iterations": 4},
        "eval_configs": {"heldout": HELDOUT, "train": TRAIN, "train_demonstrated": TRAIN[:1]},
        "machine": {"cpu": "test"}, "timings": {"runs": [{"started": "x", "stages": {"train": 10.0}, "total_s": 10.0}]},
        "train": {m: {f"seed{sd}": {"seconds": 1.0} for sd in seeds} for m in ("bc", "ibc-dfo")},
        "demos": {"episodes": 4, "steps": 40, "configs": 4, "expert_score_mean": 0.5, "expert_score_std": 0.1},
        "study": {"preset": "tiny", "seeds": len(seeds), "stage_times_s": {"demos": 5.0, "train": 10.0},
                  "wall_time_s": 15.0, "invocations": 1},
        "methods": {m: REGISTRY[m].describe() for m in METHODS}, "sac_steps": None})
    return root


def _split(scores: dict, seeds: list[int]) -> dict:
    return {m: {split: {sd: dict(v) for sd, v in per.items() if int(sd) in seeds or REGISTRY[m].seedless}
                for split, per in x.items()} for m, x in scores.items()}


@pytest.fixture
def whole():
    return _scores([0, 1, 2], np.random.default_rng(0))


def test_two_parts_give_the_table_of_the_whole(tmp_path, whole):
    a = _part(tmp_path / "a", [0, 1], _split(whole, [0, 1]))
    b = _part(tmp_path / "b", [2], _split(whole, [2]))
    res = merge_studies([a, b], tmp_path / "m")
    data = {m: {split: {int(sd): [{"config": c, "score": v} for c, v in per.items()] for sd, per in x[split].items()}
                for split in ("heldout", "train")} for m, x in whole.items()}
    ref = build_results(data, {m: REGISTRY[m].describe() for m in METHODS})
    for m in METHODS:
        for k in ("heldout_mean", "heldout_std", "heldout_ci95", "train_mean", "train_n", "per_seed", "seeds"):
            assert res["methods"][m][k] == ref["methods"][m][k], (m, k)
    assert res["methods"]["bc"]["seeds"] == [0, 1, 2] and res["methods"]["expert"]["seeds"] == [0]
    out = tmp_path / "m"
    assert read_json(out / "per_config_scores.json") == json.loads(json.dumps(whole))
    saved = read_json(out / "results.json")
    assert saved["bc"]["heldout_mean"] == pytest.approx(ref["methods"]["bc"]["heldout_mean"])
    assert saved["_meta"]["seeds"] == 3 and saved["_meta"]["invocations"] == 2
    assert saved["_meta"]["stage_times_s"] == {"demos": 10.0, "train": 20.0}
    assert len(saved["_comparisons"]) == len(ref["comparisons"]) > 0
    run = read_json(out / "run.json")
    assert run["seeds"] == [0, 1, 2] and run["seedless_max_abs_diff"] == {"expert": 0.0, "scripted": 0.0}
    assert [p["seeds"] for p in run["merged_from"]] == [[0, 1], [2]] and len(run["timings"]["runs"]) == 2
    assert set(run["train"]["bc"]) == {"seed0", "seed1", "seed2"}
    assert set(read_json(out / "training_logs.json")["ibc-dfo"]) == {"0", "1", "2"}
    md = (out / "results.md").read_text()
    assert "3 training seed(s)" in md and "SAC" not in md  # a study without SAC says nothing of its steps
    for name in ("heatmap.png", "heatmap_all.png", "learning_curves.png", "report.html", "results.csv"):
        assert (out / name).stat().st_size > 0, name
    from doughlab.evaluation.publish import publish

    manifest = publish(out, tmp_path / "docs")  # a merged study publishes like a run
    assert manifest["study"]["seeds"] == 3 and "contact_sheet.png" not in manifest["files"]


def test_a_seedless_method_that_differs_between_the_parts_is_measured(tmp_path, whole):
    other = _split(whole, [2])
    other["expert"]["heldout"]["0"]["heldout-01"] += 0.25
    merge_studies([_part(tmp_path / "a", [0, 1], _split(whole, [0, 1])), _part(tmp_path / "b", [2], other)],
                  tmp_path / "m")
    drift = read_json(tmp_path / "m" / "run.json")["seedless_max_abs_diff"]
    assert drift["expert"] == pytest.approx(0.25) and drift["scripted"] == 0.0


def test_refusals_name_the_problem(tmp_path, whole):
    a = _part(tmp_path / "a", [0, 1], _split(whole, [0, 1]))
    with pytest.raises(ReproduceError, match="bc seed 1 .* more than one part"):
        merge_studies([a, _part(tmp_path / "b", [1, 2], _split(whole, [1, 2]))], tmp_path / "m")
    with pytest.raises(ReproduceError, match="another study .*batch_size"):
        merge_studies([a, _part(tmp_path / "c", [2], _split(whole, [2]), batch_size=7)], tmp_path / "m")
    d = _part(tmp_path / "d", [2], _split(whole, [2]))
    run = read_json(d / "run.json")
    run["demos"]["expert_score_mean"] = 0.6
    write_json(d / "run.json", run)
    with pytest.raises(ReproduceError, match="other demonstrations"):
        merge_studies([a, d], tmp_path / "m")
    with pytest.raises(ReproduceError, match="two or more"):
        merge_studies([a], tmp_path / "m")
    with pytest.raises(ReproduceError, match="is one of the parts"):
        merge_studies([a, d], a)
    (tmp_path / "e").mkdir()
    with pytest.raises(ReproduceError, match="no run.json"):
        merge_studies([a, tmp_path / "e"], tmp_path / "m")
    with pytest.raises(ReproduceError, match="no study at .*does not exist"):
        merge_studies([a, tmp_path / "nowhere"], tmp_path / "m")
    assert not (tmp_path / "m").exists()


def test_cli_merges_and_refuses_in_one_line(tmp_path, whole):
    a = _part(tmp_path / "a", [0], _split(whole, [0]))
    b = _part(tmp_path / "b", [1, 2], _split(whole, [1, 2]))
    r = CliRunner().invoke(app, ["merge", str(a), str(b), "--out", str(tmp_path / "m")])
    assert r.exit_code == 0, r.output
    assert "seeds 0, 1, 2" in r.output and (tmp_path / "m" / "results.json").is_file()
    r = CliRunner().invoke(app, ["merge", str(a), str(a), "--out", str(tmp_path / "n")])
    assert r.exit_code == 2 and "more than one part" in r.output and "Traceback" not in r.output
