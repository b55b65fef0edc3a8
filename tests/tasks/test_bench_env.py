"""``doughlab bench env``: the JSON's arithmetic (no timing assertions) and the CLI wiring."""

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from doughlab.bench.env import run_env_bench


def test_bench_env_result_adds_up():
    r = run_env_bench("tiny", batch=2, steps=12, baseline=True)  # tiny horizon 10: one autoreset included
    assert (r["batch"], r["steps"], r["scene_steps"]) == (2, 12, 24)
    assert r["env_steps_per_s"] == pytest.approx(24 / r["wall_s"])
    ms = r["per_step_ms"]
    parts = ["simulation", "observation", "loss", "emd", "reset", "other"]
    assert sum(ms[k] for k in parts) == pytest.approx(ms["total"], rel=1e-6)
    assert all(ms[k] > 0 for k in ("simulation", "observation", "loss", "emd", "reset"))
    assert r["per_scene_step_ms"] == pytest.approx(ms["total"] / 2)
    assert r["batch1"]["batch"] == 1 and r["batch1"]["scene_steps"] == 12
    assert r["speedup_vs_batch1"] == pytest.approx(r["env_steps_per_s"] / r["batch1"]["env_steps_per_s"])


def test_bench_env_cli_writes_json(tmp_path):
    from doughlab.cli.main import app

    out = tmp_path / "env.json"
    res = CliRunner().invoke(app, ["bench", "env", "--preset", "tiny", "--batch", "1", "--steps", "2",
                                   "--json", str(out)])
    assert res.exit_code == 0, res.output
    r = json.loads(out.read_text())
    assert r["batch"] == 1 and "batch1" not in r and r["per_step_ms"]["simulation"] > 0
    # the machine it ran on: hosts differ between sessions, so every bench JSON names its CPU
    info = Path("/proc/cpuinfo")
    lines = info.read_text().splitlines() if info.exists() else []
    cpu = next((ln.split(":", 1)[1].strip() for ln in lines if ln.startswith("model name")), None)
    assert r["host"]["cpu_count"] >= 1 and r["host"].get("cpu") == cpu
    assert r["host"]["torch"].startswith("2.")
    bad = CliRunner().invoke(app, ["bench", "env", "--preset", "tiny", "--batch", "0"])
    assert bad.exit_code == 2 and "batch" in bad.output
