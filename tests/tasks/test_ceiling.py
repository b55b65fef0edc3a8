"""The metric's ceiling: a perfect disc of other particles scores below 1, by the subsampling noise of the EMD."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from doughlab.tasks.ceiling import perfect_disc_scores, score_ceiling
from doughlab.tasks.configs import heldout_configs, load_config
from doughlab.tasks.metric import normalized_emd
from doughlab.tasks.presets import get_preset
from doughlab.tasks.scene import dough_particles, target_particles


def test_a_perfect_disc_of_other_particles_scores_below_one():
    cfg = load_config("train-062")
    p = get_preset("quick")
    x0, target = dough_particles(cfg, p.n_particles), target_particles(cfg, p.n_particles)
    assert normalized_emd(x0, target, target, p.emd_samples, cfg.seed) == pytest.approx(1.0)  # its own particles
    s = perfect_disc_scores(cfg, "quick", draws=2)
    assert s.shape == (2,) and np.all(s < 0.97) and np.all(s > 0.7) and s[0] != s[1]
    # the gap is the EMD's subsampling noise: it shrinks as the subsample grows
    assert perfect_disc_scores(cfg, "quick", draws=2, emd_samples=256).mean() < s.mean()
    with pytest.raises(ValueError, match="draws"):
        perfect_disc_scores(cfg, "quick", draws=0)


def test_ceiling_summary_and_cli(tmp_path):
    from doughlab.cli.main import app

    cfgs = heldout_configs()[:3]
    r = score_ceiling(cfgs, "tiny", draws=1)
    assert list(r["per_config"]) == [c.name for c in cfgs] and r["min"] <= r["mean"] <= r["max"] < 1
    res = CliRunner().invoke(app, ["configs", "ceiling", "--preset", "tiny", "--draws", "1",
                                   "--json", str(tmp_path / "c.json")])
    assert res.exit_code == 0, res.output
    saved = json.loads((tmp_path / "c.json").read_text())
    assert saved["split"] == "heldout" and len(saved["per_config"]) == 10 and saved["mean"] < 1
    assert saved["per_config"][cfgs[0].name] == pytest.approx(r["per_config"][cfgs[0].name])
    res = CliRunner().invoke(app, ["configs", "ceiling", "--split", "validation"])
    assert res.exit_code == 2 and "validation" in res.output
