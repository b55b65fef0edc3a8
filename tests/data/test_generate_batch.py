"""generate_episodes with batch=B: B jobs per executor task, still committed, resumed and failed per episode."""

from __future__ import annotations

from pathlib import Path

import pytest
from demo_helpers import N_REF, assert_same_store

from doughlab.data import DemoStore, generate_episodes
from doughlab.data.synthetic import synthetic_batch, synthetic_episode, synthetic_jobs
from doughlab.parallel import make_executor


@pytest.mark.parametrize("workers", [1, 2])
def test_batched_generation_equals_one_at_a_time(tmp_path: Path, reference_store: Path, workers: int) -> None:
    path = tmp_path / "demos"
    with make_executor("local", workers=workers) as ex:
        out = generate_episodes(path, synthetic_jobs(N_REF), synthetic_episode, ex, progress=False, batch=5,
                                batch_fn=synthetic_batch)  # tasks of 5, 5 and 2 jobs
    assert (out["written"], out["episodes"], out["failed"]) == (N_REF, N_REF, {})
    assert_same_store(path, reference_store)  # same episodes, same order, bit for bit
    with DemoStore(path) as s:
        provs = [s.episode(i).provenance for i in range(N_REF)]
    assert [p["batch"] for p in provs] == [5] * 10 + [2] * 2


def test_batched_generation_resumes_per_episode(tmp_path: Path, reference_store: Path) -> None:
    path = tmp_path / "demos"
    out = generate_episodes(path, synthetic_jobs(N_REF)[:7], synthetic_episode, progress=False, batch=4,
                            batch_fn=synthetic_batch)
    assert out["written"] == 7
    out = generate_episodes(path, synthetic_jobs(N_REF), synthetic_episode, progress=False, batch=4,
                            batch_fn=synthetic_batch)
    assert (out["skipped"], out["written"]) == (7, N_REF - 7)
    assert_same_store(path, reference_store)


def test_a_failing_batch_fails_its_episodes_only(tmp_path: Path, reference_store: Path) -> None:
    path = tmp_path / "demos"
    jobs = synthetic_jobs(N_REF, fail_keys=("ep_00005",))
    out = generate_episodes(path, jobs, synthetic_episode, progress=False, on_error="skip", batch=4,
                            batch_fn=synthetic_batch)
    assert sorted(out["failed"]) == ["ep_00004", "ep_00005", "ep_00006", "ep_00007"]  # the batch of ep_00005
    assert "synthetic failure of ep_00005" in out["failed"]["ep_00004"]
    with DemoStore(path) as s:
        assert s.episode_keys == [f"ep_{i:05d}" for i in (0, 1, 2, 3, 8, 9, 10, 11)]
    out = generate_episodes(path, synthetic_jobs(N_REF), synthetic_episode, progress=False, batch=4,
                            batch_fn=synthetic_batch)
    assert (out["skipped"], out["written"]) == (8, 4)
    with DemoStore(path) as s, DemoStore(reference_store) as ref:
        assert sorted(s.episode_keys) == ref.episode_keys  # resumed; unordered after the failure
        for key in ref.episode_keys:
            assert s.digest(s.episode_keys.index(key)) == ref.digest(ref.episode_keys.index(key))


def test_bad_batch_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="batch must be a positive integer"):
        generate_episodes(tmp_path / "d", synthetic_jobs(2), synthetic_episode, progress=False, batch=0)
    with pytest.raises(ValueError, match="needs a batch_fn"):
        generate_episodes(tmp_path / "d", synthetic_jobs(2), synthetic_episode, progress=False, batch=2)
