"""A fixed oblique pinhole camera, z-buffer visibility and the fixed-size partial point cloud.

The camera looks at the centre of the task domain's floor from elevation ``DEFAULT_ELEVATION`` and
azimuth ``DEFAULT_AZIMUTH`` at distance ``DEFAULT_DISTANCE`` (PL units). Visibility: points are
projected to a z-buffer whose pixels cover ``pixel_factor`` × the particle spacing at the look-at
point; a point is visible when its depth is within ``depth_factor`` × spacing of the nearest depth in
its pixel. So a point hidden behind another (same pixel, deeper by more than the tolerance) is absent.
Only the dough occludes itself; the roller is reported separately in the observation's ``tool``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from doughlab.tasks.configs import DOMAIN_XZ

DEFAULT_ELEVATION = math.radians(50.0)
DEFAULT_AZIMUTH = math.radians(-60.0)
DEFAULT_DISTANCE = 1.0
DEFAULT_FOV = math.radians(50.0)


@dataclass(frozen=True)
class Camera:
    """Pinhole camera: eye, look_at (3,), world up +y, vertical field of view fov (rad)."""

    eye: tuple[float, float, float]
    look_at: tuple[float, float, float]
    fov: float = DEFAULT_FOV

    @classmethod
    def oblique(cls, elevation: float = DEFAULT_ELEVATION, azimuth: float = DEFAULT_AZIMUTH,
                distance: float = DEFAULT_DISTANCE, fov: float = DEFAULT_FOV) -> Camera:
        c = np.array([DOMAIN_XZ / 2, 0.03, DOMAIN_XZ / 2])
        d = np.array([math.cos(elevation) * math.cos(azimuth), math.sin(elevation),
                      math.cos(elevation) * math.sin(azimuth)])
        return cls(tuple(c + distance * d), tuple(c), fov)

    @property
    def basis(self) -> np.ndarray:
        """Rows: camera right, up, forward (world)."""
        f = np.asarray(self.look_at) - np.asarray(self.eye)
        f /= np.linalg.norm(f)
        r = np.cross(f, [0.0, 1.0, 0.0])
        r /= np.linalg.norm(r)
        u = np.cross(r, f)
        return np.stack([r, u, f])

    @property
    def focal(self) -> float:
        """Focal length for a unit-height image plane: image coordinates in [-1, 1] span the fov."""
        return 1.0 / math.tan(self.fov / 2)

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points (N,3) → normalised image coordinates (N,2) in [-1,1] (x right, y up) and depth (N,)."""
        rel = np.asarray(points, dtype=float) - np.asarray(self.eye)
        cam = rel @ self.basis.T
        depth = cam[:, 2]
        uv = self.focal * cam[:, :2] / np.maximum(depth, 1e-9)[:, None]
        return uv, depth

    def to_pixels(self, points: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
        """Points → pixel coordinates (N,2) float (column, row; row 0 at the top) in a size×size image."""
        uv, depth = self.project(points)
        px = np.stack([(uv[:, 0] + 1) * 0.5 * size, (1 - uv[:, 1]) * 0.5 * size], axis=1)
        return px, depth

    def pixel_footprint(self, resolution: int) -> float:
        """World size of one pixel at the look-at point for a resolution×resolution z-buffer."""
        dist = float(np.linalg.norm(np.asarray(self.look_at) - np.asarray(self.eye)))
        return 2.0 * dist / self.focal / resolution


def particle_spacing(points: np.ndarray, volume: float) -> float:
    """Mean particle spacing (V/N)^(1/3) of N points filling volume V."""
    return (volume / len(points)) ** (1.0 / 3.0)


def visible_mask(points: np.ndarray, camera: Camera, spacing: float, pixel_factor: float = 1.5,
                 depth_factor: float = 1.5) -> np.ndarray:
    """Boolean (N,): the points a z-buffer sees (front layer of each pixel, within the depth tolerance).

    spacing: the cloud's particle spacing (PL units); pixel size ≈ pixel_factor·spacing at the look-at
    distance; depth tolerance = depth_factor·spacing.
    """
    pts = np.asarray(points, dtype=float)
    if len(pts) == 0:
        return np.zeros(0, dtype=bool)
    resolution = max(8, int(math.ceil(camera.pixel_footprint(1) / (pixel_factor * spacing))))
    px, depth = camera.to_pixels(pts, resolution)
    ij = np.floor(px).astype(np.int64)
    inside = (ij >= 0).all(1) & (ij < resolution).all(1) & (depth > 0)
    flat = np.where(inside, ij[:, 1] * resolution + ij[:, 0], -1)
    zbuf = np.full(resolution * resolution, np.inf)
    np.minimum.at(zbuf, flat[inside], depth[inside])
    vis = np.zeros(len(pts), dtype=bool)
    vis[inside] = depth[inside] <= zbuf[flat[inside]] + depth_factor * spacing
    return vis


def partial_point_cloud(points: np.ndarray, camera: Camera, n_out: int, rng: np.random.Generator,
                        spacing: float, pixel_factor: float = 1.5, depth_factor: float = 1.5) -> np.ndarray:
    """The visible points resampled to exactly n_out (n_out,3) float32: a seeded random subset without
    replacement when more are visible, all of them plus seeded repeats when fewer."""
    pts = np.asarray(points, dtype=float)
    vis = np.flatnonzero(visible_mask(pts, camera, spacing, pixel_factor, depth_factor))
    if len(vis) == 0:  # cannot happen for a cloud in front of the camera; keep the shape anyway
        vis = np.arange(len(pts))
    if len(vis) >= n_out:
        pick = rng.choice(vis, size=n_out, replace=False)
    else:
        pick = np.concatenate([vis, rng.choice(vis, size=n_out - len(vis), replace=True)])
    return pts[np.sort(pick)].astype(np.float32)
