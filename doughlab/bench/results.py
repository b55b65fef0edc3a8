"""Where a benchmark's result goes: returned as a plain dict and, given a path, written atomically as JSON."""

from __future__ import annotations

import dataclasses
import os
from typing import Any

from doughlab.io import write_json


def write_result(result: Any, path: str | os.PathLike | None) -> dict[str, Any]:
    """``result`` (a dict or a dataclass) as a dict, written to ``path`` (indented JSON) when one is given."""
    d = dataclasses.asdict(result) if dataclasses.is_dataclass(result) else result
    if path:
        write_json(path, d, indent=2)
    return d
