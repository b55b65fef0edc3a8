"""Task configurations of the dough-rolling task: dataclass, validation, JSON, canonical sets.

Geometry (PlasticineLab units, y up, preset-independent): the task domain is the box
``x, z ∈ [0, DOMAIN_XZ]``, ``y ∈ [0, DOMAIN_Y]`` with the floor at ``y = 0``. Every preset places its
simulation grid so that this box is exactly its free interior (the grid's boundary band of ``bound``
cells lies outside it), so a configuration means the same scene at every resolution.

- Dough: a sphere of volume ``volume`` (radius r = (3V/4π)^(1/3)) resting on the floor, centre
  ``(dough_pos[0], r, dough_pos[1])``.
- Target: a flat disc (solid cylinder) of the *same* volume and thickness ``DISC_THICKNESS``, lying on
  the floor, centred ``target_distance`` from the dough centre in horizontal direction
  ``target_angle`` (radians, from +x towards +z): centre ``p0 + d·(cos θ, 0, sin θ)``.
- Roller: a horizontal capsule (radius ``ROLLER_RADIUS``, half-length ``ROLLER_HALF_LENGTH``) with its
  centre at ``roller_pos`` and yaw ``roller_yaw`` (radians about +y; yaw 0 = axis along +x).

Canonical sets (:func:`train_configs`, :func:`heldout_configs`): a 5×5×5 training grid over dough
radius × target distance × roller start, and 10 held-out configurations whose radii (volumes) and
target distances all lie outside the training ranges (see ``TRAIN_RADII``, ``TRAIN_DISTANCES``,
``HELDOUT_RADII``, ``HELDOUT_DISTANCES``). Within a configuration the target direction and the
dough/roller placement are drawn from a seeded generator, so the sets are fixed.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Literal

import numpy as np

# ----------------------------------------------------------------------------- geometry constants
DOMAIN_XZ = 0.625
"""Side of the task domain in x and z (PL units)."""
DOMAIN_Y = 0.25
"""Height of the task domain (PL units); the floor is y = 0."""
DISC_THICKNESS = 0.05
"""Thickness of the target disc (PL units): 2 cells of the quick preset, 3.2 of paper."""
ROLLER_RADIUS = 0.03
ROLLER_BOUNDS = ((0.0, ROLLER_RADIUS, 0.0), (DOMAIN_XZ, DOMAIN_Y, DOMAIN_XZ))
"""Box the roller centre stays in (env and expert): never below touching the floor, never out of the domain."""
ROLLER_HALF_LENGTH = 0.15
DOMAIN_MARGIN = 0.03
"""Dough and target disc must stay this far inside the domain's side walls."""
ROLLER_GAP = 0.015
"""Canonical roller start: its lowest point this far above the dough top."""
MAX_TARGET_DISTANCE = 0.25
"""Targets farther than this from the dough are rejected as unreachable."""

# Per-episode action budgets, shared by all presets (per-step scale = budget / horizon T):
ROLL_PER_EPISODE = 1.2
"""Largest roll path (PL length) of one episode: an action of +1 every step rolls this far."""
YAW_PER_EPISODE = math.pi
"""Largest yaw change (rad) of one episode."""
VERTICAL_PER_EPISODE = 0.6
"""Largest vertical travel (PL length) of one episode."""

# ----------------------------------------------------------------------------- canonical axes
TRAIN_RADII = tuple(float(r) for r in np.linspace(0.06, 0.09, 5))
"""Dough sphere radii of the training grid (volumes = 4/3·π·r³)."""
TRAIN_DISTANCES = tuple(float(d) for d in np.linspace(0.02, 0.10, 5))
"""Target distances of the training grid (from dough centre to disc centre)."""
ROLLER_STARTS = tuple(math.radians(a) for a in (-60.0, -30.0, 0.0, 30.0, 60.0))
"""Roller starts of the training grid: the roller's heading (rolling direction) is turned by this
angle from the direction towards the target; it starts above the dough centre (seeded offset ≤ 0.02)."""
HELDOUT_RADII = (0.050, 0.054, 0.096, 0.100, 0.104)
"""Held-out radii: both below and above the training range."""
HELDOUT_DISTANCES = (0.115, 0.13)
"""Held-out target distances: beyond the training range."""
CANONICAL_SEED = 20240
"""Base seed of the canonical sets (configuration i uses CANONICAL_SEED + i, held-out + 1000)."""

Split = Literal["train", "heldout"]


class ConfigError(ValueError):
    """An invalid task configuration; ``field`` names the offending field."""

    def __init__(self, field_name: str, message: str):
        super().__init__(f"invalid task configuration: {field_name}: {message}")
        self.field, self.message = field_name, message


