"""``doughlab bench workers``: the speed-up of ``doughlab reproduce`` from 1 to N worker processes, stage by stage.

The same small study — ``demo_episodes`` demonstrations made one per job (``demo_batch`` 1), ``methods`` trained
for ``train_steps`` gradient steps per seed, evaluated on ``heldout_configs`` held-out and ``train_configs``
training configurations — is run from scratch into ``OUT/w<N>`` once per worker count (the smallest first), with
every other setting the preset's ``reproduce`` default. Each run's stage times come from its ``timings.json``
(wall seconds of ``demos``, ``train``, ``evaluate``, ``report``, and ``total_s``); ``speedup[stage]`` is the
first count's time over this one's and ``efficiency`` the speed-up per worker added (speed-up × first / N).
``job_seconds``: the work inside the stages (the sum over jobs of each job's own seconds: the expert's
optimisation per demonstration, each training run), and ``job_slowdown``, a job's mean seconds beside N − 1 others
over its mean at the first count: what sharing the cores' memory system costs, apart from start-up and load
balance. The runs must agree: ``max_score_difference`` is the largest difference between worker counts of any
method's held-out or training mean (0 for deterministic learners: the work is the same, only where it runs differs).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any

from doughlab.bench.results import write_result  # noqa: F401  (the CLI writes through it)
from doughlab.errors import ArgumentRangeError
from doughlab.io import read_json

STAGE_NAMES = ("demos", "train", "evaluate", "report")


def run_workers_bench(out: str | Path, preset: str = "quick", workers: tuple[int, ...] = (1, 2), seeds: int = 2,
                      methods: tuple[str, ...] = ("bc", "ibc-dfo", "scripted"), demo_episodes: int = 4,
                      train_steps: int = 150, heldout_configs: int = 4, train_configs: int = 2,
                      keep: bool = False) -> dict[str, Any]:
    """Run the study once per worker count into ``out/w<N>`` and compare (see the module docstring); the run
    directories are removed afterwards unless ``keep``."""
    counts = tuple(sorted(set(int(w) for w in workers)))
    if not counts or counts[0] < 1:
        raise ArgumentRangeError(f"worker counts must be ≥ 1, got {list(workers)}")
    if len(counts) < 2:
        raise ArgumentRangeError(f"need at least two different worker counts to compare, got {list(workers)}")
    from doughlab.evaluation.reproduce import reproduce
    from doughlab.evaluation.settings import reproduce_settings

    overrides = {"demo_episodes": demo_episodes, "demo_batch": 1, "train_steps": train_steps, "train_epochs": 0.0,
                 "plateau_patience": 0, "heldout_configs": heldout_configs, "train_configs": train_configs,
                 "videos": 0, "contact_configs": 0, "methods": tuple(methods)}
    reproduce_settings(preset, overrides)  # a bad size or method fails here, before anything runs
    out = Path(out)
    runs: dict[int, dict[str, Any]] = {}
    load_before = list(os.getloadavg())
    for n in counts:
        run_dir = out / f"w{n}"
        if run_dir.exists():
            shutil.rmtree(run_dir)  # a speed-up is measured from scratch, never on a resumed run
        reproduce(run_dir, preset, seeds=seeds, overrides={**overrides, "workers": n}, progress=False)
        runs[n] = _measure(run_dir)
        if not keep:
            shutil.rmtree(run_dir)
    base = runs[counts[0]]
    for n, r in runs.items():
        r["speedup"] = {k: _ratio(base["stages_s"].get(k), v) for k, v in r["stages_s"].items()}
        r["speedup"]["total"] = _ratio(base["total_s"], r["total_s"])
        r["efficiency"] = r["speedup"]["total"] * counts[0] / n
        r["job_slowdown"] = {k: _ratio(v, base["job_mean_s"].get(k)) for k, v in r["job_mean_s"].items()}
    diffs = [abs(r["scores"][m] - base["scores"][m]) for r in runs.values() for m in base["scores"]
             if m in r["scores"]]
    return {"preset": preset, "seeds": seeds, "methods": list(methods), "workers": list(counts),
            "sizes": {k: v for k, v in overrides.items() if k != "methods"}, "cpu_count": os.cpu_count(),
            "load_average_before": load_before, "load_average_after": list(os.getloadavg()),
            "runs": {f"w{n}": r for n, r in runs.items()},
            "speedup_total": runs[counts[-1]]["speedup"]["total"],
            "max_score_difference": max(diffs, default=0.0)}


def _measure(run_dir: Path) -> dict[str, Any]:
    """Stage times, job seconds and score means of one finished run."""
    timing = read_json(run_dir / "timings.json")["runs"][-1]
    run = read_json(run_dir / "run.json", default={})
    results = read_json(run_dir / "results.json", default={})
    demos = [float(m["optimize_seconds"]) for m in _demo_meta(run_dir) if m.get("optimize_seconds") is not None]
    train = [float(v["seconds"]) for seeds in (run.get("train") or {}).values() for v in seeds.values()
             if isinstance(v, dict) and v.get("seconds") is not None]
    jobs = {"demos": demos, "train": train}
    scores = {f"{m}/{split}": float(r[f"{split}_mean"]) for m, r in results.items() if not m.startswith("_")
              for split in ("heldout", "train") if isinstance(r, dict) and r.get(f"{split}_mean") is not None}
    return {"stages_s": {k: float(v) for k, v in timing["stages"].items() if k in STAGE_NAMES},
            "total_s": float(timing["total_s"]),
            "job_seconds": {k: sum(v) for k, v in jobs.items()},
            "job_mean_s": {k: sum(v) / len(v) for k, v in jobs.items() if v}, "scores": scores}


def _demo_meta(run_dir: Path) -> list[dict[str, Any]]:
    from doughlab.data import DemoStore

    with DemoStore(run_dir / "demos", mode="r") as store:
        return [store.meta(i) for i in range(store.n_episodes)]


def _ratio(a: float | None, b: float | None) -> float | None:
    return None if a is None or not b else float(a) / float(b)
