"""One executor interface for embarrassingly parallel work (demonstrations, evaluations).

``make_executor("local", workers=K)`` runs tasks in K spawned processes (``workers=1``: inline, in this
process, in order); ``make_executor("ray", workers=K, address=...)`` runs them as Ray tasks on a local
Ray instance with K CPUs, or on the cluster at ``address``. Both expose::

    with make_executor("local", workers=2) as ex:
        for index, result in ex.imap_unordered(fn, items):   # as tasks finish
            ...

``fn`` must be a picklable top-level function and each item picklable. Every worker uses one core
(``OMP_NUM_THREADS=1``, ``torch.set_num_threads(1)``): Warp CPU kernels are single-threaded, so K workers
fill K cores. Inline tasks run with torch's intra-op threads at 1 too (the caller's count is restored
after each task): on two cores shared with other jobs, an inline evaluation at torch's default of one thread
per core ran 30× slower per inference step than pinned. An exception raised by ``fn`` is re-raised in the
caller as :class:`TaskError` (with the item's index and the worker's traceback); tasks not yet started are
cancelled.
"""

from __future__ import annotations

import concurrent.futures as cf
import logging
import multiprocessing as mp
import os
import sys
import traceback
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from typing import Any, Literal

from doughlab.errors import ArgumentRangeError

EXECUTOR_KINDS = ("local", "ray")
_THREAD_ENV = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMEXPR_NUM_THREADS")


class TaskError(RuntimeError):
    """A task raised: ``index`` is the item's position, ``remote_traceback`` the worker's traceback text."""

    def __init__(self, index: int, error: BaseException | str, remote_traceback: str = "") -> None:
        self.index = index
        self.remote_traceback = remote_traceback
        tail = f"\n{remote_traceback}" if remote_traceback else ""
        super().__init__(f"task {index} failed: {error}{tail}")


def default_workers() -> int:
    """Cores available to this process."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def pin_threads() -> None:
    """Make this process use one core: thread-count variables and torch's intra-op threads (if loaded)."""
    for var in _THREAD_ENV:
        os.environ[var] = "1"
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(1)


def _run(fn: Callable[[Any], Any], item: Any) -> tuple[bool, Any]:
    """``(True, fn(item))``, or ``(False, (message, traceback text))`` if it raised (always picklable)."""
    try:
        return True, fn(item)
    except Exception as e:  # noqa: BLE001 - everything a task raises goes back to the caller
        return False, (f"{type(e).__name__}: {e}", traceback.format_exc())


def _call(fn: Callable[[Any], Any], item: Any) -> tuple[bool, Any]:
    """Run ``fn(item)`` in a worker with one thread (:func:`_run`)."""
    pin_threads()
    return _run(fn, item)


@contextmanager
def _single_thread_env() -> Iterator[None]:
    """Set the thread-count variables while worker processes are spawned (they inherit them)."""
    saved = {v: os.environ.get(v) for v in _THREAD_ENV}
    os.environ.update({v: "1" for v in _THREAD_ENV})
    try:
        yield
    finally:
        for v, old in saved.items():
            if old is None:
                os.environ.pop(v, None)
            else:
                os.environ[v] = old