def radius_of_volume(volume: float) -> float:
    """Radius of the sphere of the given volume."""
    return (3.0 * volume / (4.0 * math.pi)) ** (1.0 / 3.0)


def volume_of_radius(radius: float) -> float:
    return 4.0 / 3.0 * math.pi * radius ** 3


def disc_radius(volume: float, thickness: float = DISC_THICKNESS) -> float:
    """Radius of the disc of the given volume and thickness: √(V / (π h))."""
    return math.sqrt(volume / (math.pi * thickness))


def heading_of_yaw(yaw: float) -> np.ndarray:
    """Horizontal unit rolling direction (x, z) of a roller with the given yaw.

    The roller axis is its local x, rotated by ``yaw`` about +y: axis = (cos ψ, 0, −sin ψ); it rolls
    along its local z: heading = (sin ψ, 0, cos ψ).
    """
    return np.array([math.sin(yaw), math.cos(yaw)])


def yaw_of_heading(angle: float) -> float:
    """Yaw whose heading points in horizontal direction ``angle`` (rad from +x towards +z)."""
    return math.atan2(math.cos(angle), math.sin(angle))  # sin ψ = cos θ, cos ψ = sin θ


@dataclass(frozen=True)
class TaskConfig:
    """One dough-rolling scene (PL units, radians).

    volume: dough volume; dough_pos: (x, z) of the dough sphere's centre (it rests on the floor);
    target_distance, target_angle: the disc centre relative to the dough centre; roller_pos: (x, y, z)
    of the roller's centre; roller_yaw: roller yaw about +y; seed: seed of the particle sampling;
    name: a label (e.g. ``train-017``).
    """

    volume: float
    dough_pos: tuple[float, float]
    target_distance: float
    target_angle: float
    roller_pos: tuple[float, float, float]
    roller_yaw: float
    seed: int = 0
    name: str = ""
    extras: dict[str, Any] = field(default_factory=dict, compare=False)

    # ------------------------------------------------------------------ derived geometry
    @property
    def radius(self) -> float:
        """Dough sphere radius."""
        return radius_of_volume(self.volume)

    @property
    def dough_center(self) -> np.ndarray:
        """(3,) centre of the dough sphere."""
        return np.array([self.dough_pos[0], self.radius, self.dough_pos[1]])

    @property
    def target_center(self) -> np.ndarray:
        """(3,) centre of the target disc (y = half its thickness)."""
        d, a = self.target_distance, self.target_angle
        return np.array([self.dough_pos[0] + d * math.cos(a), 0.5 * DISC_THICKNESS,
                         self.dough_pos[1] + d * math.sin(a)])

    @property
    def disc_radius(self) -> float:
        return disc_radius(self.volume)

    # ------------------------------------------------------------------ validation
    def validate(self) -> TaskConfig:
        """Raise :class:`ConfigError` naming the field if the scene is impossible; return self."""
        for name in ("volume", "target_distance", "target_angle", "roller_yaw"):
            v = getattr(self, name)
            if not isinstance(v, int | float) or not math.isfinite(v):
                raise ConfigError(name, f"must be a finite number, got {v!r}")
        if len(self.dough_pos) != 2 or not all(math.isfinite(float(c)) for c in self.dough_pos):
            raise ConfigError("dough_pos", f"must be 2 finite numbers (x, z), got {self.dough_pos!r}")
        if len(self.roller_pos) != 3 or not all(math.isfinite(float(c)) for c in self.roller_pos):
            raise ConfigError("roller_pos", f"must be 3 finite numbers (x, y, z), got {self.roller_pos!r}")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError("seed", f"must be a non-negative integer, got {self.seed!r}")
        if self.volume <= 0:
            raise ConfigError("volume", f"must be positive, got {self.volume}")
        r = self.radius
        lo, hi = DOMAIN_MARGIN, DOMAIN_XZ - DOMAIN_MARGIN
        if 2 * r > DOMAIN_Y:
            raise ConfigError("volume", f"dough of radius {r:.3f} is taller than the domain ({DOMAIN_Y})")
        x, z = self.dough_pos
        if min(x, z) - r < lo or max(x, z) + r > hi:
            raise ConfigError("dough_pos", f"dough sphere (radius {r:.3f}) at (x, z) = ({x:.3f}, {z:.3f}) "
                              f"leaves the domain [{lo}, {hi}]² (margin {DOMAIN_MARGIN} from the walls)")
        if self.target_distance < 0:
            raise ConfigError("target_distance", f"must be ≥ 0, got {self.target_distance}")
        if self.target_distance > MAX_TARGET_DISTANCE:
            raise ConfigError("target_distance", f"target unreachable: {self.target_distance:.3f} > "
                              f"{MAX_TARGET_DISTANCE} from the dough")
        R = self.disc_radius
        g = self.target_center
        if min(g[0], g[2]) - R < lo or max(g[0], g[2]) + R > hi:
            raise ConfigError("target_distance", f"target unreachable: the disc (radius {R:.3f}) centred at "
                              f"(x, z) = ({g[0]:.3f}, {g[2]:.3f}) leaves the domain [{lo}, {hi}]²")
        p = np.asarray(self.roller_pos, dtype=float)
        if p[1] < ROLLER_RADIUS:
            raise ConfigError("roller_pos", f"roller centre height {p[1]:.3f} is below its radius "
                              f"{ROLLER_RADIUS} (inside the floor)")
        if p[1] - VERTICAL_PER_EPISODE > DISC_THICKNESS + ROLLER_RADIUS:
            raise ConfigError("roller_pos", f"roller starts too high (y = {p[1]:.3f}) to reach the disc "
                              f"thickness within one episode's vertical travel {VERTICAL_PER_EPISODE}")
        if not (0.0 <= p[0] <= DOMAIN_XZ and 0.0 <= p[2] <= DOMAIN_XZ):
            raise ConfigError("roller_pos", f"roller centre (x, z) = ({p[0]:.3f}, {p[2]:.3f}) is outside the "
                              f"domain [0, {DOMAIN_XZ}]²")
        gap = _capsule_distance(self.dough_center, p, self.roller_yaw) - r - ROLLER_RADIUS
        if gap < 0:
            raise ConfigError("roller_pos", f"roller overlaps the dough (penetration {-gap:.4f})")
        return self

    # ------------------------------------------------------------------ serialisation
    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["dough_pos"] = list(self.dough_pos)
        d["roller_pos"] = list(self.roller_pos)
        if not d["extras"]:
            d.pop("extras")
        return d

    def to_json(self, **kw: Any) -> str:
        return json.dumps(self.to_dict(), **kw)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TaskConfig:
        """Build and validate a configuration from a dict (unknown keys are an error)."""
        if not isinstance(d, dict):
            raise ConfigError("<config>", f"expected a JSON object, got {type(d).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ConfigError(sorted(unknown)[0], f"unknown field (known: {sorted(known)})")
        required = [f.name for f in fields(cls) if f.name not in ("seed", "name", "extras")]
        for name in required:
            if name not in d:
                raise ConfigError(name, "missing")
        try:
            cfg = cls(volume=float(d["volume"]), dough_pos=tuple(float(c) for c in d["dough_pos"]),
                      target_distance=float(d["target_distance"]), target_angle=float(d["target_angle"]),
                      roller_pos=tuple(float(c) for c in d["roller_pos"]), roller_yaw=float(d["roller_yaw"]),
                      seed=int(d.get("seed", 0)), name=str(d.get("name", "")),
                      extras=dict(d.get("extras", {})))
        except (TypeError, ValueError) as e:
            raise ConfigError("<config>", f"field of the wrong type: {e}") from e
        return cfg.validate()

    @classmethod
    def from_json(cls, text: str, source: str | None = None) -> TaskConfig:
        """From JSON ``text``; ``source`` (a file's path), when given, is named in any error."""
        try:
            return cls.from_dict(json.loads(text))
        except json.JSONDecodeError as e:
            raise ConfigError(source or "<json>", f"not valid JSON: {e}") from e
        except ConfigError as e:
            if source is None:
                raise
            raise ConfigError(e.field, f"{e.message} (in {source})") from e


def _capsule_distance(point: np.ndarray, center: np.ndarray, yaw: float) -> float:
    """Distance from ``point`` to the roller's axis segment (centre, yaw)."""
    axis = np.array([math.cos(yaw), 0.0, -math.sin(yaw)])
    rel = point - center
    t = float(np.clip(rel @ axis, -ROLLER_HALF_LENGTH, ROLLER_HALF_LENGTH))
    return float(np.linalg.norm(rel - t * axis))


def make_config(radius: float, distance: float, roller_start: float, seed: int, name: str = "",
                jitter: float = 0.04) -> TaskConfig:
    """A valid configuration with the given dough radius, target distance and roller start angle.

    The target direction is drawn uniformly from [0, 2π) with ``seed``; the dough is placed so that the
    segment from its back edge to the disc's far edge is centred in the domain, shifted by a seeded
    offset of at most ``jitter`` (shrunk until the scene is valid); the roller starts above the dough
    centre (seeded horizontal offset ≤ 0.02), ``ROLLER_GAP`` above the dough top, with its heading
    turned by ``roller_start`` from the direction towards the target.
    """
    rng = np.random.default_rng(seed)
    angle = float(rng.uniform(0.0, 2.0 * math.pi))
    u = np.array([math.cos(angle), math.sin(angle)])
    R = disc_radius(volume_of_radius(radius))
    back, front = -radius, distance + R  # along u, relative to the dough centre
    shift = rng.uniform(-1.0, 1.0, 2)
    roller_off = rng.uniform(-1.0, 1.0, 2) * 0.02 / math.sqrt(2.0)
    yaw = yaw_of_heading(angle) + roller_start
    last_error: ConfigError | None = None
    for shrink in (1.0, 0.5, 0.25, 0.0):
        mid = np.full(2, DOMAIN_XZ / 2) + shrink * jitter * shift
        c = mid - 0.5 * (back + front) * u
        cfg = TaskConfig(volume=volume_of_radius(radius), dough_pos=(float(c[0]), float(c[1])),
                         target_distance=float(distance), target_angle=angle,
                         roller_pos=(float(c[0] + roller_off[0]), 2 * radius + ROLLER_GAP + ROLLER_RADIUS,
                                     float(c[1] + roller_off[1])),
                         roller_yaw=float(math.remainder(yaw, 2 * math.pi)), seed=int(seed), name=name)
        try:
            return cfg.validate()
        except ConfigError as e:
            last_error = e
    assert last_error is not None
    raise last_error


def train_configs() -> list[TaskConfig]:
    """The 125 training configurations: radius (outer) × target distance × roller start (inner)."""
    out = []
    for i, r in enumerate(TRAIN_RADII):
        for j, d in enumerate(TRAIN_DISTANCES):
            for k, s in enumerate(ROLLER_STARTS):
                idx = (i * len(TRAIN_DISTANCES) + j) * len(ROLLER_STARTS) + k
                cfg = make_config(r, d, s, CANONICAL_SEED + idx, name=f"train-{idx:03d}")
                out.append(_with_extras(cfg, split="train", index=idx, radius_index=i, distance_index=j,
                                        roller_index=k))
    return out


def heldout_configs() -> list[TaskConfig]:
    """The 10 held-out configurations: HELDOUT_RADII × HELDOUT_DISTANCES, roller starts cycling."""
    out = []
    for i, r in enumerate(HELDOUT_RADII):
        for j, d in enumerate(HELDOUT_DISTANCES):
            idx = i * len(HELDOUT_DISTANCES) + j
            k = idx % len(ROLLER_STARTS)
            cfg = make_config(r, d, ROLLER_STARTS[k], CANONICAL_SEED + 1000 + idx, name=f"heldout-{idx:02d}")
            out.append(_with_extras(cfg, split="heldout", index=idx, roller_index=k))
    return out


def configs_for_split(split: Split) -> list[TaskConfig]:
    if split == "train":
        return train_configs()
    if split == "heldout":
        return heldout_configs()
    raise ValueError(f"split must be 'train' or 'heldout', got {split!r}")


def _with_extras(cfg: TaskConfig, **extras: Any) -> TaskConfig:
    return TaskConfig(**{**{f.name: getattr(cfg, f.name) for f in fields(cfg)}, "extras": extras})


def load_config(source: str | Path | dict | TaskConfig) -> TaskConfig:
    """A configuration from a TaskConfig, a dict, a JSON string, a JSON file path, or a canonical name
    (``train-017``, ``heldout-03``)."""
    if isinstance(source, TaskConfig):
        return source.validate()
    if isinstance(source, dict):
        return TaskConfig.from_dict(source)
    text = str(source).strip()
    if text.startswith("{"):
        return TaskConfig.from_json(text)
    for split in ("train", "heldout"):
        if text.startswith(split + "-"):
            try:
                idx = int(text[len(split) + 1:])
            except ValueError:
                break
            cfgs = configs_for_split(split)  # type: ignore[arg-type]
            if not 0 <= idx < len(cfgs):
                raise ConfigError("<name>", f"{text!r}: split {split} has {len(cfgs)} configurations")
            return cfgs[idx]
    path = Path(text)
    if not path.is_file():
        raise ConfigError("<source>", f"{text!r} is neither a canonical name (train-NNN, heldout-NN), "
                          "a JSON object nor an existing JSON file")
    return TaskConfig.from_json(path.read_text(), source=str(path))
