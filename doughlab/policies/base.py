"""The common policy interface, observation specs, normalization and checkpoint I/O.

A policy is an ``nn.Module`` that

- ``predict(obs_batch) -> actions (B, H·A)``: numpy in → numpy out, torch in → torch out; accepts a
  vector batch ``(B, D)`` or a point-cloud window of its setting (``policies.processing``; single-frame:
  ``{"points": (B,N,3), "goal": (B,M,3), "tool": (B,7)}``); an unbatched observation gives an unbatched action.
  ``self.setting`` is the observation/action setting (``policies.setting``), ``self.chunk`` = H the number of
  actions it predicts per call, flattened row-major from ``(H, A)``: ``self.action_dim`` = H·A (what a head
  outputs), ``self.env_action_dim`` = A. The closed-loop ``policies.runner.PolicyRunner`` executes them;
- ``loss(obs, action) -> (loss, metrics)``: the training objective on a raw (unnormalized) batch;
- ``save(dir)`` / :func:`load_policy` ``(dir)``: a checkpoint directory holding ``model.safetensors``
  (weights), ``config.json`` (format, version, kind, observation spec, hyper-parameters) and
  ``normalization.json`` (statistics). Loading a checkpoint of another kind or format version raises
  :class:`CheckpointError`.

Normalization: :class:`doughlab.policies.normalizer.Normalizer`.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import typing
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import Tensor, nn

from doughlab.policies import ema as weight_ema
from doughlab.policies import processing
from doughlab.policies.encoders import GROUP_PREFIX, EncoderConfig, PointCloudEncoder, VectorEncoder
from doughlab.policies.normalizer import Normalizer
from doughlab.policies.overrides import OverrideError, apply_overrides
from doughlab.policies.setting import SETTINGS, Setting, SettingError

CHECKPOINT_FORMAT = "doughlab.policy"
CHECKPOINT_VERSION = 1
POINT_KEYS = ("points", "goal", "tool")

Obs = Tensor | np.ndarray | dict[str, Tensor | np.ndarray]


class CheckpointError(RuntimeError):
    """A checkpoint directory is missing, corrupt, of another kind or of another format version."""


class ObservationError(ValueError):
    """An observation batch does not match the policy's observation spec."""


# ----------------------------------------------------------------------------------------------------
# observation spec
# ----------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ObsSpec:
    """What a policy observes: ``kind="vector"`` with ``dim``, or ``kind="pointcloud"`` with cloud sizes.

    Point-cloud encoders accept any cloud size; ``n_points``/``n_goal`` record what the data had, ``tool_dim``
    the raw width of one frame's tool vector, ``frames`` k and ``prev_actions`` p the window (1 and 0: one frame).
    """

    kind: str
    dim: int = 0
    n_points: int = 0
    n_goal: int = 0
    tool_dim: int = 0
    frames: int = 1
    prev_actions: int = 0

    @staticmethod
    def from_sample(obs: Obs) -> ObsSpec:
        """Spec of one *unbatched* observation (a dataset item's ``obs``): one frame, or a window with a frame
        axis (``points (k,N,3)``, ``tool (k,T)``) and/or previous actions (``prev_action (p,A)``)."""
        if isinstance(obs, dict):
            missing = [k for k in POINT_KEYS if k not in obs]
            if missing:
                raise ObservationError(f"point-cloud observation lacks keys {missing} (has {sorted(obs)})")
            p, g, t = (np.shape(obs[k]) for k in POINT_KEYS)
            prev = np.shape(obs["prev_action"]) if "prev_action" in obs else (0, 0)
            one = len(p) == 2 and p[1] == 3 and len(t) == 1
            window = len(p) == 3 and p[2] == 3 and len(t) == 2 and t[0] == p[0]
            if not (one or window) or len(g) != 2 or g[1] != 3 or len(prev) != 2:
                raise ObservationError(f"point-cloud observation shapes points {p}, goal {g}, tool {t}; "
                                       "expected (N,3), (M,3), (T,) or a window (k,N,3), (M,3), (k,T)")
            frames = 1 if one else p[0]
            return ObsSpec("pointcloud", n_points=p[-2], n_goal=g[0], tool_dim=t[-1], frames=frames,
                           prev_actions=prev[0])
        shape = np.shape(obs)
        if len(shape) != 1:
            raise ObservationError(f"vector observation must have shape (D,), got {shape}")
        return ObsSpec("vector", dim=shape[0])

    def compatible(self, other: ObsSpec) -> bool:
        """Same kind and same input widths (cloud sizes may differ)."""
        if self.kind != other.kind:
            return False
        if self.kind == "vector":
            return self.dim == other.dim
        return (self.tool_dim, self.frames, self.prev_actions) == (other.tool_dim, other.frames, other.prev_actions)

    def describe(self) -> str:
        if self.kind == "vector":
            return f"vector observations of dimension {self.dim}"
        window = f", {self.frames} frames, {self.prev_actions} previous actions" \
            if (self.frames, self.prev_actions) != (1, 0) else ""
        return f"point clouds ({self.n_points} points, {self.n_goal} goal points, tool {self.tool_dim}{window})"


