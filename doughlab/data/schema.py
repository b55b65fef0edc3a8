"""The rolling task's demonstrations: what each episode holds (:data:`DEMO_SCHEMA`) and the store of them
(:class:`DemoStore`, an :class:`~doughlab.data.store.EpisodeStore` of kind ``demos``).

Per-step arrays (T steps; stored as float32, finite)::

    points  (T, N, 3)   observed partial point cloud
    goal    (T, M, 3)   target disc points
    tool    (T, 7)      roller position (3) + quaternion xyzw (4)
    action  (T, A)      action taken at that step (A = 3 for the rolling task)

plus any further per-step array (kept with its dtype). Episode meta: configuration JSON, ``expert_score``,
``loss_curve``, ``seed``, ...
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from doughlab.data.episode import prepare_any
from doughlab.data.errors import DatasetError
from doughlab.data.store import EpisodeStore

ACTION_BOUND = 1.0
"""The env's action box is [−ACTION_BOUND, ACTION_BOUND] per dimension (``doughlab/RollDough-v0``)."""
AT_BOUND_TOL = 1e-3
"""An action component within this of ±ACTION_BOUND counts as at the bound (saturated)."""


@dataclass(frozen=True)
class ArraySpec:
    """A required per-step array: ``shape`` of one step (None: any size; ``ndim`` = len(shape) + 1) and its
    text in errors (``"(T, N, 3)"``)."""

    shape: tuple[int | None, ...]
    text: str

    def matches(self, a: np.ndarray) -> bool:
        return a.ndim == len(self.shape) + 1 and all(w is None or w == n for w, n in zip(self.shape, a.shape[1:],
                                                                                        strict=True))


@dataclass(frozen=True)
class EpisodeSchema:
    """Required float32, finite arrays (``arrays``, name → :class:`ArraySpec`), the steps counted by ``length``."""

    arrays: Mapping[str, ArraySpec]
    length: str

    @property
    def required(self) -> tuple[str, ...]:
        return tuple(self.arrays)

    def prepare(self, where: str, arrays: Mapping[str, Any]) -> dict[str, np.ndarray]:
        """The episode's arrays as stored (required ones as float32); raises :class:`DatasetError` naming the
        first problem."""
        missing = [n for n in self.arrays if n not in arrays]
        if missing:
            raise DatasetError(f"{where}: missing arrays {missing} (need {list(self.arrays)})")
        ordered = {self.length: arrays[self.length], **arrays}  # lengths are checked against ``length``
        out = prepare_any(where, {n: np.asarray(v, dtype=np.float32) if n in self.arrays else v
                                  for n, v in ordered.items()})
        out = {n: out[n] for n in arrays}  # the caller's order
        for name, spec in self.arrays.items():
            if not spec.matches(out[name]):
                raise DatasetError(f"{where}: {name} has shape {out[name].shape}, need {spec.text}")
        for name in self.arrays:
            if not np.all(np.isfinite(out[name])):
                raise DatasetError(f"{where}: {name} contains NaN or inf")
        return out


DEMO_SCHEMA = EpisodeSchema(arrays={"points": ArraySpec((None, 3), "(T, N, 3)"),
                                    "goal": ArraySpec((None, 3), "(T, M, 3)"),
                                    "tool": ArraySpec((7,), "(T, 7)"),
                                    "action": ArraySpec((None,), "(T, A)")}, length="action")
"""The rolling task's demonstration episodes."""
REQUIRED_ARRAYS = DEMO_SCHEMA.required
"""Per-step arrays every demonstration must have (extra arrays are stored as given)."""


class DemoStore(EpisodeStore):
    """The demonstration store of the rolling task: an :class:`EpisodeStore` checked by :data:`DEMO_SCHEMA`,
    with the experts' scores (``meta["expert_score"]``) in its summary."""

    KIND = "demos"
    NOUN = "demo store"
    SCHEMA = DEMO_SCHEMA

    def expert_scores(self) -> np.ndarray:
        """(E,) float64 ``meta["expert_score"]`` per episode (NaN where absent)."""
        out = np.full(self.n_episodes, np.nan)
        for i in range(self.n_episodes):
            meta = self.meta(i)
            s = meta.get("expert_score") if isinstance(meta, dict) else None
            if isinstance(s, int | float):
                out[i] = float(s)
        return out

    def summary(self) -> dict[str, Any]:
        """Counts, episode lengths, expert-score statistics, the actions' range (``actions``: per-dimension
        ``min``/``max``, ``at_bound`` — the share of steps whose component lies within :data:`AT_BOUND_TOL` of the
        env's box — and ``any_at_bound``), arrays and size (plain JSON; non-finite numbers become ``None``)."""

        def num(x: float) -> float | None:
            return float(x) if x is not None and math.isfinite(x) else None

        scores = self.expert_scores()
        s = scores[np.isfinite(scores)]
        stats = {"expert_score_mean": num(s.mean()) if len(s) else None,
                 "expert_score_std": num(s.std()) if len(s) else None,
                 "expert_score_min": num(s.min()) if len(s) else None,
                 "expert_score_max": num(s.max()) if len(s) else None,
                 "expert_score_count": int(len(s))}
        relabelled = [m for m in map(self.meta, range(self.n_episodes)) if isinstance(m, dict) and "relabel" in m]
        if relabelled:  # ``demos relabel``'s episodes, apart (the expert_score_* above are over every episode)
            def mean(key: str) -> float | None:
                v = [float(m[key]) for m in relabelled if isinstance(m.get(key), int | float)]
                return num(float(np.mean(v))) if v else None

            stats["relabelled"] = {"episodes": len(relabelled), "expert_score_mean": mean("expert_score"),
                                   "policy_score_mean": mean("init_score")}
        if self.n_steps and "action" in self.array_names:
            a = self.read_steps("action").reshape(self.n_steps, -1).astype(np.float64)
            at = np.abs(a) >= ACTION_BOUND - AT_BOUND_TOL
            stats["actions"] = {"min": [num(x) for x in a.min(0)], "max": [num(x) for x in a.max(0)],
                                "at_bound": [round(float(x), 4) for x in at.mean(0)],
                                "any_at_bound": round(float(at.any(1).mean()), 4)}
        return {**super().summary(), **stats}


def config_name(meta: Mapping[str, Any], default: str | None = None) -> str:
    """The configuration an episode demonstrates, from its meta: its name, else its configuration's name, else
    ``default`` when given, else the configuration's canonical JSON."""
    if meta.get("config_name"):
        return str(meta["config_name"])
    cfg = meta.get("config") or {}
    if cfg.get("name"):
        return str(cfg["name"])
    return default if default is not None else json.dumps(cfg, sort_keys=True)
