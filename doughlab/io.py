"""Atomic file writing and JSON, for every layer: a file is written to a temporary sibling, then moved onto its
name with ``os.replace`` (atomic on POSIX).

A reader (or a resumed run) therefore sees either the previous complete file or the new complete file, never a
partial one, whatever kills the writer. Temporary siblings are named ``.<stem>.<hex>.partial<suffix>`` (the
suffix is kept so that writers choosing a format by it work); :func:`clean_partials` removes those a killed
writer left.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from doughlab.errors import FileFormatError

PARTIAL_MARK = ".partial"
"""Part of every temporary name (:func:`tmp_path`)."""


def tmp_path(path: str | os.PathLike) -> Path:
    """A unique temporary sibling of ``path`` with the same suffix."""
    p = Path(path)
    return p.with_name(f".{p.stem}.{uuid.uuid4().hex[:8]}{PARTIAL_MARK}{p.suffix}")


def is_partial(name: str) -> bool:
    """Whether a file name is a temporary sibling made by :func:`tmp_path`."""
    return name.startswith(".") and PARTIAL_MARK in name


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path to write; on success it is moved onto ``path``, on error removed."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_path(p)
    try:
        yield tmp
        os.replace(tmp, p)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


def write_bytes(path: str | os.PathLike, data: bytes | memoryview) -> Path:
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(data)
    return Path(path)


def write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def jsonable(x: Any) -> Any:
    """Plain-JSON version of ``x``: numpy scalars/arrays to Python, paths to str, non-finite floats to None."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, np.generic):
        return jsonable(x.item())
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, Path):
        return str(x)
    return x


def json_dumps(obj: Any, indent: int | None = None, sort_keys: bool = False) -> str:
    """``json.dumps`` of :func:`jsonable` ``(obj)``."""
    return json.dumps(jsonable(obj), indent=indent, sort_keys=sort_keys)


def json_roundtrip(obj: Any) -> Any:
    """``obj`` as it reads back from a JSON file (tuples become lists, NaN becomes None, ...)."""
    return json.loads(json_dumps(obj))


def write_json(path: str | os.PathLike, obj: Any, indent: int | None = 1) -> Path:
    """Write ``obj`` as JSON atomically (non-finite floats become null)."""
    return write_text(path, json_dumps(obj, indent=indent) + "\n")


def read_json(path: str | os.PathLike, default: Any = None) -> Any:
    """JSON content of ``path``, or ``default`` if the file does not exist."""
    p = Path(path)
    if not p.is_file():
        return default
    try:
        return json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise FileFormatError(f"{p} is not valid JSON ({e}); delete it to recompute it") from e


def save_npz(path: str | os.PathLike, **arrays: np.ndarray) -> Path:
    """``np.savez_compressed`` atomically."""
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez_compressed(f, **arrays)
    return Path(path)


def copy_file(src: str | os.PathLike, dst: str | os.PathLike) -> Path:
    """Copy ``src`` to ``dst`` atomically."""
    with atomic_path(dst) as tmp:
        shutil.copyfile(src, tmp)
    return Path(dst)


def clean_partials(directory: str | os.PathLike) -> int:
    """Remove leftover temporary files (:func:`is_partial`) under ``directory``; returns the count."""
    d = Path(directory)
    if not d.is_dir():
        return 0
    n = 0
    for root, _dirs, files in os.walk(d):
        for name in files:
            if is_partial(name):
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(os.path.join(root, name))
                    n += 1
    return n
