"""SAC hyper-parameters per preset (PlasticineLab's SAC, DESIGN §8) and each preset's step budget.

PL: γ 0.99, Adam lr 3e-4, actor/critic MLP 256×256, τ 0.005, batch 256, 2,500 uniform warm-up steps,
automatic entropy tuning. The paper trains 1M environment steps (``paper``). On the CPU presets the
point-cloud encoder dominates every gradient step (each SAC update runs the encoder 5 times on a batch),
so ``quick`` and ``tiny`` use the ``tiny`` PointNet++ widths, subsampled clouds, a smaller batch and
fewer updates per environment step, and budgets sized to the time targets (``sac_budget``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from doughlab.policies.encoders import EncoderConfig
from doughlab.policies.presets import encoder_config
from doughlab.tasks.env import REWARDS

PRESETS = ("tiny", "quick", "paper")
ENCODERS = ("pointnet2", "pointnet")
VEC_ENVS = ("batched", "subproc", "dummy")

# environment steps of one training run (all parallel envs together)
BUDGETS = {"tiny": 500, "quick": 5000, "paper": 1_000_000}


def sac_budget(preset: str) -> int:
    """Default number of environment steps of SAC training at ``preset``.

    ``tiny``: seconds (CI); ``quick``: ≤ 20 minutes on 2 CPU cores (measured: README, "SAC baseline");
    ``paper``: the paper's 1M steps.
    """
    _check_preset(preset)
    return BUDGETS[preset]


@dataclass
class SACConfig:
    """Everything a SAC run depends on (written to ``config.json`` of the run; resume checks it).

    steps: environment steps in total (over all parallel envs); n_envs: parallel training envs
    (``vec_env``: ``batched`` = all in one batched simulator, split over ``env_processes`` worker processes when
    > 1 (one core each; 1 = in the training process), ``subproc`` = one process each, ``dummy`` = one
    simulator each in this process); encoder: the point-cloud
    encoder of actor and critic (each their own copy unless ``share_features_extractor``);
    obs_points/obs_goal: clouds are subsampled to this many points before encoding and storage
    (0 = keep the env's); updates_per_step: gradient steps per environment step (0.5 with 2 envs = one
    update per vectorised step); buffer_size: transitions kept; buffer_dtype: storage of the clouds
    (``float32`` or ``float16``: half the memory, 1e-3 relative rounding); eval_every/ckpt_every:
    environment steps between held-out evaluations / checkpoints; eval_configs: how many of the 10
    held-out configurations each evaluation runs (0 = all); torch_threads: per process; device: of the
    networks (``auto``: CUDA if present); env_device: of each env's simulator; reward: the training envs'
    reward, ``step`` (L(t−1) − L(t)) or PlasticineLab's ``pl`` (L(0) − L(t); :mod:`doughlab.tasks.env`).
    """

    preset: str = "quick"
    steps: int = BUDGETS["quick"]
    seed: int = 0
    n_envs: int = 2
    vec_env: str = "batched"
    env_processes: int = 1
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    obs_points: int = 0
    obs_goal: int = 0
    net_arch: tuple[int, ...] = (256, 256)
    share_features_extractor: bool = False
    gamma: float = 0.99
    learning_rate: float = 3e-4
    tau: float = 0.005
    batch_size: int = 256
    learning_starts: int = 2500
    updates_per_step: float = 1.0
    ent_coef: str = "auto"
    buffer_size: int = 1_000_000
    buffer_dtype: str = "float32"
    save_replay_buffer: bool = True
    eval_every: int = 50_000
    eval_configs: int = 0
    ckpt_every: int = 50_000
    keep_checkpoints: int = 2
    torch_threads: int = 1
    device: str = "cpu"
    env_device: str = "cpu"
    reward: str = "step"

    def validate(self) -> SACConfig:
        """Raise ValueError naming the first bad field."""
        _check_preset(self.preset)
        checks = [
            ("steps", self.steps >= 1, "must be ≥ 1"),
            ("n_envs", self.n_envs >= 1, "must be ≥ 1"),
            ("vec_env", self.vec_env in VEC_ENVS, f"must be one of {list(VEC_ENVS)}"),
            ("env_processes", 1 <= self.env_processes <= self.n_envs, f"must be in [1, n_envs = {self.n_envs}]"),
            ("env_processes", self.env_processes == 1 or self.vec_env == "batched",
             "> 1 splits a batched simulator: needs vec_env 'batched'"),
            ("encoder.kind", self.encoder.kind in ENCODERS, f"must be one of {list(ENCODERS)}"),
            ("obs_points", self.obs_points >= 0, "must be ≥ 0 (0 = the env's)"),
            ("obs_goal", self.obs_goal >= 0, "must be ≥ 0 (0 = the env's)"),
            ("net_arch", len(self.net_arch) >= 1 and all(w >= 1 for w in self.net_arch), "needs positive widths"),
            ("gamma", 0.0 < self.gamma <= 1.0, "must be in (0, 1]"),
            ("learning_rate", self.learning_rate > 0, "must be > 0"),
            ("tau", 0.0 < self.tau <= 1.0, "must be in (0, 1]"),
            ("batch_size", self.batch_size >= 1, "must be ≥ 1"),
            ("learning_starts", self.learning_starts >= 0, "must be ≥ 0"),
            ("updates_per_step", self.updates_per_step > 0, "must be > 0"),
            ("buffer_size", self.buffer_size >= self.batch_size,
             f"must be ≥ batch_size ({self.batch_size}) to sample a batch"),
            ("buffer_dtype", self.buffer_dtype in ("float32", "float16"), "must be 'float32' or 'float16'"),
            ("eval_every", self.eval_every >= 0, "must be ≥ 0 (0 = only at the end)"),
            ("eval_configs", self.eval_configs >= 0, "must be ≥ 0 (0 = all held-out configurations)"),
            ("ckpt_every", self.ckpt_every >= 0, "must be ≥ 0 (0 = only at the end)"),
            ("keep_checkpoints", self.keep_checkpoints >= 1, "must be ≥ 1"),
            ("torch_threads", self.torch_threads >= 1, "must be ≥ 1"),
            ("reward", self.reward in REWARDS, f"must be one of {list(REWARDS)}"),
        ]
        for name, ok, why in checks:
            if not ok:
                raise ValueError(f"SACConfig.{name} = {_get(self, name)!r}: {why}")
        try:
            float(self.ent_coef)
        except ValueError:
            if not self.ent_coef.startswith("auto"):
                raise ValueError(f"SACConfig.ent_coef = {self.ent_coef!r}: a number, 'auto' or 'auto_<init>'") from None
        return self

    # -- derived ---------------------------------------------------------------------------------------
    def train_schedule(self) -> tuple[int, int]:
        """SB3's ``(train_freq, gradient_steps)`` giving ``updates_per_step`` with ``n_envs`` envs.

        SB3 counts ``train_freq`` in vectorised steps (``n_envs`` transitions each).
        """
        per_vec_step = self.updates_per_step * self.n_envs
        if per_vec_step >= 1:
            return 1, max(1, round(per_vec_step))
        return max(1, round(1 / per_vec_step)), 1

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @staticmethod
    def from_dict(d: dict[str, Any]) -> SACConfig:
        from doughlab.policies.base import config_from_dict

        return config_from_dict(SACConfig, d)


def sac_encoder_config(preset: str, kind: str = "pointnet2") -> EncoderConfig:
    """The point-cloud encoder of SAC at ``preset``: the policies' own preset encoder at ``paper``, the
    ``tiny`` widths with a 256-d state on ``quick`` (the policies' quick encoder takes ~8 s for one
    forward + backward pass on a batch of 256 here, and a SAC update makes five passes)."""
    _check_preset(preset)
    if kind not in ENCODERS:
        raise ValueError(f"unknown encoder {kind!r}; choose one of {list(ENCODERS)}")
    if preset == "paper":
        return encoder_config("paper", kind)
    enc = encoder_config("tiny", kind)
    return dataclasses.replace(enc, feature_dim=256) if preset == "quick" else enc


def sac_config(preset: str = "quick", encoder: str = "pointnet2", **overrides: Any) -> SACConfig:
    """The default :class:`SACConfig` of ``preset`` with top-level fields replaced by ``overrides``.

    ``tiny``: 1 env in-process, clouds subsampled to 64 + 64 points, batch 64, lr 1e-3, 200 warm-up
    steps, 0.5 updates per step, initial entropy coefficient 0.1, budget 500 steps; ``quick``: 2
    scenes of one batched simulator, clouds subsampled to 256 + 256 points, batch 64, 0.5 updates per step, 500 warm-up
    steps, initial entropy coefficient 0.1, budget 5,000 steps; ``paper``: PL's values (batch 256, 2,500
    warm-up, 1 update per step, SB3's automatic entropy from 1.0), 8 batched scenes, 1M steps, a 1M-transition
    buffer stored as float16 (18.5 GB). Every preset trains on all 125 training configurations.
    ``env_processes`` > 1 implies ``vec_env="batched"`` unless ``vec_env`` is given.
    """
    _check_preset(preset)
    base: dict[str, Any] = {"preset": preset, "steps": sac_budget(preset),
                            "encoder": sac_encoder_config(preset, encoder)}
    if preset == "tiny":
        base.update(n_envs=1, vec_env="dummy", obs_points=64, obs_goal=64, batch_size=64, learning_starts=200,
                    updates_per_step=0.5, buffer_size=10_000, eval_every=0, eval_configs=2, ckpt_every=250,
                    learning_rate=1e-3, ent_coef="auto_0.1")
    elif preset == "quick":
        base.update(n_envs=2, vec_env="batched", obs_points=256, obs_goal=256, batch_size=64,
                    learning_starts=500, updates_per_step=0.5, buffer_size=100_000, eval_every=2500,
                    ckpt_every=1000, ent_coef="auto_0.1")
    else:
        base.update(n_envs=8, vec_env="batched", batch_size=256, learning_starts=2500, updates_per_step=1.0,
                    buffer_size=1_000_000, buffer_dtype="float16", eval_every=50_000, ckpt_every=50_000,
                    device="auto")
    unknown = set(overrides) - {f.name for f in dataclasses.fields(SACConfig)}
    if unknown:
        raise ValueError(f"unknown SAC settings {sorted(unknown)}")
    base.update({k: v for k, v in overrides.items() if v is not None})
    if base.get("env_processes", 1) > 1 and overrides.get("vec_env") is None:
        base["vec_env"] = "batched"  # split over processes means one batched simulator per process
    return SACConfig(**base).validate()


def _get(obj: Any, dotted: str) -> Any:
    for part in dotted.split("."):
        obj = getattr(obj, part)
    return obj


def _check_preset(preset: str) -> None:
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {list(PRESETS)}")


def fmt_bytes(n: float) -> str:
    """Human-readable size: 1.5 KB, 23.4 MB, 2.50 GB."""
    if n < 1e3:
        return f"{n:.0f} B"
    exp = min(int(math.log10(n) // 3), 4)
    return f"{n / 10 ** (3 * exp):.{2 if exp >= 3 else 1}f} {['B', 'KB', 'MB', 'GB', 'TB'][exp]}"
