"""``doughlab bench sim``: the SVD and adjoint comparisons, the phase split and the CLI's JSON."""

import json

import pytest
from typer.testing import CliRunner

from doughlab.bench.sim import compare_svd, compare_variants, write_result
from doughlab.cli.main import app


def test_bench_sim_reports_both_svd_methods_and_the_phase_split(tmp_path):
    out = write_result(compare_svd(particles=200, grid=(12, 12, 12), substeps=20, segment=10, rounds=1),
                       tmp_path / "sim.json")
    assert {"warp", "jacobi", "speedup_forward", "speedup_grad", "cpu_speedup_forward"} <= set(out)
    assert (tmp_path / "sim.json").exists()
    for r in (out["warp"], out["jacobi"]):
        per_substep_ms = 1e3 / r["cpu_substeps_per_s"]
        phases = r["p2g_ms"] + r["grid_ms"] + r["g2p_ms"] + r["clear_ms"]
        assert all(r[k] > 0 for k in ("p2g_ms", "grid_ms", "g2p_ms", "grad_over_forward", "peak_rss_mb"))
        assert r["substeps"] == 20 and r["n_particles"] == 200
        assert phases + r["other_ms"] == pytest.approx(per_substep_ms)
        assert 0 < r["stress_ms"] < r["p2g_ms"]
        assert r["adjoint_ms"] == pytest.approx(r["adj_p2g_ms"] + r["adj_grid_ms"] + r["adj_g2p_ms"])
    assert out["jacobi"]["svd"] == "jacobi" and out["warp"]["svd"] == "warp"


def test_bench_sim_compares_the_hand_written_and_warps_adjoints(tmp_path):
    out = compare_variants("adjoint", particles=200, grid=(12, 12, 12), substeps=20, segment=10, rounds=1)
    assert out["hand"]["adjoint"] == "hand" and out["auto"]["adjoint"] == "auto"
    assert out["hand"]["adjoint_ms"] > 0 and out["cpu_speedup_grad"] > 0


def test_bench_sim_cli_compares_cold_and_warm_jacobi(tmp_path):
    """``bench sim --compare-warm`` runs both Jacobi starts and writes both, with their speed-up."""
    out = tmp_path / "warm.json"
    res = CliRunner().invoke(app, ["bench", "sim", "--particles", "200", "--grid", "12", "12", "12", "--substeps",
                                   "20", "--segment", "10", "--compare-warm", "--json", str(out)])
    assert res.exit_code == 0, res.output
    data = json.loads(out.read_text())
    assert data["jacobi"]["svd"] == "jacobi" and data["jacobi-warm"]["svd"] == "jacobi-warm"
    assert data["speedup_forward"] == pytest.approx(data["jacobi"]["forward_episode_s"]
                                                    / data["jacobi-warm"]["forward_episode_s"])


def test_bench_sim_cli_reports_the_best_of_its_repeats(tmp_path):
    """``bench sim --repeats N`` times N forward/gradient pairs; the ratio is that of the best of each."""
    out = tmp_path / "sim.json"
    res = CliRunner().invoke(app, ["bench", "sim", "--particles", "200", "--grid", "12", "12", "12", "--substeps",
                                   "20", "--segment", "10", "--repeats", "2", "--json", str(out)])
    assert res.exit_code == 0, res.output
    data = json.loads(out.read_text())
    assert data["repeats"] == 2 and data["adjoint"] == "hand"
    assert data["grad_over_forward"] == pytest.approx(data["grad_episode_s"] / data["forward_episode_s"])
    assert data["adj_grid_ms"] > 0 and data["adjoint_ms"] == pytest.approx(
        data["adj_p2g_ms"] + data["adj_grid_ms"] + data["adj_g2p_ms"])
