"""What can be evaluated: a policy checkpoint, or the special agents ``expert``, ``scripted``, ``noop``,
``oracle``.

- checkpoint: a directory written by ``Policy.save`` (or a training run's directory holding ``policy/``,
  ``best/``, ``final/`` or ``last/``, first found); closed loop through the policy's runner
  (:class:`doughlab.policies.runner.PolicyRunner`: frame history, previous actions, action chunks re-planned
  every ``execute`` steps; a single-frame policy is queried once per step with a batch of 1); SAC checkpoints
  (kind ``sac``) load the same way.
- ``expert``: per configuration, trajectory optimisation (:func:`doughlab.expert.optimize_actions`) and
  open-loop replay of its plan. With ``plan_cache`` (a demo store), a configuration that was demonstrated
  with the same preset and expert settings replays the stored plan instead of re-optimising (the
  optimiser is deterministic, so this is the same plan).
- ``scripted``: the press-and-roll warm start (:func:`doughlab.tasks.scripted_actions`), open loop.
- ``noop``: zero actions (scores ≈ 0).
- ``oracle``: a test agent whose final-state hook replaces the final dough by the target particles, so its
  score through the common scoring path must be exactly 1.

Agents are built in the worker process from a picklable :class:`AgentSpec` and cached there.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from doughlab.tasks import Preset, TaskConfig, scripted_actions

SPECIAL_AGENTS = ("expert", "scripted", "noop", "oracle")
CHECKPOINT_SUBDIRS = ("policy", "best", "final", "last")
"""Where a run directory's checkpoint is looked for: SAC's final actor (``policy/``; its ``best/`` is chosen on
held-out configurations, monitoring only), BC/IBC's ``best/`` (closed-loop score on validation configurations, or
validation action MSE), then others."""


class AgentError(ValueError):
    """An agent name or checkpoint that cannot be evaluated."""


@dataclass(frozen=True)
class AgentSpec:
    """A picklable description of an agent.

    kind: ``checkpoint`` or one of :data:`SPECIAL_AGENTS`; path: the checkpoint directory (resolved);
    expert: expert settings (dict of :class:`doughlab.expert.ExpertSettings` fields; None = the preset's);
    plan_cache: demo store whose stored plans the expert may replay; label: display name; overrides: a
    checkpoint's config fields replaced when it is loaded (``load_policy(..., overrides=)``, e.g. a sampler's
    ``{"samples": 16}``); execution: how its runner executes the chunks
    (:class:`doughlab.policies.runner.Execution` fields, e.g. ``{"ensemble": 0.01}``; None: the setting's).
    """

    kind: str
    path: str | None = None
    expert: dict | None = None
    plan_cache: str | None = None
    label: str = ""
    overrides: dict | None = None
    execution: dict | None = None

    @property
    def closed_loop(self) -> bool:
        return self.kind == "checkpoint"

    def fingerprint(self) -> dict[str, Any]:
        """What an evaluation's results depend on (checked when an evaluation is resumed)."""
        d: dict[str, Any] = {"kind": self.kind}
        if self.kind == "checkpoint":
            d["weights_sha256"] = _file_sha256(Path(self.path) / "model.safetensors")
            if self.overrides:
                d["overrides"] = self.overrides
            if self.execution:
                d["execution"] = self.execution
        if self.kind == "expert":
            d["expert"] = self.expert
        return d


def _file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()[:16]


def resolve_checkpoint(path: str | Path) -> Path:
    """The policy checkpoint directory at ``path`` (itself, or its ``policy/``, ``best/``, ``final/``, ``last/``
    sub-directory, first found); raises :class:`AgentError` naming what is missing."""
    p = Path(path)
    if not p.exists():
        raise AgentError(f"policy {str(path)!r} is neither a checkpoint directory nor one of {list(SPECIAL_AGENTS)}")
    if (p / "config.json").is_file() and (p / "model.safetensors").is_file():
        return p
    for sub in CHECKPOINT_SUBDIRS:
        q = p / sub
        if (q / "config.json").is_file() and (q / "model.safetensors").is_file():
            return q
    raise AgentError(f"{p} holds no policy checkpoint (config.json + model.safetensors, itself or in "
                     f"{'/, '.join(CHECKPOINT_SUBDIRS)}/)")


def agent_spec(policy: str | Path, expert_settings: Any = None, plan_cache: str | Path | None = None,
               label: str | None = None, overrides: dict | None = None,
               execution: dict | None = None) -> AgentSpec:
    """An :class:`AgentSpec` from a special name or a checkpoint path (``overrides``, ``execution``: checkpoints
    only; both checked against the checkpoint before anything runs)."""
    name = str(policy)
    if overrides and name in SPECIAL_AGENTS:
        raise AgentError(f"policy overrides {overrides} apply to a checkpoint, not to {name!r}")
    if execution and name in SPECIAL_AGENTS:
        raise AgentError(f"an execution {execution} applies to a checkpoint, not to {name!r}")
    if name in SPECIAL_AGENTS:
        exp = None
        if name == "expert" and expert_settings is not None:
            exp = asdict(expert_settings) if not isinstance(expert_settings, dict) else dict(expert_settings)
        return AgentSpec(kind=name, expert=exp, plan_cache=str(plan_cache) if plan_cache and name == "expert"
                         else None, label=label or name)
    ckpt = resolve_checkpoint(name)
    run = _execution(execution)
    if overrides or not run.is_default:
        from doughlab.policies import ExecutionError, load_policy

        # refuse a bad key or value, or a chunk the execution cannot run, before anything is written
        try:
            run.check(load_policy(ckpt, overrides=overrides).setting)
        except ExecutionError as e:
            raise AgentError(f"{ckpt}: {e}") from None
    suffix = "".join(f" [{k}={v}]" for k, v in {**(overrides or {}), **run.to_dict()}.items())
    return AgentSpec(kind="checkpoint", path=str(ckpt.resolve()), label=label or _checkpoint_kind(ckpt) + suffix,
                     overrides=dict(overrides) if overrides else None, execution=run.to_dict() or None)


def _execution(execution: dict | None):
    """The runner's :class:`~doughlab.policies.runner.Execution` of an ``execution`` dict (None: the default);
    a bad field or value is an :class:`AgentError`."""
    from doughlab.policies.runner import Execution, ExecutionError

    try:
        return Execution(**(execution or {}))
    except TypeError as e:
        raise AgentError(f"bad execution {execution}: {e}") from None
    except ExecutionError as e:
        raise AgentError(str(e)) from None


def _checkpoint_kind(ckpt: Path) -> str:
    try:
        return str(json.loads((ckpt / "config.json").read_text()).get("kind", "policy"))
    except (OSError, json.JSONDecodeError):
        return "policy"


# ----------------------------------------------------------------------------------------------------
# agents (worker side)
# ----------------------------------------------------------------------------------------------------
class Agent:
    """Base: ``reset(config, preset, seed)`` before an episode, ``act(obs) -> (3,)`` each step,
    ``final_hook(final, config, preset)`` may replace the final particles before scoring."""

    closed_loop = False
    info: dict[str, Any]

    def prepare(self, preset: Preset) -> None:
        """One-off set-up before the first episode at ``preset`` (not counted as inference time)."""

    def reset(self, config: TaskConfig, preset: Preset, seed: int) -> None:
        self.info = {}

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        raise NotImplementedError

    def final_hook(self, final: np.ndarray, config: TaskConfig, preset: Preset) -> np.ndarray:
        return final


class PlanAgent(Agent):
    """Open loop: plays the (T,3) plan made by :meth:`plan` at reset."""

    def plan(self, config: TaskConfig, preset: Preset) -> np.ndarray:
        raise NotImplementedError

    def reset(self, config: TaskConfig, preset: Preset, seed: int) -> None:
        super().reset(config, preset, seed)
        self._plan = np.asarray(self.plan(config, preset), dtype=np.float64)
        if self._plan.shape != (preset.horizon, 3):
            raise AgentError(f"plan of shape {self._plan.shape}, expected ({preset.horizon}, 3)")
        self._t = 0

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        a = self._plan[self._t]
        self._t += 1
        return a


class NoopAgent(PlanAgent):
    def plan(self, config: TaskConfig, preset: Preset) -> np.ndarray:
        return np.zeros((preset.horizon, 3))


class OracleAgent(NoopAgent):
    """Plays no-ops, then sets the final dough state to the target particles (test of the scoring path)."""

    def final_hook(self, final: np.ndarray, config: TaskConfig, preset: Preset) -> np.ndarray:
        from doughlab.evaluation.scoring import target_cloud

        return target_cloud(config, preset).astype(np.float32)


class ScriptedAgent(PlanAgent):
    def plan(self, config: TaskConfig, preset: Preset) -> np.ndarray:
        return scripted_actions(config, preset)


def config_key(config: TaskConfig | dict) -> str:
    """Canonical JSON of a configuration's defining fields (name and extras left out)."""
    d = config.to_dict() if isinstance(config, TaskConfig) else dict(config)
    d = {k: v for k, v in d.items() if k not in ("extras", "name")}
    return json.dumps(d, sort_keys=True)


def load_plan_cache(store_path: str | Path, preset: str, settings: dict) -> dict[str, np.ndarray]:
    """Stored expert plans of a demo store made with ``preset`` and the same expert settings (every field:
    iterations, lr, init, selection, ...): ``{config_key: actions (T,3)}``. A relabelled episode (``doughlab demos
    relabel``: a policy's first steps, then the expert's re-plan) is not an expert plan and is skipped."""
    from doughlab.data import DemoStore

    out: dict[str, np.ndarray] = {}
    want = json.loads(json.dumps(settings, sort_keys=True))
    with DemoStore(store_path, mode="r") as store:
        for i in range(store.n_episodes):
            meta = store.meta(i)
            if meta.get("preset") != preset or meta.get("settings") != want or "config" not in meta \
                    or "relabel" in meta:
                continue
            key = config_key(meta["config"])
            if key not in out:
                b0, b1 = store.episode_range(i)
                out[key] = np.asarray(store.read_steps("action", b0, b1), dtype=np.float32)
    return out


class ExpertAgent(PlanAgent):
    """Trajectory optimisation per configuration (or its cached plan), replayed open loop."""

    def __init__(self, spec: AgentSpec):
        self.spec = spec
        self._cache: dict[str, np.ndarray] | None = None

    def _settings(self, preset: Preset):
        from doughlab.expert import ExpertSettings, expert_settings

        return ExpertSettings(**self.spec.expert) if self.spec.expert else expert_settings(preset)

    def prepare(self, preset: Preset) -> None:
        if self.spec.plan_cache and self._cache is None:
            self._cache = load_plan_cache(self.spec.plan_cache, preset.name, asdict(self._settings(preset)))

    def plan(self, config: TaskConfig, preset: Preset) -> np.ndarray:
        from doughlab.expert import optimize_actions

        settings = self._settings(preset)
        self.prepare(preset)
        cached = (self._cache or {}).get(config_key(config))
        if cached is not None:
            self.info.update(plan_source="demos")
            return cached
        t0 = time.perf_counter()
        result = optimize_actions(config, preset, settings, final_score=False)
        self.info.update(plan_source="optimized", optimize_seconds=time.perf_counter() - t0,
                         best_loss=result.best_loss)
        return result.actions


class PolicyAgent(Agent):
    """A trained policy, closed loop through :class:`doughlab.policies.runner.PolicyRunner`: it keeps the
    policy's frame history and previous actions and re-plans every ``setting.execute`` steps (every step for
    a single-frame policy: ``predict({k: v[None]})[0]``); inference seeded per episode."""

    closed_loop = True

    def __init__(self, spec: AgentSpec):
        import torch

        from doughlab.policies import load_policy
        from doughlab.policies.runner import PolicyRunner

        kind = _checkpoint_kind(Path(spec.path))
        self.policy = load_policy(spec.path, map_location="cpu", overrides=spec.overrides)
        self.policy.eval()
        self._torch = torch
        self.execution = _execution(spec.execution)
        self.runner = PolicyRunner(self.policy, execution=self.execution)
        self.kind = kind

    def reset(self, config: TaskConfig, preset: Preset, seed: int) -> None:
        super().reset(config, preset, seed)
        self.runner.reset(self._torch.Generator().manual_seed(int(seed)))
        self.info.update(setting=self.policy.setting.name)
        if not self.execution.is_default:
            self.info.update(execution=self.execution.to_dict())

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        a = np.asarray(self.runner.act(obs), dtype=np.float64).reshape(-1)
        if a.shape != (3,):
            raise AgentError(f"policy {self.kind} returned an action of shape {a.shape}, expected (3,)")
        self.info["replans"] = self.runner.replans
        return a


@dataclass
class _AgentCache:
    agents: dict[str, Agent] = field(default_factory=dict)


_CACHE = _AgentCache()


def build_agent(spec: AgentSpec) -> Agent:
    """The agent of ``spec`` (cached per process: a worker loads each checkpoint once)."""
    key = json.dumps(asdict(spec), sort_keys=True)
    agent = _CACHE.agents.get(key)
    if agent is None:
        if spec.kind == "checkpoint":
            agent = PolicyAgent(spec)
        elif spec.kind == "expert":
            agent = ExpertAgent(spec)
        elif spec.kind == "scripted":
            agent = ScriptedAgent()
        elif spec.kind == "noop":
            agent = NoopAgent()
        elif spec.kind == "oracle":
            agent = OracleAgent()
        else:
            raise AgentError(f"unknown agent kind {spec.kind!r}")
        _CACHE.agents[key] = agent
    return agent
