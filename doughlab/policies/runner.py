"""Closed-loop execution of a policy of any setting: frame history, previous actions, action chunks.

:class:`PolicyRunner` (diffusion_policy's env runner, stateful): ``reset()`` before an episode, then
``act(obs) -> (A,)`` with the env's raw observation each step (or ``act_batch(obs) -> (B, A)`` for B envs
stepped together). It keeps the last k observations (the first one repeated at the start, as the dataset
pads), the last p executed actions (zeros at the start) and a queue of planned actions: when the queue is
empty it predicts a chunk of H actions and queues the first K (``setting.execute``), so the policy is
queried every K steps. :func:`rollout_scores` rolls a policy out on task configurations with it (the
trainer's closed-loop validation).

Two inference-time choices leave what the policy sees and was trained on alone (:class:`Execution`): another
K (``execute``, 1 ≤ K ≤ H: e.g. a chunk-trained policy re-planned every step), and ACT's temporal ensembling
(``ensemble`` m ≥ 0; Zhao et al. 2023): the policy is queried every step, and the action executed at step t is
the weighted mean of the predictions for step t of every chunk still covering it (at most H), weight
exp(−m·i) with i = 0 the oldest, normalized; m = 0 is the plain mean.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any, NamedTuple

import numpy as np
import torch

from doughlab.errors import DoughlabError
from doughlab.policies.base import Policy
from doughlab.policies.precision import PRECISIONS, autocast
from doughlab.policies.setting import Setting


class ExecutionError(DoughlabError, ValueError):
    """An inference-time execution that the policy's setting cannot run."""


@dataclass(frozen=True)
class Execution:
    """How the runner executes a policy's chunks (see the module docstring).

    execute: actions executed before re-planning (None: the setting's K); ensemble: ACT's temporal-ensembling
    coefficient m ≥ 0 (None: off; on, the policy is queried every step and ``execute`` must be None or 1);
    precision: of each query, ``bfloat16`` runs ``predict`` under bfloat16 autocast (:mod:`doughlab.policies.precision`;
    None: float32).
    """

    execute: int | None = None
    ensemble: float | None = None
    precision: str | None = None

    def __post_init__(self) -> None:
        if self.execute is not None and (isinstance(self.execute, bool) or not isinstance(self.execute, int)
                                         or self.execute < 1):
            raise ExecutionError(f"execute must be an integer ≥ 1, got {self.execute!r}")
        if self.ensemble is not None:
            if isinstance(self.ensemble, bool) or not isinstance(self.ensemble, (int, float)) \
                    or not np.isfinite(self.ensemble) or self.ensemble < 0:
                raise ExecutionError(f"ensemble (temporal-ensembling coefficient) must be a number ≥ 0, "
                                     f"got {self.ensemble!r}")
            if self.execute not in (None, 1):
                raise ExecutionError(f"temporal ensembling queries the policy every step; execute "
                                     f"{self.execute} cannot go with it")
        if self.precision is not None and self.precision not in PRECISIONS:
            raise ExecutionError(f"precision must be one of {list(PRECISIONS)}, got {self.precision!r}")
        if self.precision == "float32":  # the default: one spelling, so fingerprints do not depend on it
            object.__setattr__(self, "precision", None)

    @property
    def is_default(self) -> bool:
        return self.execute is None and self.ensemble is None and self.precision is None

    def check(self, setting: Setting) -> None:
        """Raise :class:`ExecutionError` when ``setting``'s chunk cannot be run this way."""
        if self.execute is not None and self.execute > setting.chunk:
            raise ExecutionError(f"execute {self.execute} exceeds the chunk H = {setting.chunk} of setting "
                                 f"{setting.name!r}")

    def to_dict(self) -> dict[str, Any]:
        return {k: v for k, v in asdict(self).items() if v is not None}


