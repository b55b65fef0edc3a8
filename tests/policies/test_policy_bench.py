"""`doughlab bench policies`: per-inference and per-executed-action latency with action chunks."""

import pytest

from doughlab.bench.policies import run_policies_bench


def test_latency_per_action_is_the_chunk_inference_over_the_executed_actions():
    res = run_policies_bench("tiny", "pointnet", ("bc", "diffusion"), n_points=64, n_goal=32, calls=3, warmup=1,
                             train_steps=1, batch_size=8, chunk=4, execute=2)
    assert res["chunk"] == 4 and res["execute"] == 2
    for kind, row in res["methods"].items():
        assert row["latency_ms_per_action"] == pytest.approx(row["latency_ms_median"] / 2), kind
        assert row["cpu_ms_per_action"] == pytest.approx(row["cpu_ms_median"] / 2), kind
        assert row["meets_target"] == (row["latency_ms_per_action"] <= row["target_ms"])
    assert res["methods"]["diffusion"]["denoiser"] == "mlp" and res["methods"]["diffusion"]["target_ms"] == 20.0
    with pytest.raises(ValueError, match="execute"):
        run_policies_bench("tiny", "pointnet", ("bc",), chunk=2, execute=3)
