"""Configurations: canonical sets, validation naming the field, JSON round trip."""

import json
import math

import numpy as np
import pytest

from doughlab.tasks.configs import (
    HELDOUT_DISTANCES,
    HELDOUT_RADII,
    ConfigError,
    TaskConfig,
    heldout_configs,
    load_config,
    train_configs,
    volume_of_radius,
)


@pytest.fixture(scope="module")
def train():
    return train_configs()


@pytest.fixture(scope="module")
def heldout():
    return heldout_configs()


def test_set_sizes_and_grid(train, heldout):
    assert len(train) == 125 and len(heldout) == 10
    assert len({round(c.volume, 12) for c in train}) == 5
    assert len({c.target_distance for c in train}) == 5
    assert len({c.extras["roller_index"] for c in train}) == 5
    assert len({c.name for c in train + heldout}) == 135
    # the 5×5×5 grid: every (volume, distance, roller start) combination exactly once
    keys = {(c.extras["radius_index"], c.extras["distance_index"], c.extras["roller_index"]) for c in train}
    assert len(keys) == 125


def test_heldout_outside_training_ranges(train, heldout):
    vmin, vmax = min(c.volume for c in train), max(c.volume for c in train)
    dmin, dmax = min(c.target_distance for c in train), max(c.target_distance for c in train)
    for c in heldout:
        assert c.volume < vmin or c.volume > vmax, c.name
        assert c.target_distance < dmin or c.target_distance > dmax, c.name
    assert {round(c.radius, 6) for c in heldout} == {round(r, 6) for r in HELDOUT_RADII}
    assert {c.target_distance for c in heldout} == set(HELDOUT_DISTANCES)
    # both smaller and larger doughs are held out
    assert any(c.volume < vmin for c in heldout) and any(c.volume > vmax for c in heldout)


def test_canonical_sets_are_fixed_and_valid(train, heldout):
    again = train_configs()
    assert [c.to_json() for c in again] == [c.to_json() for c in train]
    for c in train + heldout:
        c.validate()
        # roller heading is within 60° of the target direction (mod 180°)
        u = np.array([math.cos(c.target_angle), math.sin(c.target_angle)])
        h = np.array([math.sin(c.roller_yaw), math.cos(c.roller_yaw)])
        assert abs(u @ h) >= math.cos(math.radians(60)) - 1e-9


def test_json_round_trip(train, tmp_path):
    c = train[37]
    back = TaskConfig.from_json(c.to_json())
    assert back == c and back.to_dict() == c.to_dict()
    path = tmp_path / "c.json"
    path.write_text(c.to_json())
    assert load_config(str(path)) == c
    assert load_config("train-037") == c
    assert load_config(c.to_dict()) == c


def test_a_config_file_s_errors_name_the_file(train, tmp_path):
    bad_json = tmp_path / "broken.json"
    bad_json.write_text('{"volume": ')
    with pytest.raises(ConfigError, match="broken.json: not valid JSON") as e:
        load_config(str(bad_json))
    assert e.value.field == str(bad_json)
    bad_field = tmp_path / "negative.json"
    bad_field.write_text(json.dumps(_edit(train[0], volume=-1e-3)))
    with pytest.raises(ConfigError, match=r"volume: .*\(in .*negative.json\)") as e:
        load_config(str(bad_field))
    assert e.value.field == "volume"


def _edit(c, **kw):
    d = c.to_dict()
    d.update(kw)
    return d


@pytest.mark.parametrize("edit, field", [
    (dict(volume=0.0), "volume"),
    (dict(volume=-1e-3), "volume"),
    (dict(dough_pos=[0.02, 0.3]), "dough_pos"),
    (dict(dough_pos=[0.3, 0.9]), "dough_pos"),
    (dict(target_distance=0.4), "target_distance"),
    (dict(target_distance=-0.1), "target_distance"),
    (dict(seed=-3), "seed"),
    (dict(volume=float("nan")), "volume"),
])
def test_invalid_configs_name_the_field(train, edit, field):
    with pytest.raises(ConfigError) as e:
        TaskConfig.from_dict(_edit(train[0], **edit))
    assert e.value.field == field and field in str(e.value)


def test_roller_overlapping_dough_is_rejected(train):
    c = train[0]
    inside = [c.dough_pos[0], c.radius, c.dough_pos[1]]
    with pytest.raises(ConfigError, match="roller_pos.*overlaps"):
        TaskConfig.from_dict(_edit(c, roller_pos=inside))
    with pytest.raises(ConfigError, match="roller_pos"):
        TaskConfig.from_dict(_edit(c, roller_pos=[c.roller_pos[0], 0.01, c.roller_pos[2]]))


def test_target_leaving_domain_is_unreachable(train):
    c = train[0]
    # push the target disc through the wall nearest to the dough
    x, z = c.dough_pos
    with pytest.raises(ConfigError, match="target_distance.*unreachable"):
        TaskConfig.from_dict(_edit(c, dough_pos=[0.12, z], target_angle=math.pi, target_distance=0.08))
    assert volume_of_radius(c.radius) == pytest.approx(c.volume)


def test_unknown_or_missing_fields():
    with pytest.raises(ConfigError, match="colour"):
        TaskConfig.from_dict({"colour": 1})
    with pytest.raises(ConfigError, match="volume.*missing"):
        TaskConfig.from_dict({"dough_pos": [0.3, 0.3]})
    with pytest.raises(ConfigError, match="train-999"):
        load_config("train-999")
    assert json.loads(heldout_configs()[0].to_json())["name"] == "heldout-00"
