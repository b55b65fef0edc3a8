"""Aggregation (floor, bootstrap CI), configuration subsets, reproduce settings, atomic writes."""

from __future__ import annotations

import json
from collections import Counter

import numpy as np
import pytest

from doughlab.evaluation import reproduce_settings, spread_configs
from doughlab.evaluation.stats import SCORE_FLOOR, aggregate, bootstrap_ci
from doughlab.evaluation.subsets import train_grid_spread
from doughlab.io import write_json
from doughlab.tasks.configs import TRAIN_DISTANCES, TRAIN_RADII


def test_aggregate_pools_configs_and_seeds_and_floors_at_minus_one():
    s = np.array([[0.2, 0.4, 0.6], [0.4, 0.6, -5.0]])
    a = aggregate(s)
    pooled = np.array([0.2, 0.4, 0.6, 0.4, 0.6, SCORE_FLOOR])
    assert a["mean"] == pytest.approx(pooled.mean()) and a["std"] == pytest.approx(pooled.std())
    assert a["mean_raw"] == pytest.approx(np.array([0.2, 0.4, 0.6, 0.4, 0.6, -5.0]).mean())
    assert a["n"] == 6 and a["n_floored"] == 1 and a["n_failed"] == 0
    assert a["seed_std"] == pytest.approx(np.std([0.4, (0.4 + 0.6 - 1.0) / 3]))
    lo, hi = a["ci95"]
    assert lo < a["mean"] < hi and hi - lo < 2 * (pooled.max() - pooled.min())


def test_aggregate_excludes_failed_and_handles_all_failed():
    a = aggregate(np.array([[0.5, np.nan, 0.7]]))
    assert a["n"] == 2 and a["n_failed"] == 1 and a["mean"] == pytest.approx(0.6)
    b = aggregate(np.full((1, 3), np.nan))
    assert b["n"] == 0 and np.isnan(b["mean"])


def test_bootstrap_ci_narrows_with_more_configurations():
    rng = np.random.default_rng(0)
    wide = bootstrap_ci(rng.normal(0.5, 0.2, (1, 10)))
    narrow = bootstrap_ci(rng.normal(0.5, 0.2, (1, 400)))
    assert (narrow[1] - narrow[0]) < 0.5 * (wide[1] - wide[0])
    assert narrow[0] < 0.5 < narrow[1]
    assert bootstrap_ci(np.full((2, 5), 0.3)) == (pytest.approx(0.3), pytest.approx(0.3))


def test_train_spread_covers_every_radius_distance_cell_once():
    grid = train_grid_spread()
    assert len(grid) == 25
    cells = Counter((round(c.radius, 6), c.target_distance) for c in grid)
    assert len(cells) == len(TRAIN_RADII) * len(TRAIN_DISTANCES) and set(cells.values()) == {1}
    rollers = Counter(c.extras["roller_index"] for c in grid)
    assert set(rollers.values()) == {5}  # a Latin square over roller starts
    # preferring demonstrated configurations swaps the roller start within the cell only
    pref = {"train-001", "train-124"}
    g2 = train_grid_spread(prefer=pref)
    assert pref <= {c.name for c in g2}
    assert [(c.radius, c.target_distance) for c in g2] == [(c.radius, c.target_distance) for c in grid]


def test_spread_sizes():
    assert [c.name for c in spread_configs("heldout", 3)] == ["heldout-00", "heldout-04", "heldout-09"]
    assert len(spread_configs("heldout")) == 10 and len(spread_configs("train", 125)) == 125
    forty = spread_configs("train", 40)
    assert len({c.name for c in forty}) == 40 and {c.name for c in train_grid_spread()} <= {c.name for c in forty}
    with pytest.raises(ValueError, match="≥ 1"):
        spread_configs("train", 0)


def test_reproduce_settings_overrides_are_typed_and_checked():
    s = reproduce_settings("tiny", {"demo_episodes": "5", "methods": "bc,expert", "sac_steps": "none",
                                    "val_fraction": "0.2"})
    assert s.demo_episodes == 5 and s.methods == ("bc", "expert") and s.sac_steps is None and s.val_fraction == 0.2
    with pytest.raises(ValueError, match="unknown reproduce setting 'nope'"):
        reproduce_settings("tiny", {"nope": 1})
    with pytest.raises(ValueError, match="methods"):
        reproduce_settings("tiny", {"methods": "bc,dqn"})
    with pytest.raises(ValueError, match="demo_episodes.*number"):
        reproduce_settings("tiny", {"demo_episodes": "many"})
    with pytest.raises(ValueError, match="unknown preset"):
        reproduce_settings("huge")
    # a setting whose default is None takes its number type from its annotation
    e = reproduce_settings("tiny", {"expert_emd_weight": "300", "expert_lr": "0.1", "expert_iterations": "20"})
    assert (e.expert_emd_weight, e.expert_lr, e.expert_iterations) == (300.0, 0.1, 20)
    assert type(e.expert_iterations) is int and e.expert_settings().emd_weight == 300.0
    with pytest.raises(ValueError, match="expert_emd_weight.*≥ 0"):
        reproduce_settings("tiny", {"expert_emd_weight": "-1"})
    with pytest.raises(ValueError, match="expert_emd_weight.*number"):
        reproduce_settings("tiny", {"expert_emd_weight": "abc"})
    assert reproduce_settings("tiny", {"expert_softness": "2000"}).expert_settings().softness == 2000.0
    assert reproduce_settings("tiny").expert_settings().softness is None
    with pytest.raises(ValueError, match="expert_softness.*≥ 0"):
        reproduce_settings("tiny", {"expert_softness": "-5"})
    assert reproduce_settings("tiny", {"expert_reset_at_bounds": "true"}).expert_settings().reset_at_bounds is True
    assert reproduce_settings("tiny").expert_settings().reset_at_bounds is False
    with pytest.raises(ValueError, match="expert_reset_at_bounds: cannot read 'maybe' as true or false"):
        reproduce_settings("tiny", {"expert_reset_at_bounds": "maybe"})
    for key, bad in (("expert_softness", "inf"), ("expert_emd_weight", "nan"), ("expert_lr", "0"),
                     ("expert_lr", "inf"), ("expert_iterations", "-1")):
        with pytest.raises(ValueError, match=f"{key}.*must be"):  # refused before a run directory is made
            reproduce_settings("tiny", {key: bad})


def test_write_json_is_atomic(tmp_path):
    p = tmp_path / "a.json"
    write_json(p, {"x": 1.0, "nan": float("nan")})
    assert json.loads(p.read_text()) == {"x": 1.0, "nan": None}

    class Boom:
        pass

    with pytest.raises(TypeError):
        write_json(p, {"x": Boom()})
    assert json.loads(p.read_text())["x"] == 1.0  # the finished file is untouched
    assert sorted(q.name for q in tmp_path.iterdir()) == ["a.json"]  # no temporary left behind
