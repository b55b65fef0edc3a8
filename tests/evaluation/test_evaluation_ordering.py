"""``doughlab ordering``: the paper's three differences read from each study's own paired comparisons, the
paper's order judged on the means, the counts, the CLI and its refusals."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from doughlab.cli.main import app
from doughlab.evaluation.context import ReproduceError
from doughlab.evaluation.ordering import ordering, ordering_markdown, study_ordering
from doughlab.io import write_json

ROOT = Path(__file__).resolve().parents[2]


def _comparison(a, b, split, mean, resolved=False, resolved_seeds=False):
    return {"a": a, "b": b, "split": split, "mean": mean, "ci95": [mean - 0.1, mean + 0.1], "resolved": resolved,
            "ci95_seeds": [mean - 0.2, mean + 0.2], "resolved_seeds": resolved_seeds}


def _study(path: Path, means: dict[str, float], suffixes=("", "@single-frame"), resolved=()) -> Path:
    """A results.json whose comparisons are the differences of ``means`` (the same in both splits)."""
    results = {"_meta": {"seeds": 3, "setting": {"name": "tool-frame"}, "paper_setting": "single-frame"},
               "_comparisons": []}
    for sfx in suffixes:
        for m, v in means.items():
            results[m + sfx] = {"heldout_mean": v, "train_mean": v}
        for a, b in (("ibc-dfo", "bc"), ("ibc-langevin", "bc"), ("ibc-langevin", "ibc-dfo"), ("ibc-dfo", "expert")):
            for split in ("heldout", "train"):
                res = (a, b) in resolved
                results["_comparisons"].append(
                    _comparison(a + sfx, b + sfx, split, means.get(a, 0) - means.get(b, 0), res, res and sfx == ""))
    write_json(path / "results.json", results)
    return path


def test_cells_hold_the_studys_own_differences_and_judge_the_papers_order(tmp_path):
    paper = _study(tmp_path / "p", {"bc": 0.4, "ibc-dfo": 0.5, "ibc-langevin": 0.6},
                   resolved=[("ibc-langevin", "bc")])
    ours = _study(tmp_path / "o", {"bc": 0.57, "ibc-dfo": 0.55, "ibc-langevin": 0.46}, suffixes=("",),
                  resolved=[("ibc-langevin", "bc"), ("ibc-langevin", "ibc-dfo")])
    cells = study_ordering(paper, ("heldout",))
    assert [(c["setting"], c["rows"]) for c in cells] == [("tool-frame", "(default)"),
                                                          ("single-frame", "@single-frame")]
    assert all(c["paper_order"] for c in cells)
    assert cells[0]["pairs"]["ibc-langevin − bc"]["mean"] == pytest.approx(0.2)
    assert cells[0]["means"] == {"bc": 0.4, "ibc-dfo": 0.5, "ibc-langevin": 0.6}
    result = ordering([paper, ours], ("heldout", "train"))
    held = result["summary"]["heldout"]
    assert held["cells"] == 3 and held["paper_order"] == 2
    lb = held["pairs"]["ibc-langevin − bc"]
    assert (lb["positive"], lb["resolved_positive"], lb["resolved_negative"]) == (2, 2, 1)
    assert (lb["t_positive"], lb["t_negative"]) == (1, 1)  # the t resolves only the default rows here
    assert (lb["both_positive"], lb["both_negative"]) == (1, 1)
    ld = held["pairs"]["ibc-langevin − ibc-dfo"]
    assert (ld["positive"], ld["resolved_negative"], ld["both_negative"]) == (2, 1, 1)
    assert result["summary"]["train"]["cells"] == 3
    text = ordering_markdown(result)
    assert "2 of 3 cells have the paper's order" in text and "**-0.110**" in text  # ours: Langevin − BC


def test_the_committed_study_is_read_as_its_results_say():
    study = ROOT / "docs" / "quick"
    results = json.loads((study / "results.json").read_text())
    want = next(c for c in results["_comparisons"]
                if (c["a"], c["b"], c["split"]) == ("ibc-langevin", "bc", "heldout"))
    cell = study_ordering(study, ("heldout",))[0]
    assert cell["setting"] == results["_meta"]["setting"]["name"] and cell["seeds"] == 3
    assert cell["pairs"]["ibc-langevin − bc"]["mean"] == want["mean"] and not cell["paper_order"]


def test_bad_studies_are_refused_in_one_line(tmp_path):
    partial = _study(tmp_path / "partial", {"bc": 0.5, "ibc-langevin": 0.4})
    with pytest.raises(ReproduceError, match="no setting of the study has all of"):
        ordering([partial])
    with pytest.raises(ReproduceError, match="no results.json with paired comparisons"):
        ordering([tmp_path / "nowhere"])
    with pytest.raises(ReproduceError, match="at least one study"):
        ordering([])
    good = _study(tmp_path / "good", {"bc": 0.4, "ibc-dfo": 0.5, "ibc-langevin": 0.6})
    runner = CliRunner()
    r = runner.invoke(app, ["ordering", str(good), "--split", "both", "--json", str(tmp_path / "o.json"),
                            "--md", str(tmp_path / "o.md")])
    assert r.exit_code == 0, r.output
    saved = json.loads((tmp_path / "o.json").read_text())
    assert saved["summary"]["train"]["paper_order"] == 2 and (tmp_path / "o.md").read_text() in r.output
    for args, message in (([str(good), "--split", "test"], "--split must be"),
                          ([str(partial)], "no setting of the study")):
        r = runner.invoke(app, ["ordering", *args])
        assert r.exit_code == 2 and r.output.strip().startswith("error:") and message in r.output, r.output
