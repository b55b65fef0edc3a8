"""Episode store: a zarr v3 directory in the diffusion_policy layout, one atomic episode at a time. It knows no
task: the per-step arrays are whatever the writer hands over, checked by an optional schema (the rolling
task's is :data:`doughlab.data.schema.DEMO_SCHEMA`, used by :class:`~doughlab.data.schema.DemoStore`).

Layout (time first; S = steps of all committed episodes, E = committed episodes)::

    DIR/zarr.json                   root group; attributes["doughlab"] = {"kind": KIND,
                                    "format_version": 1, "attrs": {...store-level user attributes...}}
    DIR/data/<name>    (S, ...)            one array per per-step key given to ``append_episode``
    DIR/meta/episode_ends  (E,) int64      episode i is rows [ends[i-1], ends[i]) (ends[-1] = S)
    DIR/meta/episodes/<i:06d>/zarr.json    zarr group per episode; attributes = {"key", "n_steps",
                                    "digest", "fingerprint", "meta": {...}, "provenance": {...}}

``meta``: what the caller hands over (JSON); ``provenance``: run-dependent facts (wall time, host), kept apart.

Commit protocol of :meth:`EpisodeStore.append_episode` (one writer, guarded by an flock on DIR; every file is
written to a temporary name and moved into place with ``os.replace``, :mod:`doughlab.io`, so no file is ever
half-written):

1. resize each ``data/*`` array to S+T rows and write the episode's rows; rows past ``ends[-1]`` are
   invisible to readers;
2. write the episode's group ``meta/episodes/<E>`` (invisible while entry E is not committed);
3. write the chunk of ``meta/episode_ends`` that holds entry E while its ``zarr.json`` still says (E,);
4. commit: replace ``meta/episode_ends/zarr.json`` with shape (E+1,) — a single atomic rename.

A kill at any point leaves every committed episode intact plus, at most, trailing rows and one orphan
episode group; the next writer removes them (:func:`doughlab.data.format.repair`). Readers that open the store
while it is being written see a consistent prefix of episodes. Format checks live in :mod:`doughlab.data.format`.
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import uuid
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np
import zarr

from doughlab.data import format as fmt
from doughlab.data.episode import KEY_RE as _KEY_RE
from doughlab.data.episode import Episode, Schema, episode_digest, prepare_any
from doughlab.data.episode import to_json as _jsonable
from doughlab.data.errors import DatasetError
from doughlab.data.format import ENDS_CHUNK, ENDS_FILL, FORMAT_VERSION
from doughlab.io import write_bytes

_CHUNK_BYTES = 1 << 20  # target size of one time chunk of a data array


def _after_phase(phase: str, index: int) -> None:
    """Called after each step of the commit protocol; a no-op (tests replace it to inject crashes).

    Phases, in order: ``"data:<name>"`` (after each array), ``"data_written"``, ``"meta_written"``,
    ``"ends_chunk_written"``, ``"committed"``.
    """


def _time_chunk(step_shape: tuple[int, ...], dtype: np.dtype) -> int:
    """Rows per chunk of a data array: about 1 MiB per chunk."""
    per_step = int(np.prod(step_shape, dtype=np.int64)) * np.dtype(dtype).itemsize
    return int(min(65536, max(1, _CHUNK_BYTES // max(1, per_step))))


class EpisodeStore:
    """An episode store at a directory (see the module docstring for layout and commit protocol).

    ``mode``: ``"r"`` read an existing store; ``"a"`` create it if missing or empty, else open it for
    appending (and clean up what an interrupted writer left); ``"w"`` start a fresh store (an existing
    store of this kind there is deleted; any other non-empty directory is refused). Writers hold an exclusive
    lock on the directory: a second writer gets :class:`DatasetError`. Use as a context manager.
    ``schema``: checks and converts appended episodes (default: the class's ``SCHEMA``; None: any arrays).
    Subclasses set ``KIND`` (the header's store kind) and ``NOUN`` (the store's name in errors).

    The view is a snapshot at open time plus this object's own appends.
    """

    FORMAT_VERSION = FORMAT_VERSION
    KIND: ClassVar[str] = "episodes"
    NOUN: ClassVar[str] = "episode store"
    SCHEMA: ClassVar[Schema | None] = None

    def __init__(self, path: str | os.PathLike, mode: Literal["r", "a", "w"] = "r", schema: Schema | None = None
                 ) -> None:
        if mode not in ("r", "a", "w"):
            raise ValueError(f"{type(self).__name__} mode must be 'r', 'a' or 'w', got {mode!r}")
        self.path = Path(path)
        self.mode = mode
        self.schema = schema if schema is not None else self.SCHEMA
        self._lock_fd: int | None = None
        try:
            if mode == "w":
                self._wipe()
            if mode in ("a", "w") and (not self.path.exists() or self._is_empty_dir()):
                fmt.create(self.path, self.KIND, self.NOUN)
            fmt.read_header(self.path, self.KIND, self.NOUN)
            if mode != "r":
                self._lock()
            self._load()
            if mode != "r":
                fmt.check_ends_encoding(self.path, self._ends_arr)
                self._data = fmt.repair(self.path, self.n_episodes, self.n_steps, self._data)
        except BaseException:
            self.close()
            raise

    # ---------------------------------------------------------------- opening, creating, locking

    def _is_empty_dir(self) -> bool:
        return self.path.is_dir() and not any(self.path.iterdir())

    def _lock(self) -> None:
        fd = os.open(self.path, os.O_RDONLY)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise DatasetError(f"{self.path}: another process is writing this {self.NOUN} (its lock is held)"
                               ) from None
        self._lock_fd = fd

    def _wipe(self) -> None:
        if not self.path.exists() or self._is_empty_dir():
            return
        try:
            fmt.read_head(self.path, self.KIND, self.NOUN)  # a store of any format version may be replaced
        except DatasetError as e:
            raise DatasetError(f"{e}; refusing to overwrite it (mode='w')") from e
        self._lock()  # never delete a store another process is writing
        trash = self.path.with_name(f".{self.path.name}.deleting-{uuid.uuid4().hex}")
        os.rename(self.path, trash)  # atomic: the old store disappears at once
        os.close(self._lock_fd)
        self._lock_fd = None
        shutil.rmtree(trash, ignore_errors=True)

    def _load(self) -> None:
        self._zstore = fmt.AtomicLocalStore(self.path, read_only=self.mode == "r")
        self._root, self._ends_arr, self._ends, self._data = fmt.open_hierarchy(
            self._zstore, self.path, self.mode != "r", self.NOUN, self.schema.required if self.schema else ())
        self._attrs, self._index = fmt.load_episode_attrs(self.path, self._ends)

    def close(self) -> None:
        """Release the writer lock (idempotent)."""
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None

    def __enter__(self) -> EpisodeStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return (f"{type(self).__name__}({str(self.path)!r}, mode={self.mode!r}, episodes={self.n_episodes}, "
                f"steps={self.n_steps})")

    # ---------------------------------------------------------------- reading

    @property
    def n_episodes(self) -> int:
        """Committed episodes E."""
        return int(len(self._ends))

    @property
    def n_steps(self) -> int:
        """Committed steps S (rows of every data array that belong to episodes)."""
        return int(self._ends[-1]) if len(self._ends) else 0

    @property
    def episode_ends(self) -> np.ndarray:
        """(E,) int64 cumulative step counts (a copy)."""
        return self._ends.copy()

    @property
    def episode_keys(self) -> list[str]:
        """Keys of the committed episodes, in store order."""
        return [a["key"] for a in self._attrs]

    @property
    def array_names(self) -> list[str]:
        """Names of the per-step arrays (``data/*``)."""
        return sorted(self._data)

    @property
    def attrs(self) -> dict[str, Any]:
        """Store-level user attributes (e.g. the generation preset)."""
        return dict(self._root.attrs["doughlab"].get("attrs", {}))

    def update_attrs(self, **attrs: Any) -> None:
        """Merge JSON-serialisable ``attrs`` into the store-level attributes (one atomic write)."""
        self._check_writable()
        head = dict(self._root.attrs["doughlab"])
        head["attrs"] = {**head.get("attrs", {}), **_jsonable(attrs, "attrs")}
        self._root.attrs["doughlab"] = head

    def __len__(self) -> int:
        return self.n_episodes


    def __iter__(self) -> Iterator[Episode]:
        for i in range(self.n_episodes):
            yield self.episode(i)

    def has_episode(self, key: str) -> bool:
        """Whether an episode with this key is committed (also ``key in store``)."""
        return key in self._index

    __contains__ = has_episode

    def index_of(self, key: str) -> int:
        """Store index of the episode with this key."""
        try:
            return self._index[key]
        except KeyError:
            raise DatasetError(f"{self.path}: no episode with key {key!r}") from None

    def resolve(self, episode: int | str) -> int:
        """Store index of an episode given by index (negative counts from the end) or key."""
        if isinstance(episode, str):
            return self.index_of(episode)
        i = int(episode)
        if not -self.n_episodes <= i < self.n_episodes:
            raise DatasetError(f"{self.path}: episode index {i} out of range (store has {self.n_episodes})")
        return i % self.n_episodes

    def episode_range(self, episode: int | str) -> tuple[int, int]:
        """Rows [start, stop) of an episode in the ``data/*`` arrays."""
        i = self.resolve(episode)
        return (int(self._ends[i - 1]) if i else 0), int(self._ends[i])

    def meta(self, episode: int | str) -> dict[str, Any]:
        """The JSON meta of one episode (cheap: held in memory)."""
        return self._attrs[self.resolve(episode)]["meta"]

    def digest(self, episode: int | str) -> str:
        """The content digest recorded with an episode (see :func:`episode_digest`)."""
        return self._attrs[self.resolve(episode)]["digest"]

    def fingerprint(self, episode: int | str) -> str | None:
        """The job fingerprint recorded with an episode (``None`` if none was given)."""
        return self._attrs[self.resolve(episode)].get("fingerprint")

    def read_steps(self, name: str, start: int = 0, stop: int | None = None) -> np.ndarray:
        """Rows [start, stop) of ``data/<name>`` (stop defaults to the committed step count)."""
        if name not in self._data:
            raise DatasetError(f"{self.path}: no array data/{name} (have {self.array_names})")
        stop = self.n_steps if stop is None else min(int(stop), self.n_steps)
        try:
            return np.asarray(self._data[name][int(start):stop])
        except Exception as e:  # noqa: BLE001
            raise DatasetError(f"{self.path}: corrupt {self.NOUN}: cannot read data/{name} rows "
                               f"{start}:{stop} ({type(e).__name__}: {e})") from e

    def episode(self, episode: int | str) -> Episode:
        """One episode's arrays (T rows each) and meta, by index or key."""
        i = self.resolve(episode)
        start, stop = self.episode_range(i)
        a = self._attrs[i]
        arrays = {name: self.read_steps(name, start, stop) for name in self.array_names}
        return Episode(index=i, key=a["key"], arrays=arrays, meta=a["meta"], digest=a.get("digest", ""),
                       fingerprint=a.get("fingerprint"), provenance=a.get("provenance", {}))

    def verify(self, episodes: Sequence[int | str] | None = None) -> int:
        """Recompute every (or the given) episode's digest; raise :class:`DatasetError` on a mismatch.

        Returns the number of episodes checked.
        """
        idx = range(self.n_episodes) if episodes is None else [self.resolve(e) for e in episodes]
        for i in idx:
            ep = self.episode(i)
            if episode_digest(ep.arrays) != ep.digest:
                raise DatasetError(f"{self.path}: corrupt {self.NOUN}: the data of episode {i} ({ep.key}) "
                                   "does not match its recorded digest")
        return len(idx)

    def summary(self) -> dict[str, Any]:
        """Counts, episode lengths, arrays and size (plain JSON)."""
        lengths = np.diff(np.concatenate([[0], self._ends])) if self.n_episodes else np.zeros(0)
        return {
            "path": str(self.path),
            "format_version": FORMAT_VERSION,
            "episodes": self.n_episodes,
            "steps": self.n_steps,
            "steps_per_episode": {
                "min": int(lengths.min()) if len(lengths) else None,
                "mean": float(lengths.mean()) if len(lengths) else None,
                "max": int(lengths.max()) if len(lengths) else None,
            },
            "arrays": {name: {"step_shape": list(arr.shape[1:]), "dtype": str(arr.dtype)}
                       for name, arr in sorted(self._data.items())},
            "bytes": fmt.dir_size(self.path),
            "attrs": self.attrs,
        }

    # ---------------------------------------------------------------- writing

    def _check_writable(self) -> None:
        if self.mode == "r" or self._lock_fd is None:
            raise DatasetError(f"{self.path}: store is open read-only (or closed); open it with mode='a'")

    def _prepare_arrays(self, key: str, arrays: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        p = self.path
        where = f"{p}: episode {key!r}"
        if not isinstance(arrays, Mapping) or not arrays:
            raise DatasetError(f"{where}: arrays must be a non-empty dict of name -> array")
        out = self.schema.prepare(where, arrays) if self.schema else prepare_any(where, arrays)
        if self._data:
            if set(out) != set(self._data):
                raise DatasetError(f"{where}: arrays {sorted(out)} differ from the store's {self.array_names}")
            for name, a in out.items():
                have = self._data[name]
                if a.shape[1:] != have.shape[1:] or a.dtype != have.dtype:
                    raise DatasetError(f"{where}: {name} has per-step shape {a.shape[1:]} {a.dtype}, the store "
                                       f"holds {have.shape[1:]} {have.dtype}")
        return out

    def append_episode(self, key: str, arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any], *,
                       fingerprint: str | None = None, provenance: Mapping[str, Any] | None = None) -> int:
        """Append one episode atomically and return its index.

        ``key``: stable identifier (e.g. ``"ep_00042"``; letters, digits, ``_.-``); a key already in the
        store is refused. ``arrays``: name -> (T, ...) array, checked by the store's schema.
        ``meta``: JSON-serialisable dict. ``fingerprint``: optional hash of the job's inputs, to detect a
        rerun with other settings. ``provenance``: run-dependent facts (wall time, host), excluded from
        content comparisons.
        """
        self._check_writable()
        p = self.path
        if not isinstance(key, str) or not _KEY_RE.match(key):
            raise DatasetError(f"{p}: bad episode key {key!r} (letters, digits, '_', '.', '-')")
        if key in self._index:
            raise DatasetError(f"{p}: episode {key!r} is already in the store (index {self._index[key]})")
        if not isinstance(meta, Mapping):
            raise DatasetError(f"{p}: episode {key!r}: meta must be a dict, got {type(meta).__name__}")
        data = self._prepare_arrays(key, arrays)
        attrs = {
            "key": key,
            "n_steps": int(len(next(iter(data.values())))),
            "digest": episode_digest(data),
            "fingerprint": fingerprint,
            "meta": _jsonable(dict(meta), f"episode {key!r} meta"),
            "provenance": _jsonable(dict(provenance or {}), f"episode {key!r} provenance"),
        }
        e, s, t = self.n_episodes, self.n_steps, attrs["n_steps"]

        # 1. data rows (beyond the committed end: invisible until step 4)
        if not self._data:
            group = zarr.open_group(store=self._zstore, path="data", mode="r+")
            for name, a in data.items():
                self._data[name] = group.create_array(
                    name, shape=(0, *a.shape[1:]), chunks=(_time_chunk(a.shape[1:], a.dtype), *a.shape[1:]),
                    dtype=a.dtype, fill_value=fmt.fill_value(a.dtype))
        for name, a in data.items():
            arr = self._data[name]
            arr.resize((s + t, *arr.shape[1:]))
            arr[s:s + t] = a
            _after_phase(f"data:{name}", e)
        _after_phase("data_written", e)

        # 2. the episode's meta group (orphaned, hence ignored, if we die before step 4)
        gdir = p / "meta" / "episodes" / f"{e:06d}"
        if gdir.exists():
            shutil.rmtree(gdir)
        doc = {"attributes": attrs, "zarr_format": 3, "node_type": "group"}
        write_bytes(gdir / "zarr.json", json.dumps(doc, indent=1).encode())
        _after_phase("meta_written", e)

        # 3. the chunk of episode_ends holding entry e, written while the array's shape still says (e,)
        ends = np.concatenate([self._ends, [s + t]]).astype("<i8")
        j = e // ENDS_CHUNK
        block = np.full(ENDS_CHUNK, ENDS_FILL, dtype="<i8")
        part = ends[j * ENDS_CHUNK:(j + 1) * ENDS_CHUNK]
        block[:len(part)] = part
        write_bytes(p / "meta" / "episode_ends" / "c" / str(j), block.tobytes())
        _after_phase("ends_chunk_written", e)

        # 4. commit: one atomic replace of meta/episode_ends/zarr.json
        self._ends_arr.resize((e + 1,))
        self._ends = ends.astype(np.int64)
        self._attrs.append(attrs)
        self._index[key] = e
        _after_phase("committed", e)
        return e