# ----------------------------------------------------------------------------------------------------
# config (de)serialization
# ----------------------------------------------------------------------------------------------------
def config_from_dict(cls: type, data: dict[str, Any]) -> Any:
    """Rebuild a (nested) dataclass from :func:`dataclasses.asdict` output; lists become tuples."""
    hints = typing.get_type_hints(cls)
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - known
    if unknown:
        raise CheckpointError(f"{cls.__name__} has no fields {sorted(unknown)}")
    kwargs = {}
    for name, value in data.items():
        hint = hints[name]
        if dataclasses.is_dataclass(hint):
            value = config_from_dict(hint, value)
        elif isinstance(value, list):
            value = _to_tuple(value)
        kwargs[name] = value
    return cls(**kwargs)


def config_with_overrides(cls: type, data: dict[str, Any], overrides: dict[str, Any] | None, kind: str = "policy",
                          where: str | None = None) -> Any:
    """The config dataclass ``cls`` built from its dict ``data`` with the dotted ``overrides`` set
    (:func:`doughlab.policies.overrides.apply_overrides`). An unknown key, or a value the config rejects on
    construction, raises :class:`OverrideError` with one line, prefixed by ``where`` (default: ``kind``)."""
    if not overrides:
        return config_from_dict(cls, data)
    changed = apply_overrides(data, overrides, cls, kind)
    try:
        return config_from_dict(cls, changed)
    except (TypeError, ValueError) as e:
        raise OverrideError(f"{where or kind}: overrides {overrides} rejected: {e}") from e


def override_config(config: Any, overrides: dict[str, Any] | None, kind: str = "policy") -> Any:
    """A copy of the config dataclass ``config`` with the dotted ``overrides`` set (``{"noise_draws": 8,
    "dfo.n_samples": 4096}``; :func:`config_with_overrides`)."""
    if not overrides:
        return config
    return config_with_overrides(type(config), dataclasses.asdict(config), overrides, kind)


def _to_tuple(value: Any) -> Any:
    return tuple(_to_tuple(v) for v in value) if isinstance(value, list) else value


# ----------------------------------------------------------------------------------------------------
# the policy base class
# ----------------------------------------------------------------------------------------------------
POLICY_REGISTRY: dict[str, type[Policy]] = {}


def register(cls: type[Policy]) -> type[Policy]:
    """Class decorator: make ``cls.kind`` loadable by :func:`load_policy`."""
    POLICY_REGISTRY[cls.kind] = cls
    return cls


