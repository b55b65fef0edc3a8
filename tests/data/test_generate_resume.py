"""generate_episodes: resume after a kill (every episode exactly once, identical content), skip, errors."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zarr
from demo_helpers import N_REF, assert_same_store

from doughlab.data import DatasetError, DemoStore, GenerationError, Job, generate_episodes
from doughlab.data.synthetic import synthetic_episode, synthetic_jobs

CHILD = Path(__file__).with_name("_generate_child.py")


def run_child(cfg: dict, **popen: object) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, str(CHILD), json.dumps(cfg)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, **popen)


def assert_clean_prefix(path: Path, reference: Path, n: int) -> None:
    """The store holds exactly the reference's first n episodes, bit for bit."""
    with DemoStore(path) as s, DemoStore(reference) as ref:
        assert s.n_episodes == n
        assert s.episode_keys == ref.episode_keys[:n]
        assert s.n_steps == (ref.episode_ends[n - 1] if n else 0)
        for i in range(n):
            assert s.digest(i) == ref.digest(i) and s.meta(i) == ref.meta(i)
            assert np.array_equal(s.episode(i)["points"], ref.episode(i)["points"])
    # the raw zarr view agrees with the committed episodes (what diffusion_policy-style readers see)
    assert zarr.open_array(path / "meta" / "episode_ends", mode="r").shape == (n,)


def assert_no_leftovers(path: Path) -> None:
    with DemoStore(path) as s:
        n_steps, n = s.n_steps, s.n_episodes
        names = s.array_names
    for name in names:
        assert zarr.open_array(path / "data" / name, mode="r").shape[0] == n_steps
    groups = sorted(p.name for p in (path / "meta" / "episodes").iterdir() if p.is_dir())
    assert groups == [f"{i:06d}" for i in range(n)]
    assert not [p for p in path.rglob("*") if "doughlab-tmp" in p.name]


# (phase, episode index at which the writer is SIGKILLed, episodes committed at that moment)
CRASHES = [
    ("data:points", 0, 0),  # first episode, only some data arrays exist yet
    ("ends_chunk_written", 0, 0),
    ("data:tool", 2, 2),  # some arrays have rows of episode 2, others not
    ("data_written", 2, 2),
    ("meta_written", 2, 2),  # an orphan meta group of episode 2
    ("ends_chunk_written", 2, 2),  # entry 2 written in the chunk, not yet in the shape
    ("committed", 2, 3),
]


@pytest.mark.parametrize(("phase", "index", "committed"), CRASHES)
def test_kill_during_commit_then_resume(tmp_path: Path, reference_store: Path, phase: str, index: int,
                                        committed: int) -> None:
    path = tmp_path / "demos"
    proc = run_child({"store": str(path), "n": N_REF, "crash": [phase, index]})
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGKILL, err.decode()
    assert_clean_prefix(path, reference_store, committed)  # a reader sees only whole episodes
    DemoStore(path, "a").close()  # a writer opening the store removes what the killed one left
    assert_no_leftovers(path)
    assert_clean_prefix(path, reference_store, committed)
    out = generate_episodes(path, synthetic_jobs(N_REF), synthetic_episode, progress=False)
    assert (out["skipped"], out["written"], out["episodes"]) == (committed, N_REF - committed, N_REF)
    assert_same_store(path, reference_store)
    assert_no_leftovers(path)