class Executor:
    """Common interface: ``imap_unordered(fn, items)`` yields ``(index, result)``; context manager."""

    kind: str = ""
    workers: int = 1

    def imap_unordered(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> Iterator[tuple[int, Any]]:
        raise NotImplementedError

    def map(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> list[Any]:
        """Results in item order (convenience over ``imap_unordered``)."""
        items = list(items)
        out: list[Any] = [None] * len(items)
        for i, r in self.imap_unordered(fn, items):
            out[i] = r
        return out

    def close(self) -> None:
        pass

    def __enter__(self) -> Executor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"{type(self).__name__}(workers={self.workers})"


class InlineExecutor(Executor):
    """Runs each task in this process, in order (``make_executor("local", workers=1)``)."""

    kind = "local"
    workers = 1

    def imap_unordered(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> Iterator[tuple[int, Any]]:
        for i, item in enumerate(items):
            ok, out = _call_inline(fn, item)
            if not ok:
                raise TaskError(i, out[0], out[1])
            yield i, out


def _call_inline(fn: Callable[[Any], Any], item: Any) -> tuple[bool, Any]:
    """Run ``fn(item)`` in this process with one torch thread, as a worker would (:func:`_run`); the caller's
    count is restored afterwards (the environment variables are left alone: this process's libraries have read
    them)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _run(fn, item)
    finally:
        torch.set_num_threads(threads)


class LocalExecutor(Executor):
    """A pool of ``workers`` processes started with the ``spawn`` method (safe with threads, Warp, torch)."""

    kind = "local"

    def __init__(self, workers: int) -> None:
        self.workers = int(workers)
        self._pool = cf.ProcessPoolExecutor(max_workers=self.workers, mp_context=mp.get_context("spawn"),
                                            initializer=pin_threads)

    def imap_unordered(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> Iterator[tuple[int, Any]]:
        with _single_thread_env():  # workers are spawned during submit and inherit this environment
            futures = {self._pool.submit(_call, fn, item): i for i, item in enumerate(items)}
        try:
            for fut in cf.as_completed(futures):
                ok, out = fut.result()
                if not ok:
                    raise TaskError(futures[fut], out[0], out[1])
                yield futures[fut], out
        finally:
            for fut in futures:
                fut.cancel()

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)

    def __exit__(self, exc_type: Any, *exc: object) -> None:
        if exc_type is None:
            self.close()
            return
        # interrupted (Ctrl-C, an error): do not wait for long-running tasks
        self._pool.shutdown(wait=False, cancel_futures=True)
        for proc in list((getattr(self._pool, "_processes", None) or {}).values()):
            proc.terminate()


def carried_environment() -> dict[str, str]:
    """The ``DOUGHLAB_*`` environment variables (``DOUGHLAB_SEGMENT_MEMORY_MB``, which ``doughlab --segment-memory``
    sets; ``DOUGHLAB_DEBUG``), which an executor's workers must see as the caller does."""
    return {k: v for k, v in os.environ.items() if k.startswith("DOUGHLAB_")}


class RayExecutor(Executor):
    """Ray tasks (one CPU each) on a local instance with ``workers`` CPUs, or on the cluster at ``address``.

    If Ray is already initialised in this process it is reused and left running on ``close``.
    """

    kind = "ray"

    def __init__(self, workers: int | None = None, address: str | None = None) -> None:
        try:
            import ray
        except ImportError as e:
            raise ImportError("the Ray executor needs Ray: pip install 'doughlab[ray]'") from e
        self._ray = ray
        self._owns = not ray.is_initialized()
        if self._owns:
            kw: dict[str, Any] = {"include_dashboard": False, "log_to_driver": True,
                                  "configure_logging": True, "logging_level": logging.WARNING}
            if address is None:
                kw["num_cpus"] = int(workers or default_workers())
            carried = carried_environment()
            if carried:  # pool workers inherit the environment; Ray's workers are given it
                kw["runtime_env"] = {"env_vars": carried}
            ray.init(address=address, **kw)
        self.workers = int(ray.cluster_resources().get("CPU", workers or 1))
        self._remote = ray.remote(num_cpus=1, max_retries=0)(_call)

    def imap_unordered(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> Iterator[tuple[int, Any]]:
        ray = self._ray
        fn_ref = ray.put(fn)
        refs = {self._remote.remote(fn_ref, item): i for i, item in enumerate(items)}
        pending = list(refs)
        try:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                for ref in done:
                    ok, out = ray.get(ref)
                    if not ok:
                        raise TaskError(refs[ref], out[0], out[1])
                    yield refs[ref], out
        finally:
            for ref in pending:
                ray.cancel(ref, force=True)

    def close(self) -> None:
        if self._owns and self._ray.is_initialized():
            self._ray.shutdown()
        self._owns = False


def make_executor(kind: Literal["local", "ray"] = "local", workers: int | None = None,
                  address: str | None = None) -> Executor:
    """An executor of ``kind`` with ``workers`` parallel tasks (default: the cores available).

    ``local``: spawned processes (``workers=1`` runs inline); ``ray``: Ray tasks, on a new local instance
    when ``address`` is None, else on the cluster at ``address`` (e.g. ``"auto"`` or ``"ray://host:10001"``).
    """
    if workers is not None and int(workers) < 1:
        raise ArgumentRangeError(f"workers must be ≥ 1, got {workers}")
    if kind == "local":
        if address is not None:
            raise ValueError("address is only used by the ray executor")
        n = int(workers or default_workers())
        return InlineExecutor() if n == 1 else LocalExecutor(n)
    if kind == "ray":
        return RayExecutor(workers=workers, address=address)
    raise ValueError(f"unknown executor {kind!r}; choose one of {EXECUTOR_KINDS}")
