"""What every stage of ``reproduce`` shares: the run directory's layout, the settings, the seeds and the
progress display (:class:`RunContext`), and the run's fixed choices (evaluated configurations)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from doughlab.errors import DoughlabError
from doughlab.evaluation.methods import REGISTRY, Method
from doughlab.evaluation.progress import Progress
from doughlab.evaluation.settings import ReproduceSettings
from doughlab.io import read_json, write_json

SPLITS = ("heldout", "train")
"""The splits every method is evaluated on."""


class ReproduceError(DoughlabError, RuntimeError):
    """The output directory belongs to another run, or a stage failed."""


@dataclass
class RunContext:
    """One reproduction run: ``out`` (``demos/``, ``train/<method>/seed<k>``, ``eval/<method>/seed<k>/<split>``,
    the report's files), its settings, training seeds, executor and progress display, and the timings."""

    out: Path
    settings: ReproduceSettings
    seeds: list[int]
    executor: str
    address: str | None
    progress: Progress
    timings: dict[str, Any]

    @property
    def demos(self) -> Path:
        return self.out / "demos"

    def train_dir(self, method: str, seed: int) -> Path:
        return self.out / "train" / method / f"seed{seed}"

    def eval_dir(self, method: str, seed: int, split: str) -> Path:
        return self.out / "eval" / method / f"seed{seed}" / split

    def methods(self) -> list[Method]:
        """The registry's methods this run includes, in registry order."""
        return [m for m in REGISTRY.values() if m.name in self.settings.methods]

    def method_seeds(self, method: str) -> list[int]:
        return [0] if REGISTRY[method].seedless else list(self.seeds)

    def done_marker(self, method: str, seed: int) -> Path:
        """``DONE.json`` of a training run: written when it finished (its checkpoint and summary)."""
        return self.train_dir(method, seed) / "DONE.json"

    def checkpoint_of(self, method: str, seed: int) -> Path | None:
        """The checkpoint evaluation uses of a finished training run (None while unfinished): the one the run
        chose, or an imitation learner's last weights where the settings' ``eval_checkpoint`` is ``last``."""
        done = read_json(self.done_marker(method, seed))
        if done is None:
            return None
        name = done["checkpoint"]
        if self.settings.eval_checkpoint == "last" and REGISTRY[method].train == "imitation":
            name = "last"
        return self.train_dir(method, seed) / name

    def eval_configs(self) -> dict[str, list[str]]:
        """The configurations evaluated per split (fixed at first use in ``OUT/eval_configs.json``)."""
        from doughlab.data import DemoStore, config_name
        from doughlab.evaluation.subsets import spread_configs

        path = self.out / "eval_configs.json"
        saved = read_json(path)
        if saved is not None:
            return saved
        with DemoStore(self.demos, mode="r") as st:
            demonstrated = {config_name(st.meta(i)) for i in range(st.n_episodes)}
        s = self.settings
        chosen = {"heldout": [c.name for c in spread_configs("heldout", s.heldout_configs)],
                  "train": [c.name for c in spread_configs("train", s.train_configs, prefer=demonstrated)]}
        chosen["train_demonstrated"] = [c for c in chosen["train"] if c in demonstrated]
        write_json(path, chosen)
        return chosen
