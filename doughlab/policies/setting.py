"""Observation/action settings: what a policy sees (frames, previous actions, tool features, frame of reference)
and what it outputs (an action chunk, of which the runner executes the first actions before it re-plans).

A :class:`Setting` is part of every learner's config (saved in its checkpoint; a checkpoint without one is
``single-frame``). Named settings live in :data:`SETTINGS`:

- ``single-frame`` — the paper: one frame, no previous action, one action per step, the tool as raw position
  + quaternion, world coordinates (exactly the inputs of a policy trained before settings existed);
- ``history`` — two frames, the previous action, ``pose`` tool features, ``goal`` frame, the clouds' centroids,
  one action per step (the study's default until 2026-12-22; ``docs/quick-1217``, ``docs/quick-1218``);
- ``tool-frame`` — ``history`` in the ``tool`` frame (the study's default, :data:`DEFAULT_SETTING`; why:
  ``docs/pilots/tool_frame_quick.md``);
- ``chunked`` — ``history`` predicting 8 actions and executing 4 (diffusion_policy's 16/8, halved for 24-step
  episodes). Why: README "Observation and action settings", ``docs/settings/study.json``.

Fields: ``obs_frames`` k ≥ 1 (frames ending at the current step), ``prev_actions`` p ≥ 0 (actions executed before
the current step), ``chunk`` H ≥ 1 (actions predicted from the current step), ``execute`` K, 1 ≤ K ≤ H (actions
executed before re-planning), ``tool_features`` ``quat`` (centre (3) + quaternion xyzw (4)) or ``pose`` (centre
(3) + cos/sin of the yaw (2); the roll about the capsule's own axis is left out: the capsule is symmetric about
it), ``frame`` ``world``, ``goal`` (clouds and tool centre relative to the goal cloud's horizontal centre, so
one frame is shared by configurations that differ by a horizontal translation; heights stay above the floor) or
``tool`` (relative to the current roller: origin on the floor under its centre, x along its axis, so the frame
the actions act in — roll along the heading, yaw, vertical — and one frame for configurations that differ by a
horizontal translation and a turn; the earlier frames' tool poses are expressed in it),
``centroids`` (the mean of each observed cloud and of the goal cloud, normalized, join the tool vector: where the
dough is against the goal and the roller, which the max-pooled PointNet++ features of centred neighbourhoods
carry only weakly; README "Observation and action settings"), ``action_margin`` (the normalized action box [−1, 1]
spans the demonstrated actions' per-dimension min/max widened by this fraction of their range on each side: IBC's
0.05 by default, the box its samplers draw from and clip to; 0: exactly the demonstrated range).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

TOOL_FEATURES = {"quat": 7, "pose": 5}
"""Width of one frame's tool features."""
FRAMES = ("world", "goal", "tool")


class SettingError(ValueError):
    """An observation/action setting that is unknown or inconsistent."""


@dataclass(frozen=True)
class Setting:
    """One observation/action setting (see the module docstring)."""

    name: str = "single-frame"
    obs_frames: int = 1
    prev_actions: int = 0
    chunk: int = 1
    execute: int = 1
    tool_features: str = "quat"
    frame: str = "world"
    centroids: bool = False
    action_margin: float = 0.05

    def __post_init__(self) -> None:
        for f in ("obs_frames", "prev_actions", "chunk", "execute"):
            v = getattr(self, f)
            if not isinstance(v, int) or isinstance(v, bool):
                raise SettingError(f"setting {self.name!r}: {f} must be an integer, got {v!r}")
        if self.obs_frames < 1:
            raise SettingError(f"setting {self.name!r}: obs_frames must be ≥ 1, got {self.obs_frames}")
        if self.prev_actions < 0:
            raise SettingError(f"setting {self.name!r}: prev_actions must be ≥ 0, got {self.prev_actions}")
        if self.chunk < 1:
            raise SettingError(f"setting {self.name!r}: chunk must be ≥ 1, got {self.chunk}")
        if not 1 <= self.execute <= self.chunk:
            raise SettingError(f"setting {self.name!r}: execute must be in [1, chunk={self.chunk}], "
                               f"got {self.execute}")
        if self.tool_features not in TOOL_FEATURES:
            raise SettingError(f"setting {self.name!r}: tool_features must be one of {sorted(TOOL_FEATURES)}, "
                               f"got {self.tool_features!r}")
        if not isinstance(self.centroids, bool):
            raise SettingError(f"setting {self.name!r}: centroids must be true or false, got {self.centroids!r}")
        if self.frame not in FRAMES:
            raise SettingError(f"setting {self.name!r}: frame must be one of {list(FRAMES)}, got {self.frame!r}")
        m = self.action_margin
        if isinstance(m, bool) or not isinstance(m, int | float) or not (math.isfinite(m) and 0 <= m <= 1):
            raise SettingError(f"setting {self.name!r}: action_margin must be a number in [0, 1], got {m!r}")

    @property
    def tool_width(self) -> int:
        """Width of one frame's tool features (7 for ``quat``, 5 for ``pose``)."""
        return TOOL_FEATURES[self.tool_features]

    def tool_input_dim(self, action_dim: int, tool_width: int | None = None) -> int:
        """Width of the tool MLP's input: k frames of tool features (``tool_width`` each, default the setting's)
        + p previous actions of ``action_dim`` + with ``centroids`` the k clouds' and the goal's centroids (3 each)."""
        width = self.tool_width if tool_width is None else tool_width
        extra = 3 * (self.obs_frames + 1) if self.centroids else 0
        return self.obs_frames * width + self.prev_actions * action_dim + extra

    @property
    def is_paper(self) -> bool:
        """True when this is the paper's setting in everything but the name."""
        return dataclasses.replace(self, name="single-frame") == SETTINGS["single-frame"]

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


