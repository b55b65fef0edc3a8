"""The on-disk format of an episode store: reading and checking its header and index, and repairing what an
interrupted writer left (:mod:`doughlab.data.store` holds the layout and the commit protocol).

Every check raises :class:`~doughlab.data.errors.DatasetError` naming the store's path and the problem.
"""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import zarr
from zarr.codecs import BytesCodec
from zarr.storage import LocalStore

from doughlab.data.errors import DatasetError
from doughlab.io import is_partial, write_bytes

FORMAT_VERSION = 1
"""Version of the on-disk layout; a store with another version is refused with a clear message."""

ENDS_CHUNK = 1024
ENDS_FILL = -1
OLD_TMP_MARK = ".doughlab-tmp-"
"""Temporary files of stores written before :mod:`doughlab.io` (removed by :func:`repair` too)."""


class AtomicLocalStore(LocalStore):
    """zarr ``LocalStore`` whose every write is temp file + ``os.replace`` (whatever the zarr version)."""

    async def set(self, key: str, value: Any) -> None:  # noqa: D102
        if not self._is_open:
            await self._open()
        self._check_writable()
        await asyncio.to_thread(write_bytes, self.root / key, value.to_bytes())

    def set_sync(self, key: str, value: Any) -> None:  # noqa: D102
        self._ensure_open_sync()
        self._check_writable()
        write_bytes(self.root / key, value.to_bytes())


def fill_value(dtype: np.dtype) -> Any:
    dtype = np.dtype(dtype)
    if dtype.kind == "f":
        return float("nan")
    if dtype.kind == "b":
        return False
    return 0


def dir_size(path: Path) -> int:
    total = 0
    for root, _dirs, files in os.walk(path):
        for f in files:
            try:
                total += os.stat(os.path.join(root, f)).st_size
            except OSError:
                pass
    return total


