"""Copy a finished study's small outputs into a directory that is committed (``doughlab publish RUN DEST``).

A reproduce run holds gigabytes (demonstrations, checkpoints, final particles, videos) beside a few small files
that are its results: the table (``results.md/.json/.csv``), the run's metadata and stage times (``run.json``,
``settings.json``), every episode's score (``per_config_scores.json``), the training logs and the figures. This
copies those (:data:`PUBLISHED`, and with ``all_heatmaps`` every method's own heatmap) and writes
``DEST/published.json``: the source run and each file's SHA-256, so a committed table can be traced to its run.
A file of :data:`PUBLISHED` that is in ``DEST`` but not in the run (a budget figure made by another command) is
kept and listed as kept, never deleted.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

from doughlab.evaluation.context import ReproduceError
from doughlab.io import copy_file, read_json, write_json

REQUIRED = ("settings.json", "results.json", "results.md", "results.csv", "run.json", "per_config_scores.json")
"""What a run's report stage always writes: without these the run has not finished."""
PUBLISHED = (*REQUIRED, "training_logs.json", "learning_curves.png", "heatmap.png", "heatmap_all.png",
             "contact_sheet.png", "budget.json", "budget.png")
"""The small outputs copied, when the run has them."""
MANIFEST = "published.json"


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def publish(run: str | Path, dest: str | Path, all_heatmaps: bool = False) -> dict[str, Any]:
    """Copy the small outputs of the finished reproduce run ``run`` into ``dest``; returns the manifest
    (``source``, ``files`` {name: sha256}, ``kept`` names of ``dest`` not in the run). Raises
    :class:`ReproduceError` (nothing copied) when ``run`` is no reproduce run or its report is missing."""
    run, dest = Path(run), Path(dest)
    if not (run / "settings.json").is_file():
        raise ReproduceError(f"{run} is not a reproduce run (no settings.json)")
    missing = [n for n in REQUIRED if not (run / n).is_file()]
    if missing:
        raise ReproduceError(f"{run} has not finished its report ({', '.join(missing)} missing); run "
                             "`doughlab reproduce` on it to the end first")
    if dest.resolve() == run.resolve():
        raise ReproduceError(f"publish copies a run elsewhere; {dest} is the run itself")
    names = [n for n in PUBLISHED if (run / n).is_file()]
    if all_heatmaps:
        names += sorted(p.name for p in run.glob("heatmap_*.png") if p.name not in names)
    dest.mkdir(parents=True, exist_ok=True)
    files = {}
    for name in names:
        copy_file(run / name, dest / name)
        files[name] = _sha256(dest / name)
    kept = sorted(n for n in {*PUBLISHED, *(p.name for p in dest.glob("heatmap_*.png"))}
                  if (dest / n).is_file() and n not in files)
    manifest = {"source": str(run.resolve()), "study": read_json(run / "results.json").get("_meta", {}),
                "files": files, "kept": kept}
    write_json(dest / MANIFEST, manifest)
    return manifest
