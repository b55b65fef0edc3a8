"""Targets (same volume as the dough), grid mass, SDF, and the EMD metric."""

import math

import numpy as np
import pytest
import torch

from doughlab.tasks.configs import DISC_THICKNESS, heldout_configs, train_configs
from doughlab.tasks.metric import emd, normalized_emd
from doughlab.tasks.presets import PRESETS, get_preset
from doughlab.tasks.scene import (
    disc_sdf,
    dough_particles,
    grid_node_positions,
    make_target,
    target_particles,
)


@pytest.mark.parametrize("cfg", [train_configs()[0], train_configs()[124], heldout_configs()[9]],
                         ids=lambda c: c.name)
def test_target_disc_has_the_dough_volume(cfg):
    R = cfg.disc_radius
    assert math.pi * R ** 2 * DISC_THICKNESS == pytest.approx(cfg.volume, rel=1e-12)
    t = target_particles(cfg, 20000)
    g = cfg.target_center
    r = np.hypot(t[:, 0] - g[0], t[:, 2] - g[2])
    assert t[:, 1].min() >= 0 and t[:, 1].max() <= DISC_THICKNESS and r.max() <= R
    # the particles fill the disc: its volume from the particles' extent matches the dough's
    est = math.pi * np.quantile(r, 0.999) ** 2 * (t[:, 1].max() - t[:, 1].min())
    assert est == pytest.approx(cfg.volume, rel=0.02)
    # uniform in the disc: half the particles inside radius R/√2
    assert np.mean(r < R / math.sqrt(2)) == pytest.approx(0.5, abs=0.02)
    d = dough_particles(cfg, 20000)
    assert np.linalg.norm(d - cfg.dough_center, axis=1).max() <= cfg.radius * (1 + 1e-9) + 1e-4
    assert d[:, 1].min() >= 0


def test_grid_mass_matches_simulator_and_sdf():
    from doughlab.sim import grid_mass

    p = get_preset("tiny")
    cfg = train_configs()[60]
    tgt = make_target(cfg, p)
    assert tgt.mass.sum() == pytest.approx(1.0)
    sim_m = grid_mass(torch.tensor(tgt.particles)[None], 1.0 / p.n_particles, p.sim_config(device="cpu"))[0]
    np.testing.assert_allclose(sim_m.numpy(), tgt.mass, atol=1e-12)
    nodes = grid_node_positions(p)
    # zero inside, distance outside: a node 0.1 above the disc centre is 0.1 − thickness away
    g = cfg.target_center
    assert disc_sdf(np.array([g[0], 0.02, g[2]]), cfg) == 0.0
    assert disc_sdf(np.array([g[0], 0.1, g[2]]), cfg) == pytest.approx(0.1 - DISC_THICKNESS)
    assert tgt.sdf.shape == nodes.shape[:3] and tgt.sdf.min() == 0.0
    assert (tgt.sdf[tgt.mass > 1e-6] == 0).all() and (tgt.sdf[tgt.mass == 0] > 0).all()
    # far from the disc the support SDF approaches the analytic distance to the disc (within ~2 cells)
    far = tgt.sdf > 0.1
    diff = tgt.sdf[far] - disc_sdf(nodes[far], cfg)
    assert np.abs(diff).max() < 2 * p.dx


def test_emd_exact_values():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(300, 3))
    assert emd(a, a) == 0.0
    shift = np.array([0.3, -0.1, 0.2])
    assert emd(a, a + shift) == pytest.approx(np.linalg.norm(shift), rel=1e-9)
    # subsampling: 100 of 300 points, same seed → same value; symmetric
    assert emd(a, a + shift, n_samples=100, seed=4) == pytest.approx(np.linalg.norm(shift), rel=1e-9)
    b = rng.normal(size=(300, 3)) + 1.0
    assert emd(a, b) == pytest.approx(emd(b, a), rel=1e-9)
    with pytest.raises(ValueError, match="NaN"):
        emd(a, np.full((3, 3), np.nan))


def test_normalized_emd_noop_zero_perfect_one():
    cfg = train_configs()[10]
    n = PRESETS["tiny"].n_particles
    p0, pg = dough_particles(cfg, n), target_particles(cfg, n)
    assert normalized_emd(p0, p0, pg) == pytest.approx(0.0, abs=1e-12)
    assert normalized_emd(p0, pg, pg) == pytest.approx(1.0, abs=1e-12)
    halfway = 0.5 * (p0 + pg)
    assert 0.2 < normalized_emd(p0, halfway, pg) < 0.8
    far = p0 + np.array([1.0, 0.0, 0.0])
    assert normalized_emd(p0, far, pg) < 0


def test_initial_emd_is_emd_remembered_by_the_clouds_bytes():
    from doughlab.tasks import metric

    rng = np.random.default_rng(0)
    p, q = rng.normal(size=(300, 3)), rng.normal(size=(300, 3)) + 0.5
    metric._INITIAL_EMD.clear()
    d = metric.initial_emd(p, q, 128, seed=2)
    assert d == emd(p, q, 128, seed=2) and len(metric._INITIAL_EMD) == 1
    assert metric.initial_emd(p.copy(), q.copy(), 128, seed=2) == d and len(metric._INITIAL_EMD) == 1  # a hit
    moved = p.copy()
    moved[0, 0] += 1e-9  # other bytes: computed anew
    assert metric.initial_emd(moved, q, 128, seed=2) == emd(moved, q, 128, seed=2)
    assert metric.initial_emd(p, q, 128, seed=3) == emd(p, q, 128, seed=3)
    assert len(metric._INITIAL_EMD) == 3
    with pytest.raises(ValueError, match="NaN"):
        metric.initial_emd(np.full((10, 3), np.nan), q)
