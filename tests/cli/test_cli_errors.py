"""Errors as a user meets them: one line ``error: <message>`` on stderr, exit status 2, no traceback (the
traceback only with ``--debug`` or ``DOUGHLAB_DEBUG=1``)."""

from __future__ import annotations

import importlib
import json
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from doughlab.cli.errors import USER_ERRORS, ErrorHandlingGroup
from doughlab.cli.main import app
from doughlab.data import DatasetError
from doughlab.errors import DoughlabError, FileFormatError, UnknownNameError
from doughlab.evaluation import EvaluationError, ReproduceError
from doughlab.evaluation.settings import SettingsError


def _invoke(args: list[str], env: dict[str, str] | None = None):
    return CliRunner().invoke(app, args, env={"DOUGHLAB_DEBUG": "", **(env or {})})


def _assert_one_line(res, *needles: str) -> str:
    assert res.exit_code == 2, res.output
    lines = [ln for ln in res.output.splitlines() if ln.strip() and "Warp" not in ln]
    assert len(lines) == 1 and lines[0].startswith("error: "), res.output
    assert "Traceback" not in res.output and (res.exception is None or isinstance(res.exception, SystemExit))
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


# ---------------------------------------------------------------------------- real paths through the commands
def test_missing_demo_store(tmp_path):
    _assert_one_line(_invoke(["demos", "info", str(tmp_path / "nope")]), "no demo store here", str(tmp_path))


def test_train_on_a_missing_store_is_a_train_data_error(tmp_path):
    res = _invoke(["train", "bc", "--data", str(tmp_path / "nope"), "--out", str(tmp_path / "run")])
    _assert_one_line(res, "does not exist")


def test_a_malformed_segment_memory_is_one_line(tmp_path):
    res = _invoke(["bench", "expert", "--preset", "tiny", "--configs", "1", "--batch", "1", "--iterations", "1",
                   "--no-sequential", "--json", str(tmp_path / "e.json")], env={"DOUGHLAB_SEGMENT_MEMORY_MB": "lots"})
    _assert_one_line(res, "DOUGHLAB_SEGMENT_MEMORY_MB", "'lots'")


def _corrupt_checkpoint(d: Path) -> Path:
    d.mkdir()
    (d / "config.json").write_text(json.dumps({"format": "doughlab.policy", "version": 99}))
    (d / "model.safetensors").write_bytes(b"")
    return d


def test_corrupt_checkpoint_is_a_checkpoint_error(tmp_path):
    ckpt = _corrupt_checkpoint(tmp_path / "ckpt")
    res = _invoke(["evaluate", "--policy", str(ckpt), "--out", str(tmp_path / "ev"), "--preset", "tiny",
                   "--episodes", "1", "--videos", "0", "--workers", "1"])
    _assert_one_line(res, "checkpoint version 99")
    assert not (tmp_path / "ev" / "per_config.json").exists()


def test_unknown_configuration_is_a_config_error():
    _assert_one_line(_invoke(["configs", "show", "train-999"]), "train-999")


def test_bad_simulator_config_is_a_sim_config_error():
    res = _invoke(["bench", "sim", "--grid", "0", "4", "4", "--particles", "10", "--substeps", "2", "--segment", "1"])
    _assert_one_line(res, "grid must be 3 integers")
    for substeps, segment in (("0", "20"), ("30", "20"), ("20", "0")):  # refused, not rounded to whole segments
        res = _invoke(["bench", "sim", "--particles", "10", "--substeps", substeps, "--segment", segment])
        _assert_one_line(res, "substeps must be a positive multiple of segment")


def test_unknown_preset_is_one_line_from_the_library_and_a_choice_on_the_command_line(tmp_path):
    _assert_one_line(_invoke(["configs", "bench", "--presets", "bogus", "--out", str(tmp_path / "b.json")]),
                     "unknown preset 'bogus'")
    for cmd in (["demos", "generate", "--out", str(tmp_path / "d")], ["reproduce"], ["render", "--config", "x"],
                ["evaluate", "--policy", "noop", "--out", str(tmp_path / "e")], ["bench", "expert"]):
        res = _invoke([*cmd, "--preset", "bogus"])
        assert res.exit_code == 2 and "bogus" in res.output and "Traceback" not in res.output, cmd
        assert "tiny" in res.output and "paper" in res.output  # the choices, from the preset registry