class Policy(nn.Module):
    """Base of every policy. Subclasses set ``kind``/``config_cls`` and implement ``loss``/``_act``."""

    kind: ClassVar[str] = ""
    config_cls: ClassVar[type] = object

    def __init__(self, spec: ObsSpec, action_dim: int, normalizer: Normalizer, config: Any):
        super().__init__()
        if normalizer.kind != spec.kind:
            raise ValueError(f"normalizer is for {normalizer.kind} observations but the spec is {spec.kind}")
        self.spec, self.action_dim, self.normalizer, self.config = spec, action_dim, normalizer, config
        self.setting: Setting = getattr(config, "setting", None) or SETTINGS["single-frame"]
        self.chunk: int = self.setting.chunk
        if action_dim % self.chunk:
            raise SettingError(f"{action_dim}-d actions cannot be a chunk of {self.chunk} actions")
        self.env_action_dim: int = action_dim // self.chunk
        s = self.setting
        if spec.kind == "vector":
            if (s.obs_frames, s.prev_actions, s.tool_features, s.frame, s.centroids) != (1, 0, "quat", "world", False):
                raise SettingError(f"vector observations take no frames, previous actions, tool features, centroids "
                                   f"or goal frame; setting {s.name!r} asks for them")
            self.encoder: nn.Module = VectorEncoder(spec.dim)
        else:
            if (spec.frames, spec.prev_actions) != (s.obs_frames, s.prev_actions):
                raise SettingError(f"setting {s.name!r} observes {s.obs_frames} frames and {s.prev_actions} previous "
                                   f"actions but the data has {spec.describe()}")
            enc_cfg: EncoderConfig = config.encoder
            tool_width = spec.tool_dim if s.tool_features == "quat" else s.tool_width
            self.encoder = PointCloudEncoder(enc_cfg, s.tool_input_dim(self.env_action_dim, tool_width),
                                             radius_scale=normalizer.cloud_radius, frames=s.obs_frames)
        self.feature_dim: int = self.encoder.out_dim

    # -- to implement ---------------------------------------------------------------------------------
    def loss(self, obs: Obs, action: Tensor, generator: torch.Generator | None = None
             ) -> tuple[Tensor, dict[str, float]]:
        """Training loss on a raw batch (``obs`` as in :meth:`predict`, ``action (B, A)``)."""
        raise NotImplementedError

    def _act(self, feats: Tensor, generator: torch.Generator | None) -> Tensor:
        """Normalized actions ``(B, A)`` in [−1, 1] units from encoder features ``(B, F)``."""
        raise NotImplementedError

    def on_train_step(self) -> None:
        """Called by the trainer after every optimizer step: updates the EMA of the weights, if any."""
        if self.has_ema:
            weight_ema.update(self._weighted_modules(), self.ema, int(self.ema_updates), self.config.ema_decay)
            self.ema_updates += 1

    # -- EMA of the weights (``policies.ema``) ----------------------------------------------------------
    def _init_ema(self) -> None:
        """Subclasses call this last in ``__init__``: with ``config.ema_decay`` > 0 an averaged copy of every
        submodule with weights (``ema.<name>.*`` in the state dict) and its update count ``ema_updates``. The
        config checked ``ema_decay`` on construction (``policies.ema.check_decay``)."""
        if getattr(self.config, "ema_decay", 0.0) > 0:
            self.ema = weight_ema.averaged_copy(self._weighted_modules())
            self.register_buffer("ema_updates", torch.zeros((), dtype=torch.int64))

    @property
    def has_ema(self) -> bool:
        return "ema" in self._modules

    def _weighted_modules(self) -> dict[str, nn.Module]:
        return {n: m for n, m in self.named_children() if n != "ema" and next(m.parameters(), None) is not None}

    @contextmanager
    def ema_weights(self) -> Iterator[Policy]:
        """Within the block the policy holds the EMA weights (swapped, not copied); the raw ones without an EMA."""
        if not self.has_ema:
            yield self
            return
        with weight_ema.swapped(self._weighted_modules(), self.ema):
            yield self

    # -- shared machinery -------------------------------------------------------------------------------
    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    def prepare_obs(self, obs: Obs) -> tuple[Tensor | dict[str, Tensor], bool]:
        """Raw observation → normalized torch batch on the policy's device; also says if it was batched."""
        dev = self.device
        if self.spec.kind == "vector":
            if isinstance(obs, dict):
                raise ObservationError(f"policy expects {self.spec.describe()}, got a dict observation")
            x = torch.as_tensor(obs, dtype=torch.float32, device=dev)
            batched = x.ndim == 2
            x = x if batched else x.unsqueeze(0)
            if x.ndim != 2 or x.shape[1] != self.spec.dim:
                raise ObservationError(f"policy expects {self.spec.describe()}, got shape {tuple(x.shape)}")
            return self.normalizer.normalize_obs(x), batched
        if not isinstance(obs, dict):
            raise ObservationError(f"policy expects {self.spec.describe()} as a dict, got {type(obs).__name__}")
        try:
            t, batched = processing.as_batch(obs, self.setting, self.env_action_dim, dev, self.spec.tool_dim)
        except processing.WindowError as e:
            raise ObservationError(f"policy expects {self.spec.describe()}: {e}") from e
        geom = processing.geometry(t, self.setting)
        prev = geom.pop("prev_action", None)
        prev = self.normalizer.normalize_step_action(prev) if prev is not None else None
        x = processing.model_inputs(self.normalizer.normalize_obs(geom), prev, self.setting.centroids)
        x.update({k: torch.as_tensor(v, device=dev) for k, v in obs.items() if k.startswith(GROUP_PREFIX)})
        return x, batched

    @torch.no_grad()
    def groupings(self, obs: Obs) -> dict[str, Tensor]:
        """The encoder's point-cloud groupings (FPS and ball-query indices, ``group/…`` int32 tensors on the CPU,
        batch first) of a raw observation batch, {} where the encoder has none. They are functions of the
        observation only: a dataset may store them beside it and pass them in with each batch (exactly the
        indices that :meth:`predict` and :meth:`loss` would compute; ``policies.batches.with_groupings``)."""
        group = getattr(self.encoder, "group", None)
        if group is None:
            return {}
        x, _ = self.prepare_obs(obs)
        return {k: v.cpu() for k, v in group(x).items()}

    def prepare_action(self, action: Tensor | np.ndarray) -> Tensor:
        """Raw flat action chunks ``(B, H·A)`` → normalized, on the policy's device."""
        a = torch.as_tensor(action, dtype=torch.float32, device=self.device)
        if a.ndim != 2 or a.shape[1] != self.action_dim:
            raise ObservationError(f"actions must be (B, {self.action_dim}), got {tuple(a.shape)}")
        return self.normalizer.normalize_action(a)

    @torch.no_grad()
    def predict(self, obs: Obs, generator: torch.Generator | None = None) -> Tensor | np.ndarray:
        """Flat action chunks ``(B, H·A)`` for an observation batch (numpy in → numpy out), with the EMA weights
        where the policy keeps them. Sets eval mode."""
        if self.training:  # ``eval()`` walks every submodule: ≈ 1 ms a call at quick, so only when needed
            self.eval()
        is_numpy = not isinstance(obs.get("tool") if isinstance(obs, dict) else obs, Tensor)
        x, batched = self.prepare_obs(obs)
        with self.ema_weights():
            a = self.normalizer.unnormalize_action(self._act(self.encoder(x), generator))
        a = a if batched else a[0]
        return a.cpu().numpy() if is_numpy else a

    # -- checkpoints --------------------------------------------------------------------------------------
    def save(self, directory: str | Path) -> Path:
        """Write ``model.safetensors``, ``config.json`` and ``normalization.json`` into ``directory``."""
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        state = {k: v.detach().cpu().contiguous() for k, v in self.state_dict().items()}
        save_file(state, str(d / "model.safetensors"))
        meta = {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "kind": self.kind,
                "obs_spec": dataclasses.asdict(self.spec), "action_dim": self.action_dim,
                "config": dataclasses.asdict(self.config)}
        (d / "config.json").write_text(json.dumps(meta, indent=2))
        (d / "normalization.json").write_text(json.dumps(self.normalizer.to_json(), indent=2))
        return d

    @classmethod
    def load(cls, directory: str | Path, map_location: str | torch.device = "cpu") -> Policy:
        """Load a checkpoint of this class's kind (raises :class:`CheckpointError` on another kind)."""
        return load_policy(directory, kind=cls.kind if cls.kind else None, map_location=map_location)


