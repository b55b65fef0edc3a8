"""Demonstration store: a zarr v3 directory in the diffusion_policy layout, one atomic episode at a time.

Layout (time first; S = steps of all committed episodes, E = committed episodes)::

    DIR/zarr.json                   root group; attributes["doughlab"] = {"kind": "demos",
                                    "format_version": 1, "attrs": {...store-level user attributes...}}
    DIR/data/points    (S, N, 3) float32   observed partial point cloud
    DIR/data/goal      (S, M, 3) float32   target disc points
    DIR/data/tool      (S, 7)    float32   roller position (3) + quaternion xyzw (4)
    DIR/data/action    (S, A)    float32   action taken at that step (A = 3 for the rolling task)
    DIR/data/<extra>   (S, ...)            any further per-step array given to ``append_episode``
    DIR/meta/episode_ends  (E,) int64      episode i is rows [ends[i-1], ends[i]) (ends[-1] = S)
    DIR/meta/episodes/<i:06d>/zarr.json    zarr group per episode; attributes = {"key", "n_steps",
                                    "digest", "fingerprint", "meta": {...}, "provenance": {...}}

``meta`` holds what the caller hands over (configuration JSON, ``expert_score``, ``loss_curve``, ``seed``,
...); ``provenance`` holds run-dependent facts (wall time, host) kept apart so that ``meta`` and the arrays
are identical between runs of the same job.

Commit protocol of :meth:`DemoStore.append_episode` (one writer, guarded by an flock on DIR; every file is
written to a temporary name and moved into place with ``os.replace``, so no file is ever half-written):

1. resize each ``data/*`` array to S+T rows and write the episode's rows; rows past ``ends[-1]`` are
   invisible to readers;
2. write the episode's group ``meta/episodes/<E>`` (invisible while entry E is not committed);
3. write the chunk of ``meta/episode_ends`` that holds entry E while its ``zarr.json`` still says (E,);
4. commit: replace ``meta/episode_ends/zarr.json`` with shape (E+1,) — a single atomic rename.

A kill at any point leaves every committed episode intact plus, at most, trailing rows and one orphan
episode group; the next writer removes them (:meth:`DemoStore._repair`). Readers that open the store while
it is being written see a consistent prefix of episodes.
"""

from __future__ import annotations

import asyncio
import dataclasses
import fcntl
import hashlib
import json
import math
import os
import re
import shutil
import uuid
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import zarr
from zarr.codecs import BytesCodec
from zarr.storage import LocalStore

from doughlab.data.errors import DatasetError

FORMAT_VERSION = 1
"""Version of the on-disk layout; a store with another version is refused with a clear message."""

STORE_KIND = "demos"
REQUIRED_ARRAYS = ("points", "goal", "tool", "action")
"""Per-step arrays every episode must have (extra arrays are stored as given)."""

_ENDS_CHUNK = 1024
_ENDS_FILL = -1
_KEY_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")
_TMP_MARK = ".doughlab-tmp-"
_CHUNK_BYTES = 1 << 20  # target size of one time chunk of a data array


def _after_phase(phase: str, index: int) -> None:
    """Called after each step of the commit protocol; a no-op (tests replace it to inject crashes).

    Phases, in order: ``"data:<name>"`` (after each array), ``"data_written"``, ``"meta_written"``,
    ``"ends_chunk_written"``, ``"committed"``.
    """


# --------------------------------------------------------------------------------------------------------
# atomic file writes


