"""The exhaustive grid search of an energy and `doughlab search-check` (does IBC's sampler find its minimum?)."""

import json

import pytest
import torch
from typer.testing import CliRunner

from doughlab.cli.main import app
from doughlab.data import DemoStore
from doughlab.data.synthetic import synthetic_episode, synthetic_jobs
from doughlab.policies import TrainConfig, TrainDataError, load_policy
from doughlab.policies.data import load_run_split, train_from_store
from doughlab.policies.implicit import DFOPolicyConfig
from doughlab.policies.samplers import GridSearchError, check_grid, grid_argmin
from doughlab.policies.search_check import check_policy, check_run


def test_grid_finds_a_quadratics_minimum_to_the_refined_spacing():
    c = torch.tensor([[0.3137, -0.71, 0.05], [-0.999, 0.5, 0.9], [1.7, -2.0, 0.123]])  # the last row off the box
    energy = lambda a: ((a - c[:, None]) ** 2).sum(-1)  # noqa: E731
    best = grid_argmin(energy, 3, 3, points=41)
    # coarse spacing 0.05, refined by a 9-point grid over ±0.05: spacing 0.0125, so within half of it
    assert (best - c.clamp(-1, 1)).abs().max() <= 0.0125 / 2 + 1e-6
    assert torch.equal(best[2, :2], torch.tensor([1.0, -1.0]))  # off the box: its nearest corner of the box
    # chunked energies give the same argmin
    assert torch.equal(grid_argmin(energy, 3, 3, points=41, chunk=1000), best)


def test_grid_sizes_are_checked():
    check_grid(0)
    check_grid(81, 3)  # 531,441 candidates fit
    for bad in (1, -2, 2.5, True):
        with pytest.raises(GridSearchError, match="inference_grid is 0"):
            check_grid(bad)
    with pytest.raises(GridSearchError, match="41-point grid over 4 action dimensions is 2,825,761"):
        check_grid(41, 4)
    with pytest.raises(GridSearchError):
        DFOPolicyConfig(inference_grid=1)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("search")
    with DemoStore(root / "store", mode="w") as s:
        for job in synthetic_jobs(6, seed=2, steps=(5, 8), n_points=48, n_goal=24):
            r = synthetic_episode(job)
            s.append_episode(job.key, r.arrays, r.meta)
    cfg = TrainConfig(steps=4, batch_size=8, ckpt_every=2, tensorboard=False, progress=False)
    for kind in ("ibc-dfo", "bc"):
        train_from_store(kind, root / "store", root / kind, cfg, val_fraction=0.34, preset="tiny",
                         encoder="pointnet")
    return root


def test_the_runs_own_split_is_loaded(run):
    log = json.loads((run / "bc" / "train_log.json").read_text())
    val = load_run_split(run / "bc", "val")
    with DemoStore(run / "store") as s:
        actions = torch.cat([torch.from_numpy(s.episode(i)["action"]) for i in log["data"]["val_episodes"]])
    assert torch.equal(val.actions, actions)
    with pytest.raises(TrainDataError, match="holds no train_log.json"):
        load_run_split(run, "val")
    with pytest.raises(TrainDataError, match="no demonstration store at"):
        load_run_split(run / "bc", "train", data=run / "moved")


def test_the_gap_is_zero_for_the_grid_itself_and_positive_for_a_bad_sampler(run):
    policy = load_policy(run / "ibc-dfo" / "best")
    obs, actions = load_run_split(run / "ibc-dfo", "val").take(torch.arange(6))
    points = 21

    def as_grid(feats, generator=None):
        return grid_argmin(policy.energy_fn(feats), feats.shape[0], policy.action_dim, points)

    policy._sample = as_grid
    same = check_policy(policy, obs, actions, grid_points=points, batch=4)
    assert same["grid"]["energy_gap_mean"] == 0 and same["grid"]["sampler_to_grid"] == [0.0] * 3
    assert same["action_error"] == same["grid"]["grid_error"] and same["observations"] == 6
    assert same["large_error_share"] == same["grid"]["grid_large_error_share"]
    assert all(0 <= x <= 1 for x in same["large_error_share"])
    assert same["resample_spread"] == [0.0] * 3  # the grid is deterministic
    env = policy.normalizer.unnormalize_action(policy.prepare_action(actions)).clamp(-1, 1)
    assert same["demo_at_bound"] == [round(float(x), 4) for x in (env.abs() >= 0.999).float().mean(0)]
    assert min(same["jitter_sensitivity"]) >= 0
    calm = check_policy(policy, obs, actions, grid_points=points, batch=4, jitter_std=0.0)
    assert calm["jitter_sensitivity"] == [0.0] * 3 and calm["action_error"] == same["action_error"]
    assert same["grid"]["demo_gap_mean"] >= 0  # nothing on the box is below the grid's minimum, to its resolution

    def worst(feats, generator=None):  # the grid's maximum: the search that fails the most
        return grid_argmin(lambda a: -policy.energy_fn(feats)(a), feats.shape[0], policy.action_dim, points)

    policy._sample = worst
    bad = check_policy(policy, obs, actions, grid_points=points, batch=4)
    assert bad["grid"]["energy_gap_mean"] > 0 and bad["grid"]["share_gap_above_tol"] > 0
    assert min(bad["grid"]["sampler_to_grid"]) > 0


def test_search_check_cli(run, tmp_path):
    out = tmp_path / "check.json"
    r = CliRunner().invoke(app, ["search-check", str(run / "ibc-dfo"), str(run / "bc"), "--grid", "11",
                                 "--observations", "5", "--split", "train", "--json", str(out),
                                 "--workers", "2"])
    assert r.exit_code == 0, r.output
    data = json.loads(out.read_text())
    assert [c["kind"] for c in data["runs"]] == ["ibc-dfo", "bc"] and data["runs"][0]["observations"] == 5
    assert data["runs"][1]["grid"] is None and data["runs"][0]["grid"]["points"] == 11
    direct = check_run(run / "ibc-dfo", "train", grid_points=11, max_obs=5)
    assert direct["action_error"] == data["runs"][0]["action_error"]  # seeded: the same numbers
    label = "ibc-dfo (single-frame, train)"
    assert data["summary"][label]["grid"]["energy_gap_mean"] == direct["grid"]["energy_gap_mean"]
    r = CliRunner().invoke(app, ["search-check", str(run / "bc"), str(tmp_path)])
    assert r.exit_code == 2 and "not a policy checkpoint" in r.output
    (tmp_path / "best").mkdir()
    (tmp_path / "best" / "config.json").write_text((run / "bc" / "best" / "config.json").read_text())
    r = CliRunner().invoke(app, ["search-check", str(tmp_path)])
    assert r.exit_code == 2 and "holds no train_log.json" in r.output


def test_inference_grid_override_acts_by_the_grid(run):
    grid = load_policy(run / "ibc-dfo" / "best", overrides={"inference_grid": 11})
    obs, _ = load_run_split(run / "ibc-dfo", "val").take(torch.arange(3))
    x, _ = grid.prepare_obs(obs)
    with torch.no_grad():
        feats = grid.encoder(x)
        expected = grid_argmin(grid.energy_fn(feats), 3, grid.action_dim, 11)
        assert torch.equal(grid._act(feats), expected)
    # a grid too large for the action is refused when the policy is built, in one line
    with pytest.raises(GridSearchError, match="at most"):
        load_policy(run / "ibc-dfo" / "best", overrides={"inference_grid": 200})
