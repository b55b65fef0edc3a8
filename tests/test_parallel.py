"""doughlab.parallel: inline, local-process and Ray executors give the same results and the same datasets."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import pytest

from doughlab.data import DemoStore, generate_episodes
from doughlab.data.synthetic import synthetic_episode, synthetic_jobs
from doughlab.parallel import InlineExecutor, LocalExecutor, TaskError, make_executor


def _task(x: int) -> dict:
    """Deterministic but not trivial: a seeded random draw, plus the pid that ran it."""
    rng = np.random.default_rng(x)
    return {"x": x, "value": rng.normal(size=4).round(12).tolist(), "pid": os.getpid()}


def _fail_on_three(x: int) -> int:
    if x == 3:
        raise ValueError("three is not allowed")
    return x


def _threads(_: object) -> tuple[str | None, int]:
    import torch  # imported after the worker started, as an expert episode would

    return os.environ.get("OMP_NUM_THREADS"), torch.get_num_threads()


def _thread_env(_: object) -> str | None:
    return os.environ.get("OMP_NUM_THREADS")


EXPECTED = [_task(i)["value"] for i in range(8)]


@pytest.fixture(scope="module")
def ray_instance():
    """One local Ray instance (2 CPUs) for the whole module: Ray takes seconds to start."""
    ray = pytest.importorskip("ray")
    here = str(Path(__file__).parent)  # so that Ray workers can import this module's task functions
    ray.init(num_cpus=2, include_dashboard=False, logging_level="warning",
             runtime_env={"env_vars": {"PYTHONPATH": os.pathsep.join([here, *sys.path])}})
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def local2():
    with make_executor("local", workers=2) as ex:
        yield ex


def _values(ex, fn=_task, n: int = 8) -> tuple[list, set]:
    got = dict(ex.imap_unordered(fn, range(n)))
    assert sorted(got) == list(range(n))
    return [got[i]["value"] for i in range(n)], {got[i]["pid"] for i in range(n)}


def test_make_executor_kinds() -> None:
    assert isinstance(make_executor("local", workers=1), InlineExecutor)
    with make_executor("local", workers=2) as ex:
        assert isinstance(ex, LocalExecutor) and ex.workers == 2
    with pytest.raises(ValueError, match="unknown executor 'dask'"):
        make_executor("dask")
    with pytest.raises(ValueError, match="workers must be ≥ 1"):
        make_executor("local", workers=0)


def test_inline_runs_in_this_process() -> None:
    values, pids = _values(make_executor("local", workers=1))
    assert values == EXPECTED and pids == {os.getpid()}


def test_inline_tasks_use_one_torch_thread_and_restore_the_callers() -> None:
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        got = make_executor("local", workers=1).map(_threads, range(2))
        assert [n for _, n in got] == [1, 1]
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_local_processes(local2) -> None:
    values, pids = _values(local2)
    assert values == EXPECTED
    assert os.getpid() not in pids and 1 <= len(pids) <= 2
    assert local2.map(_task, [5, 1])[0]["value"] == EXPECTED[5]


def test_workers_use_one_thread(local2, ray_instance) -> None:
    assert set(local2.map(_threads, range(2))) == {("1", 1)}
    with make_executor("ray") as ex:  # same worker wrapper; torch is not imported here (seconds per worker)
        assert set(ex.map(_thread_env, range(2))) == {"1"}


@pytest.mark.parametrize("kind", ["inline", "local", "ray"])
def test_task_error_names_the_task(kind: str, local2, request) -> None:
    if kind == "ray":
        request.getfixturevalue("ray_instance")
    ex = {"inline": lambda: make_executor("local", workers=1), "local": lambda: local2,
          "ray": lambda: make_executor("ray")}[kind]()
    with pytest.raises(TaskError, match="task 3 failed: ValueError: three is not allowed") as err:
        list(ex.imap_unordered(_fail_on_three, range(6)))
    assert err.value.index == 3 and "_fail_on_three" in err.value.remote_traceback


def test_ray_executor(ray_instance) -> None:
    with make_executor("ray", workers=2) as ex:
        values, pids = _values(ex)
        assert ex.workers == 2
    assert values == EXPECTED and os.getpid() not in pids
    assert ray_instance.is_initialized()  # an instance the caller started is left running


def test_local_and_ray_generate_identical_datasets(tmp_path: Path, local2, ray_instance) -> None:
    jobs = synthetic_jobs(10, seed=5)
    generate_episodes(tmp_path / "inline", jobs, synthetic_episode, progress=False)
    generate_episodes(tmp_path / "local", jobs, synthetic_episode, local2, progress=False)
    with make_executor("ray") as ex:
        out = generate_episodes(tmp_path / "ray", jobs, synthetic_episode, ex, progress=False)
    assert out["written"] == 10
    stores = [DemoStore(tmp_path / k) for k in ("inline", "local", "ray")]
    ref = stores[0]
    assert ref.episode_keys == [j.key for j in jobs]
    for s in stores[1:]:
        assert s.episode_keys == ref.episode_keys
        assert np.array_equal(s.episode_ends, ref.episode_ends)
        for i in range(ref.n_episodes):
            a, b = ref.episode(i), s.episode(i)
            assert a.meta == b.meta and a.digest == b.digest
            for name in ref.array_names:
                assert np.array_equal(a[name], b[name])
    assert {s.episode(0).provenance["pid"] for s in stores} != {os.getpid()}  # really ran elsewhere


def test_missing_ray_gives_install_hint(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(ImportError, match=r"pip install 'doughlab\[ray\]'"):
        make_executor("ray")


def test_unordered_commit_stores_the_same_episodes(tmp_path: Path, local2) -> None:
    jobs = synthetic_jobs(8, seed=2)
    generate_episodes(tmp_path / "ordered", jobs, synthetic_episode, progress=False)
    out = generate_episodes(tmp_path / "unordered", jobs, synthetic_episode, local2, progress=False,
                            ordered=False)
    assert out["written"] == 8
    a, b = DemoStore(tmp_path / "ordered"), DemoStore(tmp_path / "unordered")
    assert sorted(b.episode_keys) == a.episode_keys
    for key in a.episode_keys:
        assert a.digest(key) == b.digest(key) and a.meta(key) == b.meta(key)
        assert np.array_equal(a.episode(key)["points"], b.episode(key)["points"])


def test_the_doughlab_environment_is_carried_to_executor_workers(monkeypatch) -> None:
    from doughlab.parallel import carried_environment

    monkeypatch.setenv("DOUGHLAB_SEGMENT_MEMORY_MB", "12.0")
    monkeypatch.setenv("NOT_OURS", "x")
    carried = carried_environment()
    assert carried["DOUGHLAB_SEGMENT_MEMORY_MB"] == "12.0" and "NOT_OURS" not in carried
    with LocalExecutor(1) as ex:  # a spawned pool worker inherits it
        assert [out for _, out in ex.imap_unordered(_environment_variable, ["DOUGHLAB_SEGMENT_MEMORY_MB"])] == ["12.0"]


def _environment_variable(name: str) -> str | None:
    return os.environ.get(name)
