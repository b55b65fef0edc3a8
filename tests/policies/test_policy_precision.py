"""bfloat16 is fast only where the hardware multiplies in it: the probe and the warning before a run."""

import math

import pytest
from typer.testing import CliRunner

from doughlab.cli.main import app
from doughlab.evaluation.reproduce import reproduce
from doughlab.machine import machine_info
from doughlab.policies import precision
from doughlab.policies.batches import TrainDataError


def test_the_probe_times_both_precisions():
    ratio = precision.bfloat16_speedup("cpu", 32, 1)
    assert math.isfinite(ratio) and ratio > 0
    assert precision.bfloat16_speedup("cpu", 32, 1) == ratio  # measured once per process


@pytest.mark.parametrize(("speedup", "expected"), [(0.02, "50.0× slower"), (0.5, "2.0× slower"), (1.0, None),
                                                   (4.4, None)])
def test_bfloat16_is_flagged_only_where_it_is_slower(monkeypatch, speedup, expected):
    monkeypatch.setattr(precision, "bfloat16_speedup", lambda *a, **k: speedup)
    message = precision.slow_bfloat16_message("bfloat16")
    if expected is None:
        assert message is None
    else:
        assert expected in message and "use float32" in message and "CPU capability" in message


def test_float32_measures_nothing_and_bad_names_are_refused(monkeypatch):
    def boom(*a, **k):
        raise AssertionError("float32 must not run the probe")

    monkeypatch.setattr(precision, "bfloat16_speedup", boom)
    assert precision.slow_bfloat16_message("float32") is None
    with pytest.raises(TrainDataError, match="precision must be one of"):
        precision.slow_bfloat16_message("float16")


def test_the_cli_warns_in_one_line_before_it_runs(monkeypatch):
    monkeypatch.setattr(precision, "bfloat16_speedup", lambda *a, **k: 0.01)
    res = CliRunner().invoke(app, ["bench", "policies", "--kinds", "nope", "--precision", "bfloat16"],
                             env={"DOUGHLAB_DEBUG": ""})
    assert res.exit_code == 2
    lines = [line for line in res.output.splitlines() if line.startswith("warning:")]
    assert len(lines) == 1 and "--precision bfloat16" in lines[0] and "100.0× slower" in lines[0]
    assert "error: unknown policy kind 'nope'" in res.output


def test_machine_info_names_torch_kernels():
    info = machine_info()
    assert info["torch_cpu_capability"] in {"DEFAULT", "NO AVX", "AVX2", "AVX512", "ZVECTOR", "VSX"}


def test_reproduce_warns_once_per_slow_setting(monkeypatch, tmp_path, capsys):
    monkeypatch.setattr(precision, "bfloat16_speedup", lambda *a, **k: 0.01)
    reproduce(tmp_path / "run", "tiny", overrides={"train_precision": "bfloat16"}, stages=(), progress=False)
    lines = [line for line in capsys.readouterr().err.splitlines() if line.startswith("warning:")]
    assert len(lines) == 1 and lines[0].startswith("warning: train_precision=bfloat16: a bfloat16 matrix product")


def test_train_warns_then_names_the_missing_store(monkeypatch, tmp_path):
    monkeypatch.setattr(precision, "bfloat16_speedup", lambda *a, **k: 0.01)
    res = CliRunner().invoke(app, ["train", "bc", "--data", str(tmp_path / "none"), "--out", str(tmp_path / "run"),
                                   "--precision", "bfloat16"], env={"DOUGHLAB_DEBUG": ""})
    assert res.exit_code == 2
    assert res.output.splitlines()[0].startswith("warning: a bfloat16 matrix product runs 100.0× slower")
    assert "error: no demonstration store at" in res.output
