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
                                           (["--train-steps", "0"], "must be ≥ 1, got 50, 0, 100 and 1"),
                                           (["--precision", "half"], "precision must be one of")])
def test_bad_bench_sizes_are_one_error_line(args, message):
    from typer.testing import CliRunner

    from doughlab.cli.main import app

    res = CliRunner().invoke(app, ["bench", "policies", "--preset", "tiny", "--kinds", "bc", *args])
    assert res.exit_code == 2 and "error: " in res.output and message in res.output and "Traceback" not in res.output


def test_flops_are_counted_through_backward_and_autograd_grad():
    import torch

    from doughlab.bench.roofline import count_flops, matmul_peak_gflops

    B, i, o = 5, 7, 11
    lin = torch.nn.Linear(i, o)
    x = torch.randn(B, i, requires_grad=True)
    assert count_flops(lambda: lin(x)) == 2 * B * i * o
    assert count_flops(lambda: lin(x).sum().backward()) == 3 * 2 * B * i * o  # forward, ∂x, ∂W
    # a Langevin step's gradient: ∂E/∂x only, inside torch.autograd.grad (FlopCounterMode refuses this)
    assert count_flops(lambda: torch.autograd.grad(lin(x).sum(), x)) == 2 * 2 * B * i * o
    assert 1.0 < matmul_peak_gflops(n=256, repeats=2) < 1e5


def test_the_roofline_bounds_the_measured_rate():
    res = run_policies_bench("tiny", "pointnet", ("bc", "ibc-dfo"), n_points=64, n_goal=32, calls=3, warmup=1,
                             train_steps=1, batch_size=8)
    peak = res["matmul_peak_gflops"]
    for kind, row in res["methods"].items():
        assert row["train_roofline_samples_per_s"] == pytest.approx(peak / row["train_gflop_per_sample"]), kind
        assert row["train_peak_fraction"] == pytest.approx(row["train_samples_per_s"]
                                                           / row["train_roofline_samples_per_s"])
        assert 0 < row["latency_roofline_ms"] <= row["latency_ms_per_action"], kind
    # DFO scores 1 + N negatives per sample through the energy MLP: far more arithmetic than BC's one action
    assert res["methods"]["ibc-dfo"]["train_gflop_per_sample"] > 2 * res["methods"]["bc"]["train_gflop_per_sample"]


def test_bfloat16_training_is_timed_against_the_bfloat16_roofline():
    res = run_policies_bench("tiny", "pointnet", ("bc",), n_points=64, n_goal=32, calls=2, warmup=1, train_steps=1,
                             batch_size=8, precision="bfloat16", predict_precision="bfloat16")
    assert res["train_precision"] == res["predict_precision"] == "bfloat16" and res["train_batch_size"] == 8
    row = res["methods"]["bc"]
    assert row["train_roofline_samples_per_s"] == pytest.approx(res["matmul_peak_gflops_bf16"]
                                                                / row["train_gflop_per_sample"])
    assert row["latency_roofline_ms"] == pytest.approx(1e3 * row["predict_gflop"] / res["matmul_peak_gflops_bf16"])
    assert row["train_samples_per_s"] > 0
