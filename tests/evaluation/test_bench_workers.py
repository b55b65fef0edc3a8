"""``doughlab bench workers``: the same small study at 1 and 2 workers, stage times, speed-ups, equal scores."""

from __future__ import annotations

import subprocess
import sys

import pytest

from doughlab.bench.workers import run_workers_bench
from doughlab.errors import ArgumentRangeError
from doughlab.evaluation.settings import SettingsError


def test_one_and_two_workers_run_the_same_study_and_report_each_stage(tmp_path):
    res = run_workers_bench(tmp_path / "bw", "tiny", (2, 1), seeds=1, methods=("bc", "scripted"), demo_episodes=2,
                            train_steps=10, heldout_configs=2, train_configs=1)
    assert res["workers"] == [1, 2] and set(res["runs"]) == {"w1", "w2"}
    w1, w2 = res["runs"]["w1"], res["runs"]["w2"]
    for run in (w1, w2):
        assert set(run["stages_s"]) == {"demos", "train", "evaluate", "report"}
        assert all(v > 0 for v in run["stages_s"].values())
        assert run["total_s"] >= sum(run["stages_s"].values()) * 0.99
        assert run["job_seconds"]["demos"] > 0 and run["job_seconds"]["train"] > 0
        assert set(run["scores"]) == {"bc/heldout", "bc/train", "scripted/heldout", "scripted/train"}
    assert all(v == pytest.approx(1.0) for v in w1["speedup"].values())
    for stage, t in w2["stages_s"].items():
        assert w2["speedup"][stage] == pytest.approx(w1["stages_s"][stage] / t)
    assert res["speedup_total"] == pytest.approx(w1["total_s"] / w2["total_s"])
    assert w2["efficiency"] == pytest.approx(res["speedup_total"] / 2)
    # the work does not depend on where it runs: a deterministic learner and the scripted plan score the same
    assert res["max_score_difference"] == 0.0 and w1["scores"] == w2["scores"]
    assert not (tmp_path / "bw" / "w1").exists() and not (tmp_path / "bw" / "w2").exists()


def test_bad_worker_counts_and_sizes_fail_before_anything_runs(tmp_path):
    with pytest.raises(ArgumentRangeError, match="two different"):
        run_workers_bench(tmp_path, "tiny", (2, 2))
    with pytest.raises(ArgumentRangeError, match="≥ 1"):
        run_workers_bench(tmp_path, "tiny", (0, 2))
    with pytest.raises(SettingsError, match="demo_episodes"):
        run_workers_bench(tmp_path, "tiny", (1, 2), demo_episodes=1)
    assert not list(tmp_path.iterdir())
    r = subprocess.run([sys.executable, "-m", "doughlab.cli.main", "bench", "workers", "--preset", "tiny",
                        "--workers", "1,x", "--out", str(tmp_path / "bw")], capture_output=True, text=True)
    assert r.returncode == 2 and "--workers must be comma-separated integers" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    r = subprocess.run([sys.executable, "-m", "doughlab.cli.main", "bench", "workers", "--preset", "tiny",
                        "--workers", "1", "--out", str(tmp_path / "bw")], capture_output=True, text=True)
    assert r.returncode == 2 and "two different worker counts" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "bw").exists()
