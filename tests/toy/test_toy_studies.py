"""Toy studies: implicit policies keep discontinuities sharp and pick a mode; MSE BC smears and averages."""

import dataclasses
import json

import pytest
import torch
from typer.testing import CliRunner

from doughlab.cli.main import app
from doughlab.toy.study import ToySettings, run_study
from doughlab.toy.tasks import evaluate_predictions, make_task, multimodal_branches, nearest_goal, step_function

# smaller than the CLI defaults (2000 steps, 1024 DFO samples, 20 Langevin steps, 64 chains) so that each
# study trains in about a minute on one core
STEP = dict(steps=1000, batch_size=50, hidden=(128, 128, 128), dfo_negatives=64, dfo_samples=512,
            langevin_steps=15, langevin_negatives=32, langevin_chains=32, n_test=1000,
            methods=("bc", "ibc-dfo", "ibc-langevin"))
MULTIMODAL = dict(STEP, steps=500, hidden=(64, 64, 64))


def test_tasks_and_metrics_are_what_they_claim():
    x = torch.tensor([0.0, 0.2499, 0.25, 0.6, 0.99])
    assert step_function(x).tolist() == pytest.approx([-0.6, -0.6, 0.3, -0.2, 0.7])
    assert multimodal_branches(torch.tensor([0.5]))[0].tolist() == pytest.approx([0.8, -0.8])
    obs = torch.tensor([[0.1, 0.1, 0.0, 0.0, 1.0, 1.0], [0.9, 0.8, 0.0, 0.0, 1.0, 1.0]])
    assert nearest_goal(obs).tolist() == [[0.0, 0.0], [1.0, 1.0]]
    d = make_task("multimodal", n_test=50)
    # predicting either branch everywhere is perfect; predicting their mean (0) never hits a mode
    assert evaluate_predictions(d, d.modes[:, 1])["test_mse"] == 0.0
    zero = evaluate_predictions(d, torch.zeros(50, 1))
    assert zero["mode_hit_rate"] == 0.0 and zero["between_modes_rate"] == 1.0
    s = make_task("step", n_train=200, n_test=1000)
    assert 0 < float(s.bracket.float().mean()) < 0.05
    exact = evaluate_predictions(s, s.modes[:, 0])
    assert exact["near_discontinuity_mse"] == 0.0 and exact["test_mse"] == 0.0


@pytest.fixture(scope="module")
def step_study():
    return run_study("step", ToySettings(**STEP))


def test_step_implicit_error_near_discontinuity_at_most_a_fifth_of_bc(step_study):
    r = step_study["results"]
    bc = r["bc"]["near_discontinuity_mse"]
    assert bc > 1e-3  # MSE regression smears the jumps
    for m in ("ibc-dfo", "ibc-langevin"):
        assert r[m]["near_discontinuity_mse"] <= 0.2 * bc, (m, r[m], r["bc"])
        assert r[m]["far_mse"] < 1e-3  # and fits the flat parts


@pytest.fixture(scope="module")
def multimodal_study():
    return run_study("multimodal", ToySettings(**MULTIMODAL))


def test_multimodal_implicit_lands_on_a_mode_mse_averages(multimodal_study):
    r = multimodal_study["results"]
    for m in ("ibc-dfo", "ibc-langevin"):
        assert r[m]["mode_hit_rate"] >= 0.9, (m, r[m])
    assert r["bc"]["mode_hit_rate"] <= 0.1
    assert r["bc"]["between_modes_rate"] >= 0.9  # MSE BC predicts the average of the two modes
    assert float(multimodal_study["predictions"]["bc"].abs().mean()) < 0.15


def test_toy_cli_writes_json_and_plot(tmp_path):
    out, png = tmp_path / "particle.json", tmp_path / "particle.png"
    res = CliRunner().invoke(app, ["toy", "--task", "particle", "--json", str(out), "--plot", str(png),
                                   "--steps", "20", "--n-test", "200"])
    assert res.exit_code == 0, res.output
    doc = json.loads(out.read_text())
    for m in ("bc", "bc-gaussian", "ibc-dfo", "ibc-langevin"):
        assert {"test_mse", "near_discontinuity_mse"} <= set(doc[m])
    assert doc["_meta"]["task"] == "particle"
    assert png.stat().st_size > 10_000


