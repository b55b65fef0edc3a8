"""The progress display of ``reproduce``: stage lines, a tqdm bar per stage, running results, and a
machine-readable mirror in ``OUT/progress.json``."""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path
from typing import Any

from doughlab.io import write_json


class Progress:
    """Stage lines, a tqdm bar per stage (done/total, ETA) and running results; mirrored to
    ``OUT/progress.json`` (stage, done, total, eta_s, elapsed_s, results) for scripts."""

    def __init__(self, out: Path, n_stages: int, enabled: bool = True, stream=None):
        self.out, self.n_stages, self.enabled = out, n_stages, enabled
        self.stream = stream or sys.stderr
        self.t0 = time.perf_counter()
        self.stage_name, self.stage_index, self.bar = "", 0, None
        self.results: dict[str, str] = {}
        self._done = self._total = 0
        self._stage_t0 = self.t0

    def log(self, msg: str) -> None:
        if not self.enabled:
            return
        if self.bar is not None:
            self.bar.write(msg, file=self.stream)
        else:
            print(msg, file=self.stream, flush=True)

    def stage(self, name: str, total: int | None = None, unit: str = "it") -> None:
        """Start stage ``name`` with ``total`` units of work (a bar is shown when total > 0)."""
        self.close_bar()
        self.stage_index += 1
        self.stage_name, self._done, self._total = name, 0, 0
        self._stage_t0 = time.perf_counter()
        el = time.perf_counter() - self.t0
        self.log(f"[{self.stage_index}/{self.n_stages}] {name}  (elapsed {fmt_s(el)})")
        self.set_total(total or 0, unit)

    def set_total(self, total: int, unit: str = "it") -> None:
        """The current stage's units of work, once known (the bar starts then; the count so far is kept)."""
        self._total = total
        if self.enabled and total and self.bar is None:
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=self._done, desc=f"  {self.stage_name}", unit=unit,
                            file=self.stream, dynamic_ncols=True, leave=False)
        self._write()

    def advance(self, n: int = 1, postfix: str | None = None) -> None:
        self._done += n
        if self.bar is not None:
            self.bar.update(n)
            if postfix:
                self.bar.set_postfix_str(postfix)
        self._write()

    def result(self, key: str, text: str) -> None:
        self.results[key] = text
        self.log(f"    {key}: {text}")
        self._write()

    def close_bar(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None

    def eta(self) -> float | None:
        """Seconds left in the current stage at its rate so far (None before the first unit)."""
        if not self._done or not self._total:
            return None
        rate = (time.perf_counter() - self._stage_t0) / self._done
        return rate * (self._total - self._done)

    def _write(self) -> None:
        try:
            write_json(self.out / "progress.json", {
                "stage": self.stage_name, "stage_index": self.stage_index, "stages": self.n_stages,
                "done": self._done, "total": self._total, "eta_s": self.eta(),
                "elapsed_s": time.perf_counter() - self.t0, "results": self.results})
        except OSError:
            pass


def fmt_s(s: float) -> str:
    """``m:ss`` (or ``h:mm:ss``) of ``s`` seconds."""
    s = int(round(s))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


def num(x: Any, digits: int = 4) -> str:
    """``x`` with ``digits`` significant digits, ``–`` if it is not a finite number."""
    return f"{x:.{digits}g}" if isinstance(x, int | float) and math.isfinite(x) else "–"