class PolicyRunner:
    """Closed-loop state for one policy over B envs (see the module docstring)."""

    def __init__(self, policy: Policy, generator: torch.Generator | None = None,
                 execution: Execution | None = None):
        self.policy = policy
        self.setting: Setting = policy.setting
        self.execution = execution or Execution()
        self.execution.check(self.setting)
        self.execute = self.execution.execute or self.setting.execute
        self.generator = generator
        self.A = policy.env_action_dim
        self.replans = 0  # how many times the policy was queried since reset()
        self.reset()

    def reset(self, generator: torch.Generator | None = None) -> None:
        """Forget the history and the queued actions (call before each episode)."""
        if generator is not None:
            self.generator = generator
        self._points: list[np.ndarray] = []
        self._tools: list[np.ndarray] = []
        self._prev: np.ndarray | None = None  # (B, p, A)
        self._queue: list[np.ndarray] = []  # each (B, A)
        self._chunks: list[np.ndarray] = []  # temporal ensembling: the last ≤ H chunks (B, H, A), oldest first
        self.replans = 0

    def window(self, obs: dict[str, Any]) -> dict[str, np.ndarray]:
        """Record the batched raw observation ``obs`` (``points (B,N,3)``, ``goal (B,M,3)``, ``tool (B,T)``) and
        return the policy's input window (``policies.processing`` layout, batched)."""
        s = self.setting
        pts, tool = np.asarray(obs["points"], np.float32), np.asarray(obs["tool"], np.float32)
        if not self._points:  # episode start: the first frame fills the history
            self._points, self._tools = [pts] * s.obs_frames, [tool] * s.obs_frames
            self._prev = np.zeros((len(tool), s.prev_actions, self.A), np.float32)
        else:
            self._points = [*self._points[1:], pts]
            self._tools = [*self._tools[1:], tool]
        win: dict[str, np.ndarray] = {"goal": np.asarray(obs["goal"], np.float32)}
        if s.obs_frames == 1:
            win["points"], win["tool"] = pts, tool
        else:
            win["points"], win["tool"] = np.stack(self._points, 1), np.stack(self._tools, 1)
        if s.prev_actions > 0:
            win["prev_action"] = self._prev.copy()
        return win

    def act_batch(self, obs: dict[str, Any]) -> np.ndarray:
        """Actions ``(B, A)`` for the raw observations of B envs at the current step."""
        win = self.window(obs)
        if self.execution.ensemble is not None:
            a = self._ensembled(self._predict(win))
        else:
            if not self._queue:
                chunk = self._predict(win)
                self._queue = [chunk[:, i] for i in range(self.execute)]
            a = self._queue.pop(0)
        if self.setting.prev_actions > 0:
            self._prev = np.concatenate([self._prev[:, 1:], a[:, None].astype(np.float32)], axis=1)
        return a

    def _predict(self, win: dict[str, np.ndarray]) -> np.ndarray:
        """The policy's chunk ``(B, H, A)`` for the window ``win`` (one query)."""
        with autocast(self.execution.precision or "float32"):
            chunk = self.policy.predict(win, generator=self.generator)
        self.replans += 1
        return np.asarray(chunk, dtype=np.float64).reshape(len(win["goal"]), self.setting.chunk, self.A)

    def _ensembled(self, chunk: np.ndarray) -> np.ndarray:
        """ACT's temporal ensemble at this step: ``chunk`` joins the last H − 1 chunks; chunk j of n (oldest
        first) predicted this step as its entry n − 1 − j, weighted exp(−m·j)."""
        self._chunks = [*self._chunks, chunk][-self.setting.chunk:]
        n = len(self._chunks)
        w = np.exp(-float(self.execution.ensemble) * np.arange(n))
        preds = np.stack([c[:, n - 1 - j] for j, c in enumerate(self._chunks)])  # (n, B, A)
        return np.tensordot(w / w.sum(), preds, axes=1)

    def act(self, obs: dict[str, Any]) -> np.ndarray:
        """One env's action ``(A,)`` for its raw (unbatched) observation."""
        return self.act_batch({k: np.asarray(v)[None] for k, v in obs.items()})[0]


def rollout_scores(policy: Policy, configs: Sequence[Any], preset: str = "quick", seed: int = 0,
                   obs_transform: Callable[[dict[str, np.ndarray]], dict[str, np.ndarray]] | None = None
                   ) -> list[float]:
    """Final normalized EMD of closed-loop episodes of ``policy`` on each of ``configs`` (task configurations,
    names or dicts): the B episodes run as the B scenes of one batched simulator
    (:class:`~doughlab.tasks.vector_env.RollDoughVectorEnv`; scene i seeded ``seed + i``, each scene exactly the
    single env's episode), and the policy sees one batch per step. Actions are clipped to [−1, 1]; an episode whose
    simulation fails scores −1. Inference is seeded by ``seed``; ``obs_transform`` (optional) maps each batched raw
    observation before the runner sees it (e.g. subsampling the clouds)."""
    return [float(x) for x in closed_loop(policy, configs, preset, seed, obs_transform).scores]


class ClosedLoopEpisodes(NamedTuple):
    """What :func:`closed_loop` did, one row per configuration."""

    actions: np.ndarray  # (B, T, A) float32 as executed: clipped to [−1, 1], zeros after an episode ended
    scores: np.ndarray  # (B,) final normalized EMD; −1 where the simulation failed
    steps: np.ndarray  # (B,) int, env steps each episode ran
    failed: np.ndarray  # (B,) bool, the simulation failed (the env terminated the episode)


def closed_loop(policy: Policy, configs: Sequence[Any], preset: str = "quick", seed: int = 0,
                obs_transform: Callable[[dict[str, np.ndarray]], dict[str, np.ndarray]] | None = None
                ) -> ClosedLoopEpisodes:
    """The episodes of :func:`rollout_scores`, with what was done (:class:`ClosedLoopEpisodes`): a failed
    simulation is told apart by ``failed``, not by its score, so a legitimate score ≤ −1 is never taken for one."""
    from doughlab.tasks import get_preset, load_config
    from doughlab.tasks.vector_env import RollDoughVectorEnv

    p = get_preset(preset)
    cfgs = [load_config(c) for c in configs]
    executed = np.zeros((len(cfgs), p.horizon, policy.env_action_dim), np.float32)
    if not cfgs:
        return ClosedLoopEpisodes(executed, np.zeros(0), np.zeros(0, int), np.zeros(0, bool))
    env = RollDoughVectorEnv(len(cfgs), preset=p)
    obs, _ = env.reset(seed=[seed + i for i in range(len(cfgs))], options={"configs": cfgs})
    gen = torch.Generator(device=policy.device).manual_seed(seed)
    runner = PolicyRunner(policy, gen)
    scores = np.full(len(cfgs), np.nan)
    steps = np.zeros(len(cfgs), int)
    live = np.ones(len(cfgs), bool)
    failed = np.zeros(len(cfgs), bool)
    for t in range(p.horizon):
        batch = obs_transform(obs) if obs_transform is not None else obs
        actions = np.where(live[:, None], np.clip(runner.act_batch(batch), -1.0, 1.0), 0.0)
        executed[:, t] = actions
        steps += live
        obs, _, terminated, truncated, info = env.step(actions)
        for i in np.flatnonzero(live & (terminated | truncated)):
            failed[i] = bool(terminated[i])
            scores[i] = -1.0 if failed[i] else float(info["normalized_emd"][i])
            live[i] = False
        if not live.any():
            break
    return ClosedLoopEpisodes(executed, scores, steps, failed)
