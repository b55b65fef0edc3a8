"""DemoStore: round trip, validation of what is appended, locking, and clear errors on corrupt stores."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import zarr

import doughlab.data.store as store_mod
from doughlab.data import FORMAT_VERSION, DatasetError, DemoStore, episode_digest


def make_episode(rng: np.random.Generator, t: int, n: int = 16, m: int = 8) -> dict[str, np.ndarray]:
    return {
        "points": rng.normal(size=(t, n, 3)),  # float64: the store casts to float32
        "goal": rng.normal(size=(t, m, 3)).astype(np.float32),
        "tool": rng.normal(size=(t, 7)).astype(np.float32),
        "action": rng.uniform(-1, 1, size=(t, 3)).astype(np.float32),
        "reward": rng.normal(size=t),  # an extra array keeps its dtype (float64)
    }


@pytest.fixture
def episodes(monkeypatch: pytest.MonkeyPatch) -> list[dict[str, np.ndarray]]:
    # small time chunks (data/points: 5 steps) so that episodes start and end inside chunks
    monkeypatch.setattr(store_mod, "_CHUNK_BYTES", 1000)
    rng = np.random.default_rng(7)
    return [make_episode(rng, t) for t in (5, 9, 1, 70)]


def fill(path: Path, episodes: list[dict[str, np.ndarray]]) -> None:
    with DemoStore(path, "a") as s:
        for i, ep in enumerate(episodes):
            meta = {"config": {"volume": 1.0 + i, "dir": [1, 0, 0]}, "expert_score": 0.5 + 0.1 * i,
                    "loss_curve": [3.0, 2.0, 1.0 / (i + 1)], "seed": i, "np": np.float32(0.25)}
            s.append_episode(f"ep_{i:05d}", ep, meta)


def test_round_trip_arrays_and_meta(tmp_path: Path, episodes: list[dict[str, np.ndarray]]) -> None:
    path = tmp_path / "demos"
    fill(path, episodes)
    with DemoStore(path) as s:
        assert s.n_episodes == 4
        assert s.n_steps == 5 + 9 + 1 + 70
        assert s.episode_keys == ["ep_00000", "ep_00001", "ep_00002", "ep_00003"]
        assert s.episode_ends.tolist() == [5, 14, 15, 85]
        assert s.array_names == ["action", "goal", "points", "reward", "tool"]
        for i, ep in enumerate(episodes):
            got = s.episode(i)
            assert got.key == f"ep_{i:05d}" and got.index == i and got.n_steps == len(ep["action"])
            for name in ("points", "goal", "tool", "action"):
                assert got[name].dtype == np.float32
                assert np.array_equal(got[name], ep[name].astype(np.float32))
            assert got["reward"].dtype == np.float64 and np.array_equal(got["reward"], ep["reward"])
            assert got.meta == {"config": {"volume": 1.0 + i, "dir": [1, 0, 0]},
                                "expert_score": 0.5 + 0.1 * i, "loss_curve": [3.0, 2.0, 1.0 / (i + 1)],
                                "seed": i, "np": 0.25}
        assert s.episode("ep_00002")["action"].shape == (1, 3)
        assert s.episode(-1).key == "ep_00003"
        assert s.verify() == 4
        assert s.expert_scores() == pytest.approx([0.5, 0.6, 0.7, 0.8])
        summ = s.summary()
    assert summ["episodes"] == 4 and summ["steps"] == 85
    assert summ["expert_score_mean"] == pytest.approx(0.65)
    assert summ["steps_per_episode"] == {"min": 1, "mean": 21.25, "max": 70}
    assert summ["arrays"]["points"] == {"step_shape": [16, 3], "dtype": "float32"}
    json.dumps(summ, allow_nan=False)  # plain JSON


def test_raw_zarr_view_is_diffusion_policy_layout(tmp_path: Path, episodes: list) -> None:
    path = tmp_path / "demos"
    fill(path, episodes)
    root = zarr.open_group(path, mode="r")
    ends = root["meta/episode_ends"][:]
    assert ends.tolist() == [5, 14, 15, 85]
    assert root["data/points"].shape == (85, 16, 3) and root["data/action"].shape == (85, 3)
    start = ends[0]
    assert np.array_equal(root["data/action"][start:ends[1]], episodes[1]["action"])
    assert root.attrs["doughlab"]["format_version"] == FORMAT_VERSION


def test_meta_keeps_non_finite_numbers_and_provenance_apart(tmp_path: Path) -> None:
    ep = make_episode(np.random.default_rng(0), 3)
    with DemoStore(tmp_path / "d", "a") as s:
        s.append_episode("a", ep, {"loss_curve": [1.0, float("nan"), float("inf")]},
                         fingerprint="abc", provenance={"wall_s": 1.5})
    with DemoStore(tmp_path / "d") as s:
        e = s.episode("a")
        assert e.meta["loss_curve"][0] == 1.0 and np.isnan(e.meta["loss_curve"][1])
        assert e.meta["loss_curve"][2] == float("inf")
        assert e.fingerprint == "abc" and e.provenance == {"wall_s": 1.5}
        assert s.summary()["expert_score_mean"] is None  # no scores recorded


def test_append_refuses_bad_episodes(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    with DemoStore(tmp_path / "d", "a") as s:
        s.append_episode("ep_0", make_episode(rng, 4), {"seed": 0})
        with pytest.raises(DatasetError, match="'ep_0' is already in the store"):
            s.append_episode("ep_0", make_episode(rng, 4), {})
        bad = make_episode(rng, 4)
        del bad["goal"]
        with pytest.raises(DatasetError, match=r"missing arrays \['goal'\]"):
            s.append_episode("ep_1", bad, {})
        bad = make_episode(rng, 4)
        bad["points"] = bad["points"][:, :8]  # other cloud size than the store holds
        with pytest.raises(DatasetError, match=r"points has per-step shape \(8, 3\)"):
            s.append_episode("ep_1", bad, {})
        bad = make_episode(rng, 4)
        bad["tool"] = bad["tool"][:3]
        with pytest.raises(DatasetError, match="'tool' has 3 steps, action has 4"):
            s.append_episode("ep_1", bad, {})
        bad = make_episode(rng, 4)
        bad["points"][2, 0, 1] = np.nan
        with pytest.raises(DatasetError, match="points contains NaN"):
            s.append_episode("ep_1", bad, {})
        bad = make_episode(rng, 4)
        bad["tool"] = bad["tool"][:, :4]
        with pytest.raises(DatasetError, match=r"need \(T, 7\)"):
            s.append_episode("ep_1", bad, {})
        bad = make_episode(rng, 4)
        bad["other"] = np.zeros(4)
        with pytest.raises(DatasetError, match="differ from the store's"):
            s.append_episode("ep_1", bad, {})
        with pytest.raises(DatasetError, match="not JSON-serialisable"):
            s.append_episode("ep_1", make_episode(rng, 4), {"x": object()})
        with pytest.raises(DatasetError, match="bad episode key"):
            s.append_episode("a/b", make_episode(rng, 4), {})
        with pytest.raises(DatasetError, match="has no steps"):
            s.append_episode("ep_1", make_episode(rng, 0), {})
        assert s.n_episodes == 1  # nothing of the refused episodes was committed
    with DemoStore(tmp_path / "d") as s:
        assert s.n_episodes == 1 and s.n_steps == 4
        with pytest.raises(DatasetError, match="read-only"):
            s.append_episode("ep_1", make_episode(rng, 4), {})


def test_single_writer_lock(tmp_path: Path) -> None:
    path = tmp_path / "d"
    with DemoStore(path, "a"):
        with pytest.raises(DatasetError, match="another process is writing"):
            DemoStore(path, "a")
        DemoStore(path).close()  # readers are not blocked
    DemoStore(path, "a").close()  # released on close


def test_mode_w_replaces_a_store_but_not_other_directories(tmp_path: Path, episodes: list) -> None:
    path = tmp_path / "d"
    fill(path, episodes)
    with DemoStore(path, "w") as s:
        assert s.n_episodes == 0
    assert DemoStore(path).n_episodes == 0
    other = tmp_path / "mine"
    other.mkdir()
    (other / "precious.txt").write_text("keep")
    with pytest.raises(DatasetError, match="refusing to overwrite"):
        DemoStore(other, "w")
    assert (other / "precious.txt").read_text() == "keep"
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no temp dirs left


def test_append_mode_creates_in_an_empty_directory(tmp_path: Path) -> None:
    (tmp_path / "d").mkdir()
    with DemoStore(tmp_path / "d", "a") as s:
        s.append_episode("k", make_episode(np.random.default_rng(2), 3), {"expert_score": 0.7})
    with DemoStore(tmp_path / "d") as s:
        assert s.episode_keys == ["k"] and s.summary()["expert_score_mean"] == pytest.approx(0.7)
    with pytest.raises(DatasetError, match="no zarr.json"):
        (tmp_path / "e").mkdir()
        DemoStore(tmp_path / "e")  # reading never creates


def test_store_attrs(tmp_path: Path) -> None:
    with DemoStore(tmp_path / "d", "a") as s:
        s.update_attrs(preset="tiny", n=3)
        s.update_attrs(n=4)
    assert DemoStore(tmp_path / "d").attrs == {"preset": "tiny", "n": 4}


def test_digest_changes_with_content() -> None:
    a = {"action": np.zeros((2, 3), np.float32)}
    b = {"action": np.zeros((2, 3), np.float32)}
    assert episode_digest(a) == episode_digest(b)
    b["action"][1, 2] = 1e-7
    assert episode_digest(a) != episode_digest(b)


# ------------------------------------------------------------------------------------------- corrupt stores


def _set_root_attr(path: Path, **head: object) -> None:
    doc = json.loads((path / "zarr.json").read_text())
    doc["attributes"]["doughlab"].update(head)
    (path / "zarr.json").write_text(json.dumps(doc))


def _corrupt(kind: str, path: Path) -> None:
    if kind == "missing":
        shutil.rmtree(path)
    elif kind == "file":
        shutil.rmtree(path)
        path.write_text("x")
    elif kind == "empty":
        shutil.rmtree(path)
        path.mkdir()
    elif kind == "root_json":
        (path / "zarr.json").write_text('{"zarr_format": 3, "node_')
    elif kind == "plain_zarr":
        shutil.rmtree(path)
        zarr.open_group(path, mode="w").create_array("x", shape=(2,), dtype="f4")
    elif kind == "zarr_v2":
        shutil.rmtree(path)
        path.mkdir()
        (path / ".zgroup").write_text('{"zarr_format": 2}')
    elif kind == "version":
        _set_root_attr(path, format_version=FORMAT_VERSION + 1)
    elif kind == "kind":
        _set_root_attr(path, kind="policy")
    elif kind == "missing_array":
        shutil.rmtree(path / "data" / "goal")
    elif kind == "ends_beyond_data":
        zarr.open_array(path / "data" / "tool", mode="r+").resize((10, 7))
    elif kind == "ends_not_increasing":
        a = zarr.open_array(path / "meta" / "episode_ends", mode="r+")
        a[1] = 3
    elif kind == "ends_chunk":
        (path / "meta" / "episode_ends" / "c" / "0").write_bytes(b"\x00\x01")
    elif kind == "episode_meta":
        shutil.rmtree(path / "meta" / "episodes" / "000001")
    elif kind == "episode_meta_json":
        (path / "meta" / "episodes" / "000002" / "zarr.json").write_text("{not json")
    elif kind == "n_steps":
        f = path / "meta" / "episodes" / "000000" / "zarr.json"
        doc = json.loads(f.read_text())
        doc["attributes"]["n_steps"] = 6
        f.write_text(json.dumps(doc))
    else:  # pragma: no cover
        raise ValueError(kind)


CORRUPTIONS = {
    "missing": "does not exist",
    "file": "is a file",
    "empty": "no zarr.json",
    "root_json": "root metadata is unreadable",
    "plain_zarr": "no 'doughlab' attribute",
    "zarr_v2": "zarr v2",
    "version": f"format version {FORMAT_VERSION + 1}; this doughlab reads version {FORMAT_VERSION}",
    "kind": "kind 'policy', not a demo store",
    "missing_array": "array data/goal is missing",
    "ends_beyond_data": "inconsistent meta/episode_ends: it ends at step 85 but data/tool has only 10 rows",
    "ends_not_increasing": "episode_ends is not strictly increasing",
    "ends_chunk": "cannot read meta/episode_ends",
    "episode_meta": r"metadata of episode 1 \(meta/episodes/000001\) is missing",
    "episode_meta_json": "not valid JSON",
    "n_steps": "episode 0 \\(ep_00000\\) has 6 steps but episode_ends gives 5",
}


@pytest.mark.parametrize("kind", sorted(CORRUPTIONS))
def test_corrupt_store_gives_clear_error(tmp_path: Path, episodes: list, kind: str) -> None:
    path = tmp_path / "demos"
    fill(path, episodes)
    _corrupt(kind, path)
    for mode in ("r", "a") if kind not in ("missing", "empty") else ("r",):
        with pytest.raises(DatasetError, match=CORRUPTIONS[kind]) as err:
            DemoStore(path, mode).close()
        assert str(path) in str(err.value)


def test_changed_chunk_is_caught_by_verify(tmp_path: Path, episodes: list) -> None:
    path = tmp_path / "demos"
    fill(path, episodes)
    a = zarr.open_array(path / "data" / "action", mode="r+")
    a[6] = a[6] + 0.5  # inside episode 1
    with DemoStore(path) as s:
        s.verify([0])
        with pytest.raises(DatasetError, match=r"episode 1 \(ep_00001\) does not match its recorded digest"):
            s.verify()


def test_config_name_prefers_the_episode_name_then_the_configuration_then_the_default():
    from doughlab.data import config_name

    assert config_name({"config_name": "train-007", "config": {"name": "other"}}) == "train-007"
    assert config_name({"config": {"name": "train-009", "seed": 3}}) == "train-009"
    assert config_name({"config": {"b": 1, "a": 2}}) == '{"a": 2, "b": 1}'
    assert config_name({}, default="episode-4") == "episode-4"
    assert config_name({"config": {"a": 2}}, default="episode-4") == "episode-4"