_HISTORY = Setting(name="history", obs_frames=2, prev_actions=1, chunk=1, execute=1, tool_features="pose",
                   frame="goal", centroids=True)
SETTINGS: dict[str, Setting] = {
    "single-frame": Setting(),
    "history": _HISTORY,
    "tool-frame": dataclasses.replace(_HISTORY, name="tool-frame", frame="tool"),
    # README "Observation and action settings" / docs/settings/study.json: with 8-action chunks (``chunked``)
    # IBC-DFO fell far below single-frame on the held-out configurations, so the default keeps one action; in the
    # tool frame at the study's budget no learner gained from them either (docs/pilots/chunk_quick.md)
    "chunked": dataclasses.replace(_HISTORY, name="chunked", chunk=8, execute=4),
}
DEFAULT_SETTING = "tool-frame"
"""The study's default (the paper-faithful one is ``single-frame``; the study runs both for every learner). At
``quick``, 3 seeds, on the same demonstrations and budget, every learner scored higher held-out in ``tool-frame``
than in ``history``: by +0.09 to +0.22 in the pilot (``docs/pilots/tool_frame_quick.md``) and by +0.06 to +0.21
in the full study at this default (``docs/quick/compare_1218.md``); ``history`` is above ``single-frame``
(``docs/quick-1218``). Which learner leads did not replicate between the two (README "Results")."""


def get_setting(name: str | Setting = "single-frame", **overrides: Any) -> Setting:
    """A named setting with some fields replaced (``None`` values are ignored).

    A setting with overrides that change it keeps its name with a ``+`` suffix listing them, e.g.
    ``history+chunk=16``, so a checkpoint says what it was trained with.
    """
    if isinstance(name, Setting):
        base = name
    else:
        if name not in SETTINGS:
            raise SettingError(f"unknown setting {name!r}; choose one of {sorted(SETTINGS)}")
        base = SETTINGS[name]
    changes = {k: v for k, v in overrides.items() if v is not None}
    unknown = set(changes) - {f.name for f in dataclasses.fields(Setting)} - {"name"}
    if unknown:
        raise SettingError(f"settings have no fields {sorted(unknown)}")
    changed = {k: v for k, v in changes.items() if getattr(base, k) != v and k != "name"}
    if not changed:
        return base
    label = changes.get("name") or base.name + "+" + ",".join(f"{k}={v}" for k, v in sorted(changed.items()))
    return dataclasses.replace(base, **changed, name=label)


def setting_from_dict(data: dict[str, Any] | None) -> Setting:
    """The setting saved in a checkpoint's config (``None``/absent: ``single-frame``)."""
    if not data:
        return SETTINGS["single-frame"]
    try:
        return Setting(**data)
    except TypeError as e:
        raise SettingError(f"bad saved setting {data}: {e}") from e


def _field_value(key: str, text: str) -> Any:
    """A ``field=value`` override's value: a boolean for a boolean field (1/0, true/false, yes/no), a float for a
    float field, an integer where it reads as one, else the text."""
    default = getattr(SETTINGS["single-frame"], key, None)
    if isinstance(default, bool):
        if text.lower() not in ("1", "0", "true", "false", "yes", "no"):
            raise SettingError(f"{key} must be true or false, got {text!r}")
        return text.lower() in ("1", "true", "yes")
    if isinstance(default, float):
        try:
            return float(text)
        except ValueError:
            raise SettingError(f"{key} must be a number, got {text!r}") from None
    return int(text) if text.lstrip("-").isdigit() else text


def parse_setting(text: str) -> Setting:
    """``NAME`` or ``NAME:field=value,...`` (e.g. ``history:chunk=1,execute=1``) → :func:`get_setting`."""
    name, _, rest = text.strip().partition(":")
    overrides: dict[str, Any] = {}
    for item in filter(None, (x.strip() for x in rest.split(","))):
        key, eq, value = item.partition("=")
        if not eq:
            raise SettingError(f"bad setting override {item!r} in {text!r}; expected field=value")
        overrides[key.strip()] = _field_value(key.strip(), value.strip())
    return get_setting(name, **overrides)