def create(path: Path, kind: str, noun: str) -> None:
    """Build an empty store of ``kind`` at ``path``: in a temporary sibling directory, renamed into place (atomic)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    for what in ("creating", "deleting"):  # temporary directories of a killed run
        for stale in path.parent.glob(f".{path.name}.{what}-*"):
            shutil.rmtree(stale, ignore_errors=True)
    tmp = path.with_name(f".{path.name}.creating-{uuid.uuid4().hex}")
    try:
        store = AtomicLocalStore(tmp)
        head = {"kind": kind, "format_version": FORMAT_VERSION, "attrs": {}}
        root = zarr.open_group(store=store, mode="w", zarr_format=3, attributes={"doughlab": head})
        root.create_group("data")
        meta = root.create_group("meta")
        meta.create_group("episodes")
        meta.create_array("episode_ends", shape=(0,), chunks=(ENDS_CHUNK,), dtype="int64",
                          fill_value=ENDS_FILL, compressors=None,
                          serializer=BytesCodec(endian="little"))
        os.rename(tmp, path)  # replaces an empty directory; fails on a non-empty one
    except OSError as e:
        raise DatasetError(f"{path}: cannot create a {noun} here ({e})") from e
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def read_json_doc(path: Path, store: Path, what: str) -> dict:
    """The JSON object at ``path`` (a file of the store at ``store``), ``what`` naming it in errors."""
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


def read_head(p: Path, kind: str, noun: str) -> dict:
    """The ``doughlab`` attributes of a store of ``kind`` at ``p`` (any format version); ``noun`` names the
    store in errors (``"demo store"``)."""
    if not p.exists():
        raise DatasetError(f"{p}: no {noun} here (the directory does not exist)")
    if not p.is_dir():
        raise DatasetError(f"{p}: is a file, not a {noun} directory")
    if not (p / "zarr.json").exists():
        if (p / ".zgroup").exists() or (p / ".zarray").exists():
            raise DatasetError(f"{p}: is a zarr v2 store; doughlab {noun}s are zarr v3")
        raise DatasetError(f"{p}: not a doughlab {noun} (no zarr.json; an empty or foreign directory)")
    doc = read_json_doc(p / "zarr.json", p, "the root metadata")
    if doc.get("zarr_format") != 3 or doc.get("node_type") != "group":
        raise DatasetError(f"{p}: not a doughlab {noun} (root zarr.json is not a zarr v3 group)")
    head = (doc.get("attributes") or {}).get("doughlab")
    if not isinstance(head, dict):
        raise DatasetError(f"{p}: a zarr group but not a doughlab {noun} (no 'doughlab' attribute)")
    if head.get("kind") != kind:
        raise DatasetError(f"{p}: a doughlab store of kind {head.get('kind')!r}, not a {noun}")
    return head


def read_header(path: str | os.PathLike, kind: str = "demos", noun: str = "demo store") -> dict:
    """Check that ``path`` is a doughlab store of ``kind`` and this format version; return its ``doughlab``
    attributes. Raises :class:`DatasetError` naming the path and the problem otherwise."""
    p = Path(path)
    head = read_head(p, kind, noun)
    version = head.get("format_version")
    if version != FORMAT_VERSION:
        raise DatasetError(
            f"{p}: {noun} format version {version!r}; this doughlab reads version {FORMAT_VERSION} "
            f"(regenerate the {noun}, or use the doughlab version that wrote it)")
    return head


def open_hierarchy(zstore: Any, p: Path, writable: bool, noun: str, required: tuple[str, ...]
                   ) -> tuple[Any, Any, np.ndarray, dict[str, Any]]:
    """Open a store's zarr hierarchy and check it: ``(root group, episode_ends array, ends (E,) int64,
    {name: data array})``."""
    mode = "r+" if writable else "r"
    try:
        root = zarr.open_group(store=zstore, mode=mode, zarr_format=3)
    except Exception as e:  # noqa: BLE001 - zarr raises many kinds
        raise DatasetError(f"{p}: cannot open the zarr hierarchy ({type(e).__name__}: {e})") from e
    for node in ("data", "meta", "meta/episodes", "meta/episode_ends"):
        if not (p / node / "zarr.json").exists():
            raise DatasetError(f"{p}: corrupt {noun}: {node} is missing")
    try:
        ends_arr = zarr.open_array(store=zstore, path="meta/episode_ends", mode=mode, zarr_format=3)
        ends = np.asarray(ends_arr[:], dtype=np.int64)
    except Exception as e:  # noqa: BLE001
        raise DatasetError(f"{p}: corrupt {noun}: cannot read meta/episode_ends ({type(e).__name__}: {e})") from e
    check_ends(p, ends)
    try:
        data = dict(zarr.open_group(store=zstore, path="data", mode=mode).arrays())
    except Exception as e:  # noqa: BLE001
        raise DatasetError(f"{p}: corrupt {noun}: cannot read data/ ({type(e).__name__}: {e})") from e
    check_data(p, ends, data, required)
    return root, ends_arr, ends, data


def check_ends(p: Path, ends: np.ndarray) -> None:
    """``meta/episode_ends`` must be 1-d and strictly increasing from a positive value."""
    if ends.ndim != 1:
        raise DatasetError(f"{p}: corrupt store: meta/episode_ends has shape {ends.shape}, not (E,)")
    if len(ends) and (ends[0] <= 0 or np.any(np.diff(ends) <= 0)):
        raise DatasetError(f"{p}: corrupt store: meta/episode_ends is not strictly increasing "
                           f"from a positive value ({ends[:8].tolist()}...)")


def check_data(p: Path, ends: np.ndarray, data: dict[str, Any], required: tuple[str, ...]) -> None:
    """Every ``required`` array is present and every array covers the committed steps."""
    n_steps = int(ends[-1]) if len(ends) else 0
    if not len(ends):
        return
    for name in required:
        if name not in data:
            raise DatasetError(f"{p}: corrupt store: array data/{name} is missing")
    for name, arr in data.items():
        if arr.shape[0] < n_steps:
            raise DatasetError(f"{p}: corrupt store: inconsistent meta/episode_ends: it ends at step {n_steps} "
                               f"but data/{name} has only {arr.shape[0]} rows")


def load_episode_attrs(p: Path, ends: np.ndarray) -> tuple[list[dict], dict[str, int]]:
    """The attributes of each committed episode's group and the key → index map, checked against ``ends``."""
    attrs: list[dict] = []
    index: dict[str, int] = {}
    for i in range(len(ends)):
        doc = read_json_doc(p / "meta" / "episodes" / f"{i:06d}" / "zarr.json", p,
                            f"the metadata of episode {i} (meta/episodes/{i:06d})")
        a = doc.get("attributes")
        if not isinstance(a, dict) or not isinstance(a.get("key"), str) or "meta" not in a:
            raise DatasetError(f"{p}: corrupt store: meta/episodes/{i:06d} lacks key/meta attrs")
        t = int(ends[i] - (ends[i - 1] if i else 0))
        if a.get("n_steps") != t:
            raise DatasetError(f"{p}: corrupt store: inconsistent meta/episode_ends: episode {i} "
                               f"({a['key']}) has {a.get('n_steps')} steps but episode_ends gives {t}")
        if a["key"] in index:
            raise DatasetError(f"{p}: corrupt store: episode key {a['key']!r} appears twice "
                               f"(episodes {index[a['key']]} and {i})")
        index[a["key"]] = i
        attrs.append(a)
    return attrs, index


def check_ends_encoding(p: Path, ends_array: Any) -> None:
    """The writer appends to ``meta/episode_ends`` chunk by chunk: it must have the encoding it wrote."""
    meta = ends_array.metadata
    codecs = [c.to_dict() for c in getattr(meta, "codecs", [])]
    if (codecs != [{"name": "bytes", "configuration": {"endian": "little"}}]
            or tuple(meta.chunk_grid.chunk_shape) != (ENDS_CHUNK,)
            or meta.encode_chunk_key((0,)) != "c/0"):
        raise DatasetError(f"{p}: meta/episode_ends has an encoding this writer does not append to "
                           f"(codecs {codecs}); it was not written by doughlab")


def repair(p: Path, n_episodes: int, n_steps: int, data: dict[str, Any]) -> dict[str, Any]:
    """Writer only: remove what an interrupted append left — temporary files, rows past the committed end and
    orphan episode groups; returns the data arrays that remain."""
    for root, _dirs, files in os.walk(p):
        for f in files:
            if is_partial(f) or OLD_TMP_MARK in f:
                os.unlink(os.path.join(root, f))
    if n_episodes == 0:
        for child in (p / "data").iterdir():
            if child.is_dir():
                shutil.rmtree(child)
        data = {}
    else:
        for arr in data.values():
            if arr.shape[0] != n_steps:
                arr.resize((n_steps, *arr.shape[1:]))
    for child in (p / "meta" / "episodes").iterdir():
        if child.is_dir() and not (child.name.isdigit() and int(child.name) < n_episodes):
            shutil.rmtree(child)
    return data
