"""Inference overrides: change a checkpoint's config fields when it is loaded (``load_policy(..., overrides=)``).

A trained policy's sampler is part of its config (diffusion's ``inference_steps`` and ``samples``, DFO's
``dfo.n_samples``, Langevin's ``langevin.n_steps``, …); an override replaces such a field before the policy is
built, so the same weights can be evaluated with another sampler. Keys are the config's field names, dotted for
nested configs (``dfo.n_samples``); values are JSON (``16``, ``0.1``, ``true``, ``[64, 64]``) or a bare string.
A key that names no field, or a value that the config rejects, raises :class:`OverrideError` with one line; a
field that changes the weights' shapes fails when the weights are loaded (``CheckpointError``).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import typing
from collections.abc import Iterable
from typing import Any

from doughlab.errors import DoughlabError


class OverrideError(DoughlabError, ValueError):
    """An override key that names no config field, or a malformed ``key=value``."""


def parse_overrides(items: Iterable[str]) -> dict[str, Any]:
    """``["samples=16", "dfo.n_samples=4096"]`` → ``{"samples": 16, "dfo.n_samples": 4096}`` (values as JSON,
    else the bare string)."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            raise OverrideError(f"an override is key=value, got {item!r}")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        out[key.strip()] = value
    return out


def apply_overrides(config: dict[str, Any], overrides: dict[str, Any] | None, cls: type,
                    kind: str = "policy") -> dict[str, Any]:
    """A copy of the config dict ``config`` (``dataclasses.asdict`` form of the dataclass ``cls``) with the
    dotted ``overrides`` set. A key may name a field that the dict lacks (a checkpoint saved before the field
    existed). Raises :class:`OverrideError` when a key names no field of ``cls`` (the known ones are listed)."""
    out = copy.deepcopy(config)
    for key, value in (overrides or {}).items():
        node, node_cls, parts = out, cls, key.split(".")
        for depth, part in enumerate(parts):
            fields = {f.name for f in dataclasses.fields(node_cls)}
            if part not in fields:
                where = ".".join(parts[:depth]) or kind
                raise OverrideError(f"{kind} config has no field {key!r} ({where} has {sorted(fields)})")
            hint = typing.get_type_hints(node_cls)[part]
            if depth == len(parts) - 1:
                if dataclasses.is_dataclass(hint):
                    raise OverrideError(f"{key!r} is a nested config; set one of its fields ({key}.…)")
                node[part] = value
            else:
                if not dataclasses.is_dataclass(hint):
                    raise OverrideError(f"{'.'.join(parts[:depth + 1])!r} is not a nested config, in {key!r}")
                node = node.setdefault(part, {})
                node_cls = hint
    return out


def setting_keys(overrides: dict[str, Any] | None) -> list[str]:
    """The keys of ``overrides`` that name the observation/action setting (``setting``, ``setting.…``): a
    setting is chosen by its own options, never as a config override."""
    return [k for k in overrides or {} if k == "setting" or k.startswith("setting.")]