def _atomic_write_bytes(path: Path, data: bytes | memoryview) -> None:
    """Write ``data`` to ``path`` through a temporary sibling and ``os.replace`` (atomic on POSIX)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}{_TMP_MARK}{uuid.uuid4().hex}")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


class _AtomicLocalStore(LocalStore):
    """zarr ``LocalStore`` whose every write is temp file + ``os.replace`` (whatever the zarr version)."""

    async def set(self, key: str, value: Any) -> None:  # noqa: D102
        if not self._is_open:
            await self._open()
        self._check_writable()
        await asyncio.to_thread(_atomic_write_bytes, self.root / key, value.to_bytes())

    def set_sync(self, key: str, value: Any) -> None:  # noqa: D102
        self._ensure_open_sync()
        self._check_writable()
        _atomic_write_bytes(self.root / key, value.to_bytes())


# --------------------------------------------------------------------------------------------------------
# helpers


def _jsonable(obj: Any, where: str = "meta") -> Any:
    """Convert ``obj`` to plain JSON types (numpy scalars/arrays, tuples, dataclasses, paths included)."""
    if obj is None or isinstance(obj, bool | int | str):
        return obj
    if isinstance(obj, float):
        return obj
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return _jsonable(dataclasses.asdict(obj), where)
    if isinstance(obj, Mapping):
        out = {}
        for k, v in obj.items():
            if not isinstance(k, str):
                raise DatasetError(f"{where}: key {k!r} is not a string (episode meta must be JSON)")
            out[k] = _jsonable(v, f"{where}[{k!r}]")
        return out
    if isinstance(obj, list | tuple):
        return [_jsonable(v, f"{where}[{i}]") for i, v in enumerate(obj)]
    raise DatasetError(f"{where}: value of type {type(obj).__name__} is not JSON-serialisable")


def episode_digest(arrays: Mapping[str, np.ndarray]) -> str:
    """SHA-256 over the arrays' names, dtypes, shapes and bytes, by name: same content ⇔ same digest."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _time_chunk(step_shape: tuple[int, ...], dtype: np.dtype) -> int:
    per_step = int(np.prod(step_shape, dtype=np.int64)) * np.dtype(dtype).itemsize
    return int(min(65536, max(1, _CHUNK_BYTES // max(1, per_step))))


def _fill_value(dtype: np.dtype) -> Any:
    dtype = np.dtype(dtype)
    if dtype.kind == "f":
        return float("nan")
    if dtype.kind == "b":
        return False
    return 0


def _read_json(path: Path, store: Path, what: str) -> dict:
    try:
        text = path.read_text()
    except FileNotFoundError as e:
        raise DatasetError(f"{store}: {what} is missing ({path.relative_to(store)} not found)") from e
    except OSError as e:
        raise DatasetError(f"{store}: cannot read {what} ({e})") from e
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as e:
        raise DatasetError(f"{store}: {what} is unreadable: {path.relative_to(store)} is not valid JSON "
                           f"({e})") from e
    if not isinstance(doc, dict):
        raise DatasetError(f"{store}: {what} is unreadable: {path.relative_to(store)} is not a JSON object")
    return doc


def _read_head(p: Path) -> dict:
    """The ``doughlab`` attributes of a demo store at ``p`` (any format version)."""
    if not p.exists():
        raise DatasetError(f"{p}: no demo store here (the directory does not exist)")
    if not p.is_dir():
        raise DatasetError(f"{p}: is a file, not a demo store directory")
    if not (p / "zarr.json").exists():
        if (p / ".zgroup").exists() or (p / ".zarray").exists():
            raise DatasetError(f"{p}: is a zarr v2 store; doughlab demo stores are zarr v3")
        raise DatasetError(f"{p}: not a doughlab demo store (no zarr.json; an empty or foreign directory)")
    doc = _read_json(p / "zarr.json", p, "the root metadata")
    if doc.get("zarr_format") != 3 or doc.get("node_type") != "group":
        raise DatasetError(f"{p}: not a doughlab demo store (root zarr.json is not a zarr v3 group)")
    head = (doc.get("attributes") or {}).get("doughlab")
    if not isinstance(head, dict):
        raise DatasetError(f"{p}: a zarr group but not a doughlab demo store (no 'doughlab' attribute)")
    if head.get("kind") != STORE_KIND:
        raise DatasetError(f"{p}: a doughlab store of kind {head.get('kind')!r}, not a demo store")
    return head


def read_header(path: str | os.PathLike) -> dict:
    """Check that ``path`` is a doughlab demo store of this format version; return its ``doughlab`` attrs.

    Raises :class:`DatasetError` naming the path and the problem otherwise.
    """
    p = Path(path)
    head = _read_head(p)
    version = head.get("format_version")
    if version != FORMAT_VERSION:
        raise DatasetError(
            f"{p}: demo store format version {version!r}; this doughlab reads version {FORMAT_VERSION} "
            "(regenerate the demonstrations, or use the doughlab version that wrote them)")
    return head


def _dir_size(path: Path) -> int:
    total = 0
    for root, _dirs, files in os.walk(path):
        for f in files:
            try:
                total += os.stat(os.path.join(root, f)).st_size
            except OSError:
                pass
    return total


# --------------------------------------------------------------------------------------------------------
# the store


@dataclass
class Episode:
    """One stored demonstration: per-step ``arrays`` (time first, T rows each) and its JSON ``meta``."""

    index: int
    key: str
    arrays: dict[str, np.ndarray]
    meta: dict[str, Any]
    digest: str = ""
    fingerprint: str | None = None
    provenance: dict[str, Any] = field(default_factory=dict)

    @property
    def n_steps(self) -> int:
        return int(len(self.arrays["action"])) if "action" in self.arrays else int(
            len(next(iter(self.arrays.values()))))

    def __getitem__(self, name: str) -> np.ndarray:
        return self.arrays[name]


class DemoStore:
    """A demonstration store at a directory (see the module docstring for layout and commit protocol).

    ``mode``: ``"r"`` read an existing store; ``"a"`` create it if missing or empty, else open it for
    appending (and clean up what an interrupted writer left); ``"w"`` start a fresh store (an existing
    *demo store* there is deleted; any other non-empty directory is refused). Writers hold an exclusive
    lock on the directory: a second writer gets :class:`DatasetError`. Use as a context manager.

    The view is a snapshot at open time plus this object's own appends.
    """

    FORMAT_VERSION = FORMAT_VERSION

    def __init__(self, path: str | os.PathLike, mode: Literal["r", "a", "w"] = "r") -> None:
        if mode not in ("r", "a", "w"):
            raise ValueError(f"DemoStore mode must be 'r', 'a' or 'w', got {mode!r}")
        self.path = Path(path)
        self.mode = mode
        self._lock_fd: int | None = None
        try:
            if mode == "w":
                self._wipe()
            if mode in ("a", "w") and (not self.path.exists() or self._is_empty_dir()):
                self._create()
            read_header(self.path)
            if mode != "r":
                self._lock()
            self._load()
            if mode != "r":
                self._repair()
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
            raise DatasetError(f"{self.path}: another process is writing this demo store (its lock is held)"
                               ) from None
        self._lock_fd = fd

    def _wipe(self) -> None:
        if not self.path.exists() or self._is_empty_dir():
            return
        try:
            _read_head(self.path)  # a demo store of any format version may be replaced
        except DatasetError as e:
            raise DatasetError(f"{e}; refusing to overwrite it (mode='w')") from e
        self._lock()  # never delete a store another process is writing
        trash = self.path.with_name(f".{self.path.name}.deleting-{uuid.uuid4().hex}")
        os.rename(self.path, trash)  # atomic: the old store disappears at once
        os.close(self._lock_fd)
        self._lock_fd = None
        shutil.rmtree(trash, ignore_errors=True)

    def _create(self) -> None:
        """Build an empty store in a temporary sibling directory and rename it into place (atomic)."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        for what in ("creating", "deleting"):  # temporary directories of a killed run
            for stale in self.path.parent.glob(f".{self.path.name}.{what}-*"):
                shutil.rmtree(stale, ignore_errors=True)
        tmp = self.path.with_name(f".{self.path.name}.creating-{uuid.uuid4().hex}")
        try:
            store = _AtomicLocalStore(tmp)
            head = {"kind": STORE_KIND, "format_version": FORMAT_VERSION, "attrs": {}}
            root = zarr.open_group(store=store, mode="w", zarr_format=3, attributes={"doughlab": head})
            root.create_group("data")
            meta = root.create_group("meta")
            meta.create_group("episodes")
            meta.create_array("episode_ends", shape=(0,), chunks=(_ENDS_CHUNK,), dtype="int64",
                              fill_value=_ENDS_FILL, compressors=None,
                              serializer=BytesCodec(endian="little"))
            os.rename(tmp, self.path)  # replaces an empty directory; fails on a non-empty one
        except OSError as e:
            raise DatasetError(f"{self.path}: cannot create a demo store here ({e})") from e
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)

    def _load(self) -> None:
        p = self.path
        writable = self.mode != "r"
        self._zstore = _AtomicLocalStore(p, read_only=not writable)
        try:
            self._root = zarr.open_group(store=self._zstore, mode="r+" if writable else "r", zarr_format=3)
        except Exception as e:  # noqa: BLE001 - zarr raises many kinds
            raise DatasetError(f"{p}: cannot open the zarr hierarchy ({type(e).__name__}: {e})") from e
        for node in ("data", "meta", "meta/episodes", "meta/episode_ends"):
            if not (p / node / "zarr.json").exists():
                raise DatasetError(f"{p}: corrupt demo store: {node} is missing")
        try:
            self._ends_arr = zarr.open_array(store=self._zstore, path="meta/episode_ends",
                                             mode="r+" if writable else "r", zarr_format=3)
            ends = np.asarray(self._ends_arr[:], dtype=np.int64)
        except Exception as e:  # noqa: BLE001
            raise DatasetError(f"{p}: corrupt demo store: cannot read meta/episode_ends "
                               f"({type(e).__name__}: {e})") from e
        if ends.ndim != 1:
            raise DatasetError(f"{p}: corrupt demo store: meta/episode_ends has shape {ends.shape}, not (E,)")
        if len(ends) and (ends[0] <= 0 or np.any(np.diff(ends) <= 0)):
            raise DatasetError(f"{p}: corrupt demo store: meta/episode_ends is not strictly increasing "
                               f"from a positive value ({ends[:8].tolist()}...)")
        self._ends = ends
        try:
            data_group = zarr.open_group(store=self._zstore, path="data", mode="r+" if writable else "r")
            self._data = {name: arr for name, arr in data_group.arrays()}
        except Exception as e:  # noqa: BLE001
            raise DatasetError(f"{p}: corrupt demo store: cannot read data/ ({type(e).__name__}: {e})") from e
        n_steps = int(ends[-1]) if len(ends) else 0
        if len(ends):
            for name in REQUIRED_ARRAYS:
                if name not in self._data:
                    raise DatasetError(f"{p}: corrupt demo store: array data/{name} is missing")
            for name, arr in self._data.items():
                if arr.shape[0] < n_steps:
                    raise DatasetError(
                        f"{p}: corrupt demo store: inconsistent meta/episode_ends: it ends at step {n_steps} "
                        f"but data/{name} has only {arr.shape[0]} rows")
        self._attrs: list[dict] = []
        self._index: dict[str, int] = {}
        for i in range(len(ends)):
            doc = _read_json(p / "meta" / "episodes" / f"{i:06d}" / "zarr.json", p,
                             f"the metadata of episode {i} (meta/episodes/{i:06d})")
            a = doc.get("attributes")
            if not isinstance(a, dict) or not isinstance(a.get("key"), str) or "meta" not in a:
                raise DatasetError(f"{p}: corrupt demo store: meta/episodes/{i:06d} lacks key/meta attrs")
            t = int(ends[i] - (ends[i - 1] if i else 0))
            if a.get("n_steps") != t:
                raise DatasetError(f"{p}: corrupt demo store: inconsistent meta/episode_ends: episode {i} "
                                   f"({a['key']}) has {a.get('n_steps')} steps but episode_ends gives {t}")
            if a["key"] in self._index:
                raise DatasetError(f"{p}: corrupt demo store: episode key {a['key']!r} appears twice "
                                   f"(episodes {self._index[a['key']]} and {i})")
            self._index[a["key"]] = i
            self._attrs.append(a)

    def _repair(self) -> None:
        """Writer only: remove what an interrupted append left (temp files, trailing rows, orphan groups)."""
        p = self.path
        for root, _dirs, files in os.walk(p):
            for f in files:
                if _TMP_MARK in f:
                    os.unlink(os.path.join(root, f))
        meta = self._ends_arr.metadata
        codecs = [c.to_dict() for c in getattr(meta, "codecs", [])]
        if (codecs != [{"name": "bytes", "configuration": {"endian": "little"}}]
                or tuple(meta.chunk_grid.chunk_shape) != (_ENDS_CHUNK,)
                or meta.encode_chunk_key((0,)) != "c/0"):
            raise DatasetError(f"{p}: meta/episode_ends has an encoding this writer does not append to "
                               f"(codecs {codecs}); it was not written by doughlab")
        n_steps = self.n_steps
        if self.n_episodes == 0:
            for child in (p / "data").iterdir():
                if child.is_dir():
                    shutil.rmtree(child)
            self._data = {}
        else:
            for arr in self._data.values():
                if arr.shape[0] != n_steps:
                    arr.resize((n_steps, *arr.shape[1:]))
        for child in (p / "meta" / "episodes").iterdir():
            if child.is_dir() and not (child.name.isdigit() and int(child.name) < self.n_episodes):
                shutil.rmtree(child)

    def close(self) -> None:
        """Release the writer lock (idempotent)."""
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None

    def __enter__(self) -> DemoStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return (f"DemoStore({str(self.path)!r}, mode={self.mode!r}, episodes={self.n_episodes}, "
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

    def __contains__(self, key: str) -> bool:
        return key in self._index

    def __iter__(self) -> Iterator[Episode]:
        for i in range(self.n_episodes):
            yield self.episode(i)

    def has_episode(self, key: str) -> bool:
        """Whether an episode with this key is committed."""
        return key in self._index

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
            raise DatasetError(f"{self.path}: corrupt demo store: cannot read data/{name} rows "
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
                raise DatasetError(f"{self.path}: corrupt demo store: the data of episode {i} ({ep.key}) "
                                   "does not match its recorded digest")
        return len(idx)

    def expert_scores(self) -> np.ndarray:
        """(E,) float64 ``meta["expert_score"]`` per episode (NaN where absent)."""
        out = np.full(self.n_episodes, np.nan)
        for i, a in enumerate(self._attrs):
            s = a["meta"].get("expert_score") if isinstance(a["meta"], dict) else None
            if isinstance(s, int | float):
                out[i] = float(s)
        return out

    def summary(self) -> dict[str, Any]:
        """Counts and score statistics (plain JSON; non-finite numbers become ``None``)."""

        def num(x: float) -> float | None:
            return float(x) if x is not None and math.isfinite(x) else None

        lengths = np.diff(np.concatenate([[0], self._ends])) if self.n_episodes else np.zeros(0)
        scores = self.expert_scores()
        s = scores[np.isfinite(scores)]
        return {
            "path": str(self.path),
            "format_version": FORMAT_VERSION,
            "episodes": self.n_episodes,
            "steps": self.n_steps,
            "steps_per_episode": {
                "min": int(lengths.min()) if len(lengths) else None,
                "mean": num(lengths.mean()) if len(lengths) else None,
                "max": int(lengths.max()) if len(lengths) else None,
            },
            "expert_score_mean": num(s.mean()) if len(s) else None,
            "expert_score_std": num(s.std()) if len(s) else None,
            "expert_score_min": num(s.min()) if len(s) else None,
            "expert_score_max": num(s.max()) if len(s) else None,
            "expert_score_count": int(len(s)),
            "arrays": {name: {"step_shape": list(arr.shape[1:]), "dtype": str(arr.dtype)}
                       for name, arr in sorted(self._data.items())},
            "bytes": _dir_size(self.path),
            "attrs": self.attrs,
        }

    # ---------------------------------------------------------------- writing

    def _check_writable(self) -> None:
        if self.mode == "r" or self._lock_fd is None:
            raise DatasetError(f"{self.path}: store is open read-only (or closed); open it with mode='a'")

    def _prepare_arrays(self, key: str, arrays: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        p = self.path
        if not isinstance(arrays, Mapping) or not arrays:
            raise DatasetError(f"{p}: episode {key!r}: arrays must be a non-empty dict of name -> array")
        missing = [n for n in REQUIRED_ARRAYS if n not in arrays]
        if missing:
            raise DatasetError(f"{p}: episode {key!r}: missing arrays {missing} "
                               f"(need {list(REQUIRED_ARRAYS)})")
        out: dict[str, np.ndarray] = {}
        for name, value in arrays.items():
            if not isinstance(name, str) or not _KEY_RE.match(name):
                raise DatasetError(f"{p}: episode {key!r}: bad array name {name!r}")
            a = np.asarray(value, dtype=np.float32 if name in REQUIRED_ARRAYS else None)
            if a.ndim == 0:
                raise DatasetError(f"{p}: episode {key!r}: array {name!r} is a scalar; need (T, ...)")
            out[name] = np.ascontiguousarray(a)
        t = len(out["action"])
        if t == 0:
            raise DatasetError(f"{p}: episode {key!r}: has no steps")
        for name, a in out.items():
            if len(a) != t:
                raise DatasetError(f"{p}: episode {key!r}: array {name!r} has {len(a)} steps, action has {t}")
        expect = {"points": (3, "(T, N, 3)"), "goal": (3, "(T, M, 3)")}
        for name, (last, text) in expect.items():
            if out[name].ndim != 3 or out[name].shape[2] != last:
                raise DatasetError(f"{p}: episode {key!r}: {name} has shape {out[name].shape}, need {text}")
        if out["tool"].shape[1:] != (7,):
            raise DatasetError(f"{p}: episode {key!r}: tool has shape {out['tool'].shape}, need (T, 7)")
        if out["action"].ndim != 2:
            raise DatasetError(f"{p}: episode {key!r}: action has shape {out['action'].shape}, need (T, A)")
        for name in REQUIRED_ARRAYS:
            if not np.all(np.isfinite(out[name])):
                raise DatasetError(f"{p}: episode {key!r}: {name} contains NaN or inf")
        if self._data:
            if set(out) != set(self._data):
                raise DatasetError(f"{p}: episode {key!r}: arrays {sorted(out)} differ from the store's "
                                   f"{self.array_names}")
            for name, a in out.items():
                have = self._data[name]
                if a.shape[1:] != have.shape[1:] or a.dtype != have.dtype:
                    raise DatasetError(
                        f"{p}: episode {key!r}: {name} has per-step shape {a.shape[1:]} {a.dtype}, the store "
                        f"holds {have.shape[1:]} {have.dtype}")
        return out

    def append_episode(self, key: str, arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any], *,
                       fingerprint: str | None = None, provenance: Mapping[str, Any] | None = None) -> int:
        """Append one episode atomically and return its index.

        ``key``: stable identifier (e.g. ``"ep_00042"``; letters, digits, ``_.-``); a key already in the
        store is refused. ``arrays``: name -> (T, ...) array; ``points`` (T,N,3), ``goal`` (T,M,3),
        ``tool`` (T,7), ``action`` (T,A) are required and stored as float32; extra arrays keep their dtype.
        ``meta``: JSON-serialisable dict (config, ``expert_score``, ``loss_curve``, ``seed``, ...).
        ``fingerprint``: optional hash of the job's inputs, to detect a rerun with other settings.
        ``provenance``: run-dependent facts (wall time, host), excluded from content comparisons.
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
            "n_steps": int(len(data["action"])),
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
                    dtype=a.dtype, fill_value=_fill_value(a.dtype))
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
        _atomic_write_bytes(gdir / "zarr.json", json.dumps(doc, indent=1).encode())
        _after_phase("meta_written", e)

        # 3. the chunk of episode_ends holding entry e, written while the array's shape still says (e,)
        ends = np.concatenate([self._ends, [s + t]]).astype("<i8")
        j = e // _ENDS_CHUNK
        block = np.full(_ENDS_CHUNK, _ENDS_FILL, dtype="<i8")
        part = ends[j * _ENDS_CHUNK:(j + 1) * _ENDS_CHUNK]
        block[:len(part)] = part
        _atomic_write_bytes(p / "meta" / "episode_ends" / "c" / str(j), block.tobytes())
        _after_phase("ends_chunk_written", e)

        # 4. commit: one atomic replace of meta/episode_ends/zarr.json
        self._ends_arr.resize((e + 1,))
        self._ends = ends.astype(np.int64)
        self._attrs.append(attrs)
        self._index[key] = e
        _after_phase("committed", e)
        return e
