"""`doughlab bench policies`: per-inference and per-executed-action latency with action chunks."""

import pytest

from doughlab.bench.policies import run_policies_bench


def test_latency_per_action_is_the_chunk_inference_over_the_executed_actions():
    res = run_policies_bench("tiny", "pointnet", ("bc", "bc-gaussian", "diffusion"), n_points=64, n_goal=32,
                             calls=3, warmup=1, train_steps=1, batch_size=8, chunk=4, execute=2)
    assert res["chunk"] == 4 and res["execute"] == 2
    for kind, row in res["methods"].items():
        assert row["latency_ms_per_action"] == pytest.approx(row["latency_ms_median"] / 2), kind
        assert row["cpu_ms_per_action"] == pytest.approx(row["cpu_ms_median"] / 2), kind
    rows = res["methods"]
    assert rows["bc"]["target_ms"] == 5.0 and rows["diffusion"]["target_ms"] == 20.0  # issues 11 and 13
    assert rows["bc"]["meets_target"] == (rows["bc"]["latency_ms_per_action"] <= 5.0)
    assert rows["bc"]["train_target_samples_per_s"] == 1500.0
    assert rows["bc"]["meets_train_target"] == (rows["bc"]["train_samples_per_s"] >= 1500.0)
    assert rows["bc-gaussian"]["target_ms"] is None and rows["bc-gaussian"]["meets_target"] is None
    assert rows["diffusion"]["denoiser"] == "mlp" and rows["diffusion"]["meets_train_target"] is None
    with pytest.raises(ValueError, match="execute"):
        run_policies_bench("tiny", "pointnet", ("bc",), chunk=2, execute=3)


@pytest.mark.parametrize("args, message", [(["--chunk", "0"], "need chunk ≥ 1"),
                                           (["--calls", "0"], "calls, train_steps, batch_size and threads must be"),
                                           (["--train-steps", "0"], "must be ≥ 1, got 50, 0, 100 and 1")])
def test_bad_bench_sizes_are_one_error_line(args, message):
    from typer.testing import CliRunner

    from doughlab.cli.main import app

    res = CliRunner().invoke(app, ["bench", "policies", "--preset", "tiny", "--kinds", "bc", *args])
    assert res.exit_code == 2 and "error: " in res.output and message in res.output and "Traceback" not in res.output
