"""``doughlab demos compare``: episodes paired by configuration and seed, the paired difference, the curves."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from doughlab.cli.main import app
from doughlab.data import DemoStore
from doughlab.evaluation.demo_compare import best_so_far_curve, compare_demo_stores

T = 3


def _store(path: Path, rows: list[tuple[str, int, float, list, float]], iterations: int) -> Path:
    """A store of one episode per row (configuration, seed, expert score, score curve, optimiser seconds)."""
    arrays = {"points": np.zeros((T, 4, 3)), "goal": np.zeros((T, 4, 3)), "tool": np.zeros((T, 7)),
              "action": np.zeros((T, 3))}
    with DemoStore(path, "a") as s:
        s.update_attrs(settings={"iterations": iterations, "lr": 0.05})
        for i, (name, seed, score, curve, secs) in enumerate(rows):
            s.append_episode(f"ep_{i:05d}", arrays, {"config_name": name, "seed": seed, "expert_score": score,
                                                      "score_curve": curve, "optimize_seconds": secs})
    return path


def test_episodes_pair_by_configuration_and_seed_whatever_their_order(tmp_path):
    a = _store(tmp_path / "a", [("train-000", 0, 0.5, [[3, 0.4], [6, 0.5]], 10.0),
                                ("train-001", 0, 0.6, [[3, 0.6], [6, 0.55]], 12.0),
                                ("train-002", 0, 0.7, [[3, 0.7], [6, 0.7]], 14.0)], 6)
    # B: another order, one episode A lacks (left out), each paired score higher by 0.1, 0.05, 0.15
    b = _store(tmp_path / "b", [("train-002", 0, 0.85, [[3, 0.7], [6, 0.8], [9, 0.85]], 30.0),
                                ("train-009", 1, 0.1, [[3, 0.1], [6, 0.1], [9, 0.1]], 30.0),
                                ("train-000", 0, 0.6, [[3, 0.4], [6, 0.6], [9, 0.5]], 20.0),
                                ("train-001", 0, 0.65, [[3, 0.6], [6, 0.6], [9, 0.65]], 22.0)], 9)
    r = compare_demo_stores(a, b)
    assert r["pairs"] == 3 and r["b"]["episodes"] == 4
    assert r["difference"]["mean"] == pytest.approx(0.1)
    lo, hi = r["difference"]["ci95"]
    assert 0.05 - 1e-9 <= lo < 0.1 < hi <= 0.15 + 1e-9 and r["difference"]["resolved"]
    assert r["difference"]["b_higher_fraction"] == 1.0
    assert r["settings_differ"] == {"iterations": [6, 9]}
    assert r["a"]["optimize_seconds_per_demo"] == pytest.approx(12.0)
    assert r["b"]["optimize_seconds_per_demo"] == pytest.approx(24.0)  # over the paired episodes only
    # best so far: A (0.4, 0.6, 0.7) then (0.5, 0.6, 0.7); B's train-000 dips at 9 but its best stays 0.6
    assert r["a"]["best_so_far_curve"] == [[3, pytest.approx(1.7 / 3)], [6, pytest.approx(1.8 / 3)]]
    assert r["b"]["best_so_far_curve"][-1] == [9, pytest.approx((0.6 + 0.65 + 0.85) / 3)]


def test_a_curve_needs_every_episode_scored():
    assert best_so_far_curve([{"score_curve": [[3, 0.5]]}, {"score_curve": []}]) == []
    assert best_so_far_curve([{"score_curve": [[3, 0.5], [6, 0.4]]}, {"score_curve": [[6, 0.9]]}]) == [[6, 0.7]]


def test_the_cli_writes_json_and_markdown_and_refuses_stores_with_nothing_to_pair(tmp_path):
    a = _store(tmp_path / "a", [("train-000", 0, 0.5, [], 1.0), ("train-001", 0, 0.6, [], 1.0)], 20)
    b = _store(tmp_path / "b", [("train-000", 0, 0.4, [], 2.0), ("train-001", 0, 0.7, [], 2.0)], 40)
    res = CliRunner().invoke(app, ["demos", "compare", str(a), str(b), "--json", str(tmp_path / "c.json"),
                                   "--md", str(tmp_path / "c.md")])
    assert res.exit_code == 0, res.output
    out = json.loads((tmp_path / "c.json").read_text())
    assert out["pairs"] == 2 and out["difference"]["mean"] == pytest.approx(0.0)
    assert not out["difference"]["resolved"] and "`iterations` 20 → 40" in (tmp_path / "c.md").read_text()
    other = _store(tmp_path / "other", [("train-005", 3, 0.5, [], 1.0)], 20)
    for bad in (other, tmp_path / "missing"):
        res = CliRunner().invoke(app, ["demos", "compare", str(a), str(bad)])
        assert res.exit_code != 0 and res.output.count("\n") == 1 and "error" in res.output.lower(), res.output