def test_sigkill_mid_run_with_workers_then_resume(tmp_path: Path, reference_store: Path) -> None:
    """A real run on 2 worker processes, killed (with its workers) at an arbitrary moment, then resumed."""
    path = tmp_path / "demos"
    proc = run_child({"store": str(path), "n": N_REF, "delay": 0.25, "workers": 2}, start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        n = 0
        while n < 3:
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < deadline, "generation did not progress"
            time.sleep(0.05)
            if (path / "zarr.json").exists():
                with DemoStore(path) as s:  # a reader while the writer works
                    n = s.n_episodes
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the child and its worker processes
        proc.communicate(timeout=30)
    with DemoStore(path) as s:
        n = s.n_episodes
    assert 3 <= n < N_REF
    assert_clean_prefix(path, reference_store, n)
    out = generate_episodes(path, synthetic_jobs(N_REF), synthetic_episode, progress=False)
    assert out["skipped"] == n and out["written"] == N_REF - n
    assert_same_store(path, reference_store)
    assert_no_leftovers(path)


def test_rerun_of_a_finished_store_writes_nothing(tmp_path: Path, reference_store: Path) -> None:
    path = tmp_path / "demos"
    generate_episodes(path, synthetic_jobs(5), synthetic_episode, progress=False)
    out = generate_episodes(path, synthetic_jobs(N_REF), synthetic_episode, progress=True)
    assert (out["skipped"], out["written"], out["episodes"]) == (5, N_REF - 5, N_REF)
    out = generate_episodes(path, synthetic_jobs(N_REF), synthetic_episode, progress=False)
    assert (out["skipped"], out["written"]) == (N_REF, 0)
    ref_mean = DemoStore(reference_store).summary()["expert_score_mean"]
    assert out["expert_score_mean"] == pytest.approx(ref_mean)
    assert_same_store(path, reference_store)


def test_on_result_counts_the_jobs_this_call_runs(tmp_path: Path) -> None:
    """``on_result(finished, todo)``: once before the first job, then after each; stored episodes are not counted,
    and the reproduce progress mirror (``progress.json``) follows it during the demonstrations."""
    from doughlab.evaluation.progress import Progress

    path = tmp_path / "demos"
    generate_episodes(path, synthetic_jobs(2), synthetic_episode, progress=False)
    prog = Progress(tmp_path, 1, enabled=False)
    prog.stage("demos")
    calls, mirrored = [], []

    def on_result(finished: int, todo: int) -> None:
        calls.append((finished, todo))
        prog.set_total(todo) if finished == 0 else prog.advance()
        mirrored.append(json.loads((tmp_path / "progress.json").read_text()))

    generate_episodes(path, synthetic_jobs(5), synthetic_episode, progress=False, on_result=on_result)
    assert calls == [(0, 3), (1, 3), (2, 3), (3, 3)]
    assert [(m["done"], m["total"]) for m in mirrored] == [(0, 3), (1, 3), (2, 3), (3, 3)]
    assert mirrored[-1]["stage"] == "demos" and mirrored[1]["eta_s"] is not None


def test_rerun_with_other_settings_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "demos"
    generate_episodes(path, synthetic_jobs(3), synthetic_episode, progress=False)
    with pytest.raises(GenerationError, match="'ep_00000' was generated with other settings"):
        generate_episodes(path, synthetic_jobs(3, n_points=64), synthetic_episode, progress=False)
    assert DemoStore(path).n_episodes == 3
    out = generate_episodes(path, synthetic_jobs(3, n_points=64), synthetic_episode, progress=False,
                            overwrite=True)
    assert out["written"] == 3 and DemoStore(path).episode(0)["points"].shape[1] == 64


def test_failures_raise_or_skip(tmp_path: Path, reference_store: Path) -> None:
    bad = synthetic_jobs(N_REF, fail_keys=("ep_00004",))
    with pytest.raises(GenerationError, match="'ep_00004' failed: RuntimeError: synthetic failure"):
        generate_episodes(tmp_path / "a", bad, synthetic_episode, progress=False)
    assert DemoStore(tmp_path / "a").episode_keys == [f"ep_{i:05d}" for i in range(4)]
    out = generate_episodes(tmp_path / "b", bad, synthetic_episode, progress=False, on_error="skip")
    assert out["failed"] == {"ep_00004": "RuntimeError: synthetic failure of ep_00004"}
    assert out["written"] == N_REF - 1 and "ep_00004" not in DemoStore(tmp_path / "b")
    out = generate_episodes(tmp_path / "b", synthetic_jobs(N_REF), synthetic_episode, progress=False)
    assert out["written"] == 1 and DemoStore(tmp_path / "b").episode_keys[-1] == "ep_00004"  # retried


def test_bad_jobs_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="duplicate job key 'a'"):
        generate_episodes(tmp_path / "d", [Job("a"), Job("a")], synthetic_episode, progress=False)
    with pytest.raises(ValueError, match="bad job key"):
        generate_episodes(tmp_path / "d", [Job("a b")], synthetic_episode, progress=False)
    with pytest.raises(DatasetError, match="not a doughlab demo store"):
        (tmp_path / "x").mkdir()
        (tmp_path / "x" / "f").write_text("")
        generate_episodes(tmp_path / "x", synthetic_jobs(1), synthetic_episode, progress=False)
