"""``doughlab demos info``: numbers of the JSON summary, the table, and the error on a bad store."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from demo_helpers import N_REF
from typer.testing import CliRunner

from doughlab.cli.demos import app
from doughlab.data import DemoStore


def test_info_json(reference_store: Path) -> None:
    r = CliRunner().invoke(app, ["info", str(reference_store), "--json", "--verify"])
    assert r.exit_code == 0, r.output
    info = json.loads(r.output)
    store = DemoStore(reference_store)
    scores = np.array([store.meta(i)["expert_score"] for i in range(N_REF)])
    assert info["episodes"] == N_REF and info["steps"] == store.n_steps
    assert info["expert_score_mean"] == pytest.approx(scores.mean())
    assert info["expert_score_min"] == pytest.approx(scores.min())
    assert info["verified_episodes"] == N_REF
    assert info["arrays"]["tool"] == {"step_shape": [7], "dtype": "float32"}
    a = store.read_steps("action").astype(np.float64)
    at = np.abs(a) >= 1 - 1e-3  # the env's box is [−1, 1]
    assert info["actions"]["min"] == pytest.approx(a.min(0).tolist())
    assert info["actions"]["max"] == pytest.approx(a.max(0).tolist())
    assert info["actions"]["at_bound"] == pytest.approx(at.mean(0).tolist(), abs=1e-4)
    assert info["actions"]["any_at_bound"] == pytest.approx(at.any(1).mean(), abs=1e-4)


def test_info_table(reference_store: Path) -> None:
    r = CliRunner().invoke(app, ["info", str(reference_store)])
    assert r.exit_code == 0, r.output
    assert "episodes" in r.output and f"│ {N_REF} " in r.output.replace("  ", " ")
    mean = DemoStore(reference_store).summary()["expert_score_mean"]
    assert f"{mean:.3f}" in r.output
    assert "at the env's bound (±1) on" in r.output


def test_info_on_bad_store(tmp_path: Path) -> None:
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "zarr.json").write_text("{")
    r = CliRunner().invoke(app, ["info", str(tmp_path / "junk")])
    assert r.exit_code == 2
    assert "root metadata is unreadable" in r.output