def read_checkpoint_meta(directory: str | Path) -> dict[str, Any]:
    """``config.json`` of a checkpoint, validated for format and version."""
    d = Path(directory)
    path = d / "config.json"
    if not path.is_file():
        raise CheckpointError(f"{d} is not a policy checkpoint: {path.name} not found")
    try:
        meta = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{path} is not valid JSON: {e}") from e
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: format {meta.get('format')!r} is not {CHECKPOINT_FORMAT!r}")
    if meta.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"{path}: checkpoint version {meta.get('version')} but this doughlab reads "
                              f"version {CHECKPOINT_VERSION}")
    return meta


LAZY_KINDS: dict[str, str] = {"sac": "doughlab.rl.policy"}
"""Policy kinds registered by a module outside this package: imported by :func:`load_policy` when needed."""


def load_policy(directory: str | Path, kind: str | None = None, map_location: str | torch.device = "cpu",
                overrides: dict[str, Any] | None = None) -> Policy:
    """Rebuild a policy from a checkpoint directory; ``kind`` (if given) must match the checkpoint's.

    overrides: config fields replaced before the policy is built (dotted keys, ``policies.overrides``), e.g.
    ``{"samples": 16}`` for a diffusion policy's sampler; a bad key or value raises :class:`OverrideError`."""
    import doughlab.policies  # noqa: F401  (registers every policy class)

    d = Path(directory)
    meta = read_checkpoint_meta(d)
    if kind is not None and meta["kind"] != kind:
        raise CheckpointError(f"{d} holds a {meta['kind']!r} policy, not {kind!r}")
    if meta["kind"] not in POLICY_REGISTRY and meta["kind"] in LAZY_KINDS:
        importlib.import_module(LAZY_KINDS[meta["kind"]])  # registers the kind (by name: no import cycle)
    if meta["kind"] not in POLICY_REGISTRY:
        raise CheckpointError(f"{d}: unknown policy kind {meta['kind']!r} (known: {sorted(POLICY_REGISTRY)})")
    cls = POLICY_REGISTRY[meta["kind"]]
    for name in ("model.safetensors", "normalization.json"):
        if not (d / name).is_file():
            raise CheckpointError(f"{d} is incomplete: {name} not found")
    spec = ObsSpec(**meta["obs_spec"])
    normalizer = Normalizer(json.loads((d / "normalization.json").read_text()))
    config = config_with_overrides(cls.config_cls, meta["config"], overrides, meta["kind"], where=str(d))
    policy = cls(spec, int(meta["action_dim"]), normalizer, config)
    state = load_file(str(d / "model.safetensors"))
    if not policy.has_ema:  # an average saved by a policy whose config turns it off (ema_decay 0) is not used
        state = {k: v for k, v in state.items() if not (k.startswith("ema.") or k == "ema_updates")}
    try:
        policy.load_state_dict(state)
    except RuntimeError as e:
        raise CheckpointError(f"{d}: weights do not match the config: {e}") from e
    return policy.to(map_location)
