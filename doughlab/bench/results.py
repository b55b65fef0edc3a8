"""Where a benchmark's result goes: returned as a plain dict and, given a path, written atomically as JSON, with
the machine it ran on (``host``: :func:`doughlab.machine.machine_info`)."""

from __future__ import annotations

import dataclasses
import os
from typing import Any

from doughlab.io import write_json
from doughlab.machine import machine_info


def write_result(result: Any, path: str | os.PathLike | None) -> dict[str, Any]:
    """``result`` (a dict or a dataclass) as a dict with a ``host`` entry (the machine, unless the result has one),
    written to ``path`` (indented JSON) when one is given."""
    d = dataclasses.asdict(result) if dataclasses.is_dataclass(result) else dict(result)
    d.setdefault("host", machine_info())
    if path:
        write_json(path, d, indent=2)
    return d