def test_a_particle_task_without_dimensions_is_one_error_line(tmp_path):
    res = CliRunner().invoke(app, ["toy", "--task", "particle", "--json", str(tmp_path / "p.json"), "--dim", "0",
                                   "--methods", "bc"])
    assert res.exit_code == 2 and "error: particle task needs dim ≥ 1, got 0" in res.output
    assert not (tmp_path / "p.json").exists()


def test_diffusion_modes_reuse_one_training_and_change_only_the_sampler():
    s = ToySettings(steps=60, hidden=(32, 32), n_test=300, methods=("diffusion",), diffusion_steps=4,
                    diffusion_modes=(8,))
    r = run_study("step", s)
    one, mode = r["results"]["diffusion"], r["results"]["diffusion@mode8"]
    assert one["final_loss"] == mode["final_loss"] and one["train_seconds"] == mode["train_seconds"]
    assert not torch.equal(r["predictions"]["diffusion"], r["predictions"]["diffusion@mode8"])
    assert mode["predict_seconds"] > 0


def test_mean_shift_rows_share_the_training_and_refine_the_mode_rows():
    s = ToySettings(steps=60, hidden=(32, 32), n_test=300, methods=("diffusion",), diffusion_steps=4,
                    diffusion_modes=(8,), diffusion_mean_shift=5)
    r = run_study("step", s)
    assert set(r["results"]) == {"diffusion", "diffusion@mode8", "diffusion@meanshift8"}
    mode, shifted = r["predictions"]["diffusion@mode8"], r["predictions"]["diffusion@meanshift8"]
    assert r["results"]["diffusion@meanshift8"]["final_loss"] == r["results"]["diffusion"]["final_loss"]
    assert not torch.equal(mode, shifted) and float((mode - shifted).abs().max()) < 0.5
    # the one-draw row is not affected by the mean-shift setting (it needs N > 1 draws)
    plain = run_study("step", dataclasses.replace(s, diffusion_mean_shift=0, diffusion_modes=()))
    assert torch.equal(plain["predictions"]["diffusion"], r["predictions"]["diffusion"])


def test_toy_cli_refuses_a_bad_draw_count(tmp_path):
    res = CliRunner().invoke(app, ["toy", "--task", "step", "--json", str(tmp_path / "s.json"),
                                   "--diffusion-modes", "16,x"])
    assert res.exit_code == 2 and "--diffusion-modes needs comma-separated positive integers" in res.output
    assert not (tmp_path / "s.json").exists()
    res = CliRunner().invoke(app, ["toy", "--task", "step", "--json", str(tmp_path / "s.json"),
                                   "--diffusion-spacing", "uniform"])
    assert res.exit_code == 2 and "timestep_spacing must be one of" in res.output and "'uniform'" in res.output
    assert not (tmp_path / "s.json").exists()
    res = CliRunner().invoke(app, ["toy", "--task", "step", "--json", str(tmp_path / "s.json"),
                                   "--diffusion-mean-shift", "-2"])
    assert res.exit_code == 2 and "need mean_shift_steps ≥ 0" in res.output
    res = CliRunner().invoke(app, ["toy", "--task", "step", "--json", str(tmp_path / "s.json"),
                                   "--methods", "bc,ibc-mcmc"])
    assert res.exit_code == 2 and "unknown toy method(s) ['ibc-mcmc']" in res.output
    assert not (tmp_path / "s.json").exists()


def test_toy_settings_are_checked_on_construction():
    with pytest.raises(ValueError, match="inference_steps"):
        ToySettings(diffusion_steps=0)
    with pytest.raises(ValueError, match="samples"):
        ToySettings(diffusion_samples=0)
