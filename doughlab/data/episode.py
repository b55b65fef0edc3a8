"""One episode of a store, as the store holds it whatever the task: named per-step arrays (time first) and JSON
meta; its content digest; the checks every episode passes (names, one length T ≥ 1, JSON meta)."""

from __future__ import annotations

import dataclasses
import hashlib
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from doughlab.data.errors import DatasetError

KEY_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")
"""Episode keys and array names: letters, digits, ``_``, ``.``, ``-`` (not first)."""


class Schema(Protocol):
    """What a store's episodes must hold: ``required`` array names (checked when a store is opened) and
    ``prepare(where, arrays)`` → the arrays as stored (converted, checked; raises :class:`DatasetError`)."""

    required: tuple[str, ...]

    def prepare(self, where: str, arrays: Mapping[str, Any]) -> dict[str, np.ndarray]: ...


@dataclass
class Episode:
    """One stored episode: per-step ``arrays`` (time first, T rows each) and its JSON ``meta``."""

    index: int
    key: str
    arrays: dict[str, np.ndarray]
    meta: dict[str, Any]
    digest: str = ""
    fingerprint: str | None = None
    provenance: dict[str, Any] = field(default_factory=dict)

    @property
    def n_steps(self) -> int:
        return int(len(next(iter(self.arrays.values()))))

    def __getitem__(self, name: str) -> np.ndarray:
        return self.arrays[name]


def to_json(obj: Any, where: str = "meta") -> Any:
    """Convert ``obj`` to plain JSON types (numpy scalars/arrays, tuples, dataclasses, paths included); anything
    else (and a non-string key) is a :class:`DatasetError` naming ``where``."""
    if obj is None or isinstance(obj, bool | int | str | float):
        return obj
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return to_json(dataclasses.asdict(obj), where)
    if isinstance(obj, Mapping):
        out = {}
        for k, v in obj.items():
            if not isinstance(k, str):
                raise DatasetError(f"{where}: key {k!r} is not a string (episode meta must be JSON)")
            out[k] = to_json(v, f"{where}[{k!r}]")
        return out
    if isinstance(obj, list | tuple):
        return [to_json(v, f"{where}[{i}]") for i, v in enumerate(obj)]
    raise DatasetError(f"{where}: value of type {type(obj).__name__} is not JSON-serialisable")


def episode_digest(arrays: Mapping[str, np.ndarray]) -> str:
    """SHA-256 over the arrays' names, dtypes, shapes and bytes, by name: same content ⇔ same digest."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def prepare_any(where: str, arrays: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """No schema: any named (T, ...) arrays of one length T ≥ 1, stored with their dtype."""
    out: dict[str, np.ndarray] = {}
    for name, value in arrays.items():
        if not isinstance(name, str) or not KEY_RE.match(name):
            raise DatasetError(f"{where}: bad array name {name!r}")
        a = np.asarray(value)
        if a.ndim == 0:
            raise DatasetError(f"{where}: array {name!r} is a scalar; need (T, ...)")
        out[name] = np.ascontiguousarray(a)
    first = next(iter(out))
    t = len(out[first])
    if t == 0:
        raise DatasetError(f"{where}: has no steps")
    for name, a in out.items():
        if len(a) != t:
            raise DatasetError(f"{where}: array {name!r} has {len(a)} steps, {first} has {t}")
    return out
