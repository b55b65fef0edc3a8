"""The sizes of a reproduction run: :class:`ReproduceSettings`, one per preset (:data:`REPRODUCE_PRESETS`), and
their conversion from the command line's ``--set key=value`` strings."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, fields
from typing import Any

from doughlab.errors import DoughlabError, UnknownNameError
from doughlab.evaluation.methods import REGISTRY
from doughlab.io import json_roundtrip
from doughlab.policies.precision import PRECISIONS
from doughlab.policies.setting import DEFAULT_SETTING, SETTINGS, parse_setting
from doughlab.tasks.presets import PRESET_NAMES, get_preset

EXECUTION_FIELDS = ("workers", "demo_batch", "eval_batch")
"""Fields a rerun into the same directory may change (they change how the work is run, not the protocol:
``eval_batch`` changes only the inference random stream of stochastic samplers and float rounding,
:mod:`doughlab.evaluation.episodes`)."""


EVAL_CHECKPOINTS = ("best", "last")


class SettingsError(DoughlabError, ValueError):
    """A reproduce setting has a bad value or an unknown name."""


@dataclass(frozen=True)
class ReproduceSettings:
    """Sizes of one reproduction run.

    demo_episodes: expert demonstrations (uniform over the 125 training configurations);
    expert_iterations / expert_lr / expert_emd_weight / expert_softness / expert_reset_at_bounds: trajectory-
    optimisation overrides (None: the preset's :func:`doughlab.expert.expert_settings`); train_steps, batch_size,
    val_fraction: imitation training (gradient steps; ``val_fraction`` of the demonstrated *configurations* is held
    out of training);
    train_epochs > 0: the budget in passes over the training set instead of ``train_steps``;
    plateau_patience > 0: stop after that many validations without improvement; val_rollouts: validation
    configurations rolled out closed loop to choose the checkpoint by normalized EMD (0: by action MSE);
    train_precision: every learner's training steps in ``float32`` or under bfloat16 autocast (``bfloat16``;
    :attr:`doughlab.policies.TrainConfig.precision`); train_obs_noise: std of the N(0, σ) jitter of every cloud point
    in each training batch (simulator length units; :attr:`doughlab.policies.TrainConfig.obs_noise_std`; 0: off);
    train_lr: every learner's peak AdamW learning rate (None: :attr:`doughlab.policies.TrainConfig.lr`, 1e-3; the
    same cosine schedule and warm-up);
    setting: the learners' observation/action setting (a name of :data:`doughlab.policies.setting.SETTINGS`,
    optionally with field overrides, ``history:frame=tool``; :func:`doughlab.policies.setting.parse_setting`; every
    learner also runs in the paper's ``single-frame`` as the rows ``<method>@single-frame``);
    demo_batch: demonstrations optimised together in one batched simulation (a GPU's setting; on a CPU it
    changes nothing measurable); sac_steps: SAC environment steps (None: :func:`doughlab.rl.sac_budget`);
    heldout_configs: held-out
    configurations evaluated (10 = all); train_configs: training configurations evaluated (a spread over
    radius × distance preferring demonstrated ones, :mod:`doughlab.evaluation.subsets`; 125 = all);
    expert_train: ``all`` evaluates the expert on every chosen training configuration (optimising the
    undemonstrated ones), ``demonstrated`` only on those with a demonstration (their stored plans are
    replayed: free; used at ``quick``, where one optimisation costs ~2 CPU-minutes);
    videos: held-out configurations recorded per method (seed 0); contact_configs: columns of the contact
    sheet; workers: parallel processes for demos, training and evaluation; eval_batch: a trained policy's
    evaluation episodes stepped together in one batched simulator (1: one at a time); methods: what to run
    (names of :data:`doughlab.evaluation.methods.REGISTRY`); eval_checkpoint: which checkpoint of an imitation
    learner is evaluated, ``best`` (chosen by the validation score) or ``last`` (the weights at the end of
    training: the budget's end or the plateau stop), the ablation that asks what the checkpoint choice is worth;
    policy_set: policy config overrides, each ``KIND:key=value`` (``diffusion:noise_draws=8``; a dotted key for a
    nested config, ``ibc-dfo:dfo.n_samples=4096``; the value as JSON, without commas), applied to every row of that
    policy kind in both settings (the ablation of one hyper-parameter; :func:`doughlab.policies.base.override_config`);
    eval_policy_set: the same kind of entries applied only when the evaluation loads a checkpoint (an inference
    budget, ``ibc-dfo:dfo.n_samples=16384``: the trained weights evaluated another way; point a second ``OUT`` at the
    first one's ``demos/`` and ``train/``, as for ``eval_checkpoint``); eval_execute / eval_ensemble: how every
    chunked learner (H > 1; rows with H = 1 run as trained) executes its chunks at evaluation — K actions before
    re-planning, or ACT's temporal ensembling with coefficient m (:class:`doughlab.policies.runner.Execution`;
    None: the setting's K); eval_precision: every checkpoint's queries at evaluation in ``float32`` or under
    bfloat16 autocast (``Execution.precision``; the validation rollouts that choose the checkpoint stay float32).
    """

    preset: str
    demo_episodes: int
    train_steps: int
    batch_size: int = 100
    val_fraction: float = 0.1
    train_epochs: float = 0.0
    plateau_patience: int = 0
    val_rollouts: int = 4
    train_precision: str = "float32"
    train_obs_noise: float = 0.0
    train_lr: float | None = None
    setting: str = DEFAULT_SETTING
    expert_iterations: int | None = None
    expert_lr: float | None = None
    expert_emd_weight: float | None = None
    expert_softness: float | None = None
    expert_reset_at_bounds: bool = False
    demo_batch: int = 1
    sac_steps: int | None = None
    heldout_configs: int = 10
    train_configs: int = 25
    expert_train: str = "all"
    videos: int = 3
    contact_configs: int = 4
    workers: int = 2
    eval_batch: int = 5
    encoder: str = "pointnet2"
    methods: tuple[str, ...] = tuple(REGISTRY)
    eval_checkpoint: str = "best"
    policy_set: tuple[str, ...] = ()
    eval_policy_set: tuple[str, ...] = ()
    eval_execute: int | None = None
    eval_ensemble: float | None = None
    eval_precision: str = "float32"

    def validate(self) -> ReproduceSettings:
        get_preset(self.preset)
        checks = [("demo_episodes", self.demo_episodes >= 2, "must be ≥ 2"),
                  ("train_steps", self.train_steps >= 1, "must be ≥ 1"),
                  ("train_epochs", self.train_epochs >= 0, "must be ≥ 0"),
                  ("plateau_patience", self.plateau_patience >= 0, "must be ≥ 0"),
                  ("val_rollouts", self.val_rollouts >= 0, "must be ≥ 0"),
                  ("train_precision", self.train_precision in PRECISIONS, f"must be one of {list(PRECISIONS)}"),
                  ("train_obs_noise", self.train_obs_noise is not None and _none_or_finite(self.train_obs_noise, 0.0),
                   "must be a finite number ≥ 0"),
                  ("train_lr", _none_or_finite(self.train_lr, 0.0, strict=True), "must be a finite number > 0"),
                  ("eval_precision", self.eval_precision in PRECISIONS, f"must be one of {list(PRECISIONS)}"),
                  ("demo_batch", self.demo_batch >= 1, "must be ≥ 1"),
                  ("setting", _parses_as_setting(self.setting),
                   f"must be one of {sorted(SETTINGS)}, optionally with overrides (NAME:field=value,...)"),
                  ("batch_size", self.batch_size >= 1, "must be ≥ 1"),
                  ("val_fraction", 0.0 <= self.val_fraction < 1.0, "must be in [0, 1)"),
                  ("heldout_configs", 1 <= self.heldout_configs, "must be ≥ 1"),
                  ("train_configs", 1 <= self.train_configs, "must be ≥ 1"),
                  ("expert_train", self.expert_train in ("all", "demonstrated"), "must be 'all' or 'demonstrated'"),
                  ("videos", self.videos >= 0, "must be ≥ 0"),
                  ("contact_configs", self.contact_configs >= 0, "must be ≥ 0"),
                  ("workers", self.workers >= 1, "must be ≥ 1"),
                  ("eval_batch", self.eval_batch >= 1, "must be ≥ 1"),
                  ("sac_steps", self.sac_steps is None or self.sac_steps >= 1, "must be ≥ 1"),
                  ("expert_iterations", self.expert_iterations is None or self.expert_iterations >= 0, "must be ≥ 0"),
                  ("expert_lr", _none_or_finite(self.expert_lr, 0.0, strict=True), "must be a finite number > 0"),
                  ("expert_emd_weight", _none_or_finite(self.expert_emd_weight, 0.0), "must be a finite number ≥ 0"),
                  ("expert_softness", _none_or_finite(self.expert_softness, 0.0), "must be a finite number ≥ 0"),
                  ("expert_reset_at_bounds", isinstance(self.expert_reset_at_bounds, bool), "must be true or false"),
                  ("eval_checkpoint", self.eval_checkpoint in EVAL_CHECKPOINTS, f"must be one of {EVAL_CHECKPOINTS}"),
                  ("methods", bool(self.methods) and all(m in REGISTRY for m in self.methods),
                   f"must be a non-empty subset of {list(REGISTRY)}")]
        try:
            self.execution()
        except ValueError as e:
            raise SettingsError(f"reproduce settings eval_execute / eval_ensemble: {e}") from None
        for name, ok, why in checks:
            if not ok:
                raise SettingsError(f"reproduce setting {name} = {getattr(self, name)!r}: {why}")
        for name in ("policy_set", "eval_policy_set"):
            if getattr(self, name):
                self.policy_overrides(name)
        return self

    def execution(self) -> dict[str, Any] | None:
        """``eval_execute`` / ``eval_ensemble`` as an :class:`~doughlab.policies.runner.Execution` dict (None: the
        settings' own); raises :class:`~doughlab.policies.runner.ExecutionError` for a bad pair."""
        from doughlab.policies.runner import Execution

        return Execution(execute=self.eval_execute, ensemble=self.eval_ensemble).to_dict() or None

    def policy_overrides(self, name: str = "policy_set") -> dict[str, dict[str, Any]]:
        """``policy_set`` (or ``eval_policy_set``: ``name``) as ``{kind: {key: value}}``, each checked against that
        kind's config at this preset (:class:`SettingsError` naming the entry: a malformed one, an unknown kind or
        field, a rejected value)."""
        from doughlab.errors import DoughlabError
        from doughlab.policies.base import override_config
        from doughlab.policies.overrides import parse_overrides, setting_keys
        from doughlab.policies.presets import KINDS, default_config

        out: dict[str, dict[str, Any]] = {}
        for entry in getattr(self, name):
            kind, sep, item = entry.partition(":")
            try:
                if not sep or kind not in KINDS:
                    raise SettingsError(f"an entry is KIND:key=value with KIND one of {list(KINDS)}")
                change = parse_overrides([item])
                if setting_keys(change):
                    raise SettingsError(f"the setting is the reproduce setting `setting`, not a {name} key")
                override_config(default_config(kind, self.preset, self.encoder), change, kind)
            except (DoughlabError, ValueError) as e:
                raise SettingsError(f"reproduce setting {name} entry {entry!r}: {e}") from None
            out.setdefault(kind, {}).update(change)
        return out

    def expert_settings(self):
        """The expert's :class:`doughlab.expert.ExpertSettings` at this preset with the overrides."""
        from doughlab.expert import expert_settings

        return expert_settings(self.preset, iterations=self.expert_iterations, lr=self.expert_lr,
                               emd_weight=self.expert_emd_weight, softness=self.expert_softness,
                               reset_at_bounds=self.expert_reset_at_bounds)

    def sac_budget(self) -> int:
        """SAC environment steps: ``sac_steps`` or the preset's :func:`doughlab.rl.sac_budget`."""
        from doughlab.rl import sac_budget

        return int(self.sac_steps) if self.sac_steps else sac_budget(self.preset)

    def with_overrides(self, overrides: dict[str, Any] | None) -> ReproduceSettings:
        """A copy with fields replaced; string values (from the CLI) are converted to the field's type."""
        if not overrides:
            return self
        known = {f.name: f for f in fields(self)}
        changes = {}
        for key, value in overrides.items():
            if key not in known:
                raise SettingsError(f"unknown reproduce setting {key!r}; known: {sorted(known)}")
            changes[key] = convert(key, value, getattr(self, key))
        return dataclasses.replace(self, **changes).validate()


def _none_or_finite(value: float | None, low: float, strict: bool = False) -> bool:
    """True for None or a finite number ≥ ``low`` (> ``low`` with ``strict``)."""
    return value is None or (math.isfinite(value) and (value > low if strict else value >= low))


def convert(key: str, value: Any, current: Any) -> Any:
    """``value`` (a CLI string, or already typed) as the type of the setting ``key`` (now ``current``)."""
    if not isinstance(value, str):
        return tuple(value) if isinstance(current, tuple) else value
    text = value.strip()
    if isinstance(current, tuple):
        return tuple(v.strip() for v in text.split(",") if v.strip())
    if text.lower() in ("none", "null", ""):
        return None
    if isinstance(current, bool):
        if text.lower() not in ("1", "true", "yes", "0", "false", "no"):
            raise SettingsError(f"reproduce setting {key}: cannot read {value!r} as true or false")
        return text.lower() in ("1", "true", "yes")
    try:
        kind = _number_type(key, current)
        if kind is not None:
            return kind(text)
    except ValueError:
        raise SettingsError(f"reproduce setting {key}: cannot read {value!r} as a number") from None
    return text


def _number_type(key: str, current: Any) -> type | None:
    """``int`` or ``float`` for a numeric setting: from its annotation (also where the value is None, e.g.
    ``expert_lr: float | None``), else from its current value; None for the others."""
    hint = _HINTS.get(key, "")
    if hint.startswith(("int", "float")):
        return int if hint.startswith("int") else float
    return type(current) if isinstance(current, int | float) else None


_HINTS = {f.name: str(f.type) for f in fields(ReproduceSettings)}
"""Each setting's annotation as written (``from __future__ import annotations`` keeps them as strings)."""


REPRODUCE_PRESETS: dict[str, ReproduceSettings] = {
    # CI: a few minutes on 2 cores (tests shrink it further with overrides).
    "tiny": ReproduceSettings(preset="tiny", demo_episodes=8, train_steps=200, batch_size=50, heldout_configs=10,
                              train_configs=10, videos=2, contact_configs=4),
    # the CPU default (issue: the learners learn): the paper's 150 demonstrations, every training configuration
    # once and 25 again (with other sampling seeds), 24 epochs with closed-loop checkpoint choice and a plateau
    # stop — 4× the first study's 6, which left IBC-Langevin untrained and gained BC nothing (README "Training
    # budget"); the 20-iteration expert's demonstrations 5 at a time in one batched simulation (docs/quick-1217 was
    # made so); hours on 2 cores, resumable.
    "quick": ReproduceSettings(preset="quick", demo_episodes=150, demo_batch=5, train_steps=400, train_epochs=24.0,
                               plateau_patience=4, batch_size=32, sac_steps=2000, val_rollouts=3, heldout_configs=10,
                               train_configs=10, expert_train="demonstrated", videos=3, contact_configs=5),
    # the paper's sizes (150 demonstrations, all configurations): a GPU and many cores.
    "paper": ReproduceSettings(preset="paper", demo_episodes=150, train_steps=20000, batch_size=100,
                               heldout_configs=10, train_configs=125, videos=5, contact_configs=5, workers=8),
}
"""The run sizes of each task preset (:data:`doughlab.tasks.presets.PRESETS`: the same names)."""
if tuple(REPRODUCE_PRESETS) != PRESET_NAMES:
    raise RuntimeError(f"REPRODUCE_PRESETS {list(REPRODUCE_PRESETS)} must cover the task presets {PRESET_NAMES}")


def with_defaults(recorded: dict[str, Any]) -> dict[str, Any]:
    """A run's recorded ``settings.json`` settings with every field it predates at its default (as JSON values):
    a run made before a setting existed ran with that setting's default."""
    defaults = {f.name: f.default for f in fields(ReproduceSettings) if f.default is not dataclasses.MISSING}
    return {**json_roundtrip(defaults), **recorded}


def _parses_as_setting(text: str) -> bool:
    try:
        parse_setting(text)
    except ValueError:  # SettingError is one
        return False
    return True


def reproduce_settings(preset: str, overrides: dict[str, Any] | None = None) -> ReproduceSettings:
    """The :class:`ReproduceSettings` of a preset with overrides."""
    if preset not in REPRODUCE_PRESETS:
        raise UnknownNameError(f"unknown preset {preset!r}; choose one of {sorted(REPRODUCE_PRESETS)}")
    return REPRODUCE_PRESETS[preset].with_overrides(overrides).validate()