def test_unknown_reproduce_setting_and_stage(tmp_path):
    _assert_one_line(_invoke(["reproduce", "--preset", "tiny", "--out", str(tmp_path / "r"), "--set", "bogus=1"]),
                     "unknown reproduce setting 'bogus'")
    _assert_one_line(_invoke(["reproduce", "--preset", "tiny", "--out", str(tmp_path / "r"), "--stages", "nope"]),
                     "unknown stage 'nope'")


def test_debug_shows_the_traceback(tmp_path):
    for args, env in ((["--debug", "demos", "info", str(tmp_path / "nope")], None),
                      (["demos", "info", str(tmp_path / "nope")], {"DOUGHLAB_DEBUG": "1"})):
        res = _invoke(args, env)
        assert isinstance(res.exception, DatasetError) and "no demo store here" in str(res.exception)


# ---------------------------------------------------------------------------- every project error type
def _error_types() -> list[type[BaseException]]:
    types = [DoughlabError, DatasetError, EvaluationError, ReproduceError, SettingsError, UnknownNameError,
             FileFormatError]
    for module, name in USER_ERRORS:
        types.append(getattr(importlib.import_module(module), name))
    return types


@pytest.mark.parametrize("cls", _error_types(), ids=lambda c: c.__name__)
def test_every_project_error_type_is_one_line(cls):
    demo = typer.Typer(cls=ErrorHandlingGroup)

    @demo.command("boom")
    def boom() -> None:
        raise cls.__new__(cls, "first line\n  second line")  # no custom __init__ runs: any signature

    @demo.command("other")
    def other() -> None:
        pass

    res = CliRunner().invoke(demo, ["boom"], env={"DOUGHLAB_DEBUG": ""})
    assert res.exit_code == 2 and res.output.strip() == "error: first line second line", res.output
    bug = typer.Typer(cls=ErrorHandlingGroup)

    @bug.command("boom")
    def bug_boom() -> None:
        raise KeyError("a bug")

    @bug.command("other")
    def bug_other() -> None:
        pass

    res = CliRunner().invoke(bug, ["boom"])
    assert res.exit_code == 1 and isinstance(res.exception, KeyError)  # a bug keeps its traceback


def test_bad_rollouts_and_sac_reward_are_one_line(tmp_path):
    _assert_one_line(_invoke(["evaluate", "--policy", "noop", "--preset", "tiny", "--out", str(tmp_path / "e"),
                              "--rollouts", "0"]), "rollouts must be a positive integer")
    assert not (tmp_path / "e").exists()  # refused before anything is written
    _assert_one_line(_invoke(["train", "sac", "--preset", "tiny", "--out", str(tmp_path / "s"), "--reward", "final"]),
                     "reward")


def test_zero_workers_or_negative_videos_are_one_line_and_write_nothing(tmp_path):
    for cmd in (["evaluate", "--policy", "scripted", "--preset", "tiny", "--out", str(tmp_path / "e")],
                ["demos", "generate", "--preset", "tiny", "--episodes", "1", "--out", str(tmp_path / "e")]):
        _assert_one_line(_invoke([*cmd, "--workers", "0"]), "workers must be ≥ 1, got 0")
        assert not (tmp_path / "e").exists()
    _assert_one_line(_invoke(["evaluate", "--policy", "scripted", "--preset", "tiny", "--out", str(tmp_path / "e"),
                              "--videos", "-1"]), "videos must be ≥ 0, got -1")
    assert not (tmp_path / "e").exists()


def test_counts_below_their_minimum_are_usage_errors(tmp_path):
    """Options that count something (frames per second, repeats, threads, configurations) refuse 0 at parsing."""
    for cmd in (["configs", "bench", "--presets", "tiny", "--out", str(tmp_path / "b.json"), "--repeats", "0"],
                ["render", "--config", "train-000", "--preset", "tiny", "--out", str(tmp_path / "r.gif"), "--fps", "0"],
                ["bench", "env", "--preset", "tiny", "--threads", "0"],
                ["bench", "expert", "--preset", "tiny", "--configs", "0"]):
        res = _invoke(cmd)
        assert res.exit_code == 2 and "Traceback" not in res.output, (cmd, res.output)
        assert "Invalid value" in res.output and isinstance(res.exception, SystemExit), (cmd, res.output)
    assert not list(tmp_path.iterdir())
