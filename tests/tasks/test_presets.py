"""Presets: grids cover the task domain, dt respects CFL, the action budget reaches every target."""

import pytest

from doughlab.tasks.configs import (
    DISC_THICKNESS,
    DOMAIN_XZ,
    DOMAIN_Y,
    ROLLER_RADIUS,
    heldout_configs,
    train_configs,
)
from doughlab.tasks.presets import PRESETS, get_preset


@pytest.mark.parametrize("name", list(PRESETS))
def test_grid_covers_domain_and_cfl(name):
    p = PRESETS[name]
    c = p.sim_config(device="cpu")
    c.validate()  # raises if dt exceeds the CFL bound
    nx, ny, nz = p.grid
    b = p.bound
    assert nx == nz and (nx - 2 * b) * p.dx == pytest.approx(DOMAIN_XZ)
    # first free node layer half a cell above the floor y = 0, side walls at 0 and DOMAIN_XZ
    assert c.origin[1] + b * p.dx == pytest.approx(0.5 * p.dx)
    assert c.origin[0] + b * p.dx == pytest.approx(0.0)
    assert c.origin[1] + (ny - b) * p.dx >= DOMAIN_Y
    assert p.dt * c.material.wave_speed / p.dx <= 0.5


def test_sizes_ordered_and_paper_is_plasticinelab():
    t, q, p = (PRESETS[n] for n in ("tiny", "quick", "paper"))
    assert t.n_particles < q.n_particles < p.n_particles == 10000
    assert p.dx == 1 / 64 and p.horizon == 50 and p.substeps == 20 and p.dt == 1e-4
    assert t.n_cells < q.n_cells < p.n_cells
    with pytest.raises(ValueError, match="unknown preset"):
        get_preset("huge")


@pytest.mark.parametrize("name", list(PRESETS))
def test_action_budget_descends_and_rolls_twice_across(name):
    p = PRESETS[name]
    roll, yaw, vert = p.action_scale
    cfgs = train_configs() + heldout_configs()
    descent = max(c.roller_pos[1] for c in cfgs) - (DISC_THICKNESS + ROLLER_RADIUS)
    steps_down = descent / vert
    roll_path = max(c.target_distance + 2 * 2 * c.disc_radius for c in cfgs)
    assert steps_down + roll_path / roll <= p.horizon
    assert yaw * p.horizon >= 3.14  # a half turn fits in an episode


def test_departure_fields_scale_actions_and_keep_fingerprints():
    q = get_preset("quick")
    half = q.with_(vertical_per_episode=0.3, roll_per_episode=0.6)
    assert half.action_scale[2] == pytest.approx(q.action_scale[2] / 2)
    assert half.action_scale[0] == pytest.approx(q.action_scale[0] / 2)
    # the default summary (hashed into demonstration fingerprints) has exactly the keys it had before
    assert set(q.summary()) == {"name", "grid", "cells", "dx", "particles", "dt", "substeps", "horizon",
                                "substeps_per_episode", "episode_time_s", "action_scale", "n_obs", "n_goal",
                                "emd_samples", "description"}
    assert q.with_(support_threshold=1.7e-4).summary()["support_threshold"] == 1.7e-4
    for bad in ({"support_threshold": 0.0}, {"support_threshold": 1.5}, {"vertical_per_episode": -0.1},
                {"roll_per_episode": float("nan")}, {"substeps": 0}):
        with pytest.raises(ValueError, match="preset quick"):
            q.with_(**bad)


@pytest.mark.parametrize("variant", ["vertical-half", "episode-2x", "support-pl"])
def test_departure_variants_keep_every_target_reachable(variant):
    from doughlab.bench.departures import variant_preset

    p = variant_preset("quick", variant)
    roll, _, vert = p.action_scale
    cfgs = train_configs() + heldout_configs()
    descent = max(c.roller_pos[1] for c in cfgs) - (DISC_THICKNESS + ROLLER_RADIUS)
    assert descent / vert + max(c.target_distance + 2 * c.disc_radius for c in cfgs) / roll <= p.horizon
    with pytest.raises(ValueError, match="unknown variant"):
        variant_preset("quick", "bogus")


def test_support_threshold_sets_the_zero_sdf_zone():
    from doughlab.tasks import load_config, make_target

    cfg = load_config("train-062")
    ours, pl = make_target(cfg, "quick"), make_target(cfg, get_preset("quick").with_(support_threshold=1.7e-4))
    zero_ours, zero_pl = (ours.sdf == 0).sum(), (pl.sdf == 0).sum()
    assert zero_pl < zero_ours  # PL's threshold: a narrower support
    assert (pl.sdf >= ours.sdf - 1e-12).all()
    own = lambda t: float((t.mass * t.sdf).sum())  # noqa: E731  the target's own SDF loss
    assert own(ours) < 1e-6 < own(pl)
