"""Software rendering of the scene (dough particles, target outline, roller) and episode videos.

Frames are drawn with PIL through the same oblique :class:`~doughlab.tasks.camera.Camera` as the
observations: dough particles and roller surface points are painted far to near as discs shaded by
height, the target disc's outline is drawn on top (red), and the floor square of the task domain in
grey. Videos: MP4 through imageio-ffmpeg, GIF through PIL (also the fallback when ffmpeg fails).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from doughlab.tasks.camera import Camera
from doughlab.tasks.configs import DISC_THICKNESS, DOMAIN_XZ, ROLLER_HALF_LENGTH, ROLLER_RADIUS, TaskConfig

BACKGROUND = (245, 245, 240)
DOUGH_LOW, DOUGH_HIGH = np.array([150, 95, 40]), np.array([250, 205, 130])
ROLLER_COLOR = np.array([70, 90, 140])
TARGET_COLOR = (210, 40, 40)
FLOOR_COLOR = (190, 190, 190)


def _quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    u, w = q[:3], q[3]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def roller_surface(pos: np.ndarray, quat: np.ndarray, n_axis: int = 24, n_ring: int = 16) -> np.ndarray:
    """Points (M,3) on the roller capsule's cylinder surface (world), for drawing."""
    s = np.linspace(-ROLLER_HALF_LENGTH, ROLLER_HALF_LENGTH, n_axis)
    phi = np.linspace(0, 2 * math.pi, n_ring, endpoint=False)
    S, P = np.meshgrid(s, phi, indexing="ij")
    local = np.stack([S.ravel(), ROLLER_RADIUS * np.cos(P.ravel()), ROLLER_RADIUS * np.sin(P.ravel())], 1)
    caps = np.array([[ROLLER_HALF_LENGTH + ROLLER_RADIUS, 0, 0], [-ROLLER_HALF_LENGTH - ROLLER_RADIUS, 0, 0]])
    local = np.concatenate([local, caps])
    q = np.asarray(quat, dtype=float)
    q = q / np.linalg.norm(q)
    return np.asarray(pos, dtype=float) + np.array([_quat_rotate(q, p) for p in local])


def render_frame(x: np.ndarray, config: TaskConfig | None = None, tool_pos: np.ndarray | None = None,
                 tool_quat: np.ndarray | None = None, camera: Camera | None = None, size: int = 256,
                 text: str | None = None) -> np.ndarray:
    """An RGB image (size,size,3) uint8 of particles x (N,3), the target outline of ``config`` and the
    roller at (tool_pos, tool_quat xyzw)."""
    cam = camera or Camera.oblique()
    img = Image.new("RGB", (size, size), BACKGROUND)
    draw = ImageDraw.Draw(img)
    # floor square
    L = DOMAIN_XZ
    corners = np.array([[0, 0, 0], [L, 0, 0], [L, 0, L], [0, 0, L], [0, 0, 0]])
    pc, _ = cam.to_pixels(corners, size)
    draw.line([tuple(p) for p in pc], fill=FLOOR_COLOR, width=1)
    pts = [np.asarray(x, dtype=float)]
    colors = [DOUGH_LOW + (DOUGH_HIGH - DOUGH_LOW) * np.clip(pts[0][:, 1:2] / 0.15, 0, 1)]
    radius = [np.full(len(pts[0]), 0.006)]
    if tool_pos is not None and tool_quat is not None:
        rs = roller_surface(tool_pos, tool_quat)
        pts.append(rs)
        shade = 0.7 + 0.3 * np.clip((rs[:, 1:2] - tool_pos[1]) / ROLLER_RADIUS, -1, 1)
        colors.append(ROLLER_COLOR * shade)
        radius.append(np.full(len(rs), 0.012))
    allp, allc, allr = np.concatenate(pts), np.concatenate(colors), np.concatenate(radius)
    px, depth = cam.to_pixels(allp, size)
    pix_r = np.maximum(1.0, allr * cam.focal * size * 0.5 / np.maximum(depth, 1e-6))
    for i in np.argsort(-depth):
        cx, cy, r = px[i, 0], px[i, 1], pix_r[i]
        c = tuple(int(v) for v in np.clip(allc[i], 0, 255))
        draw.ellipse([cx - r, cy - r, cx + r, cy + r], fill=c)
    if config is not None:  # target disc outline, top and bottom rims
        g, R = config.target_center, config.disc_radius
        phi = np.linspace(0, 2 * math.pi, 64)
        for y in (0.0, DISC_THICKNESS):
            rim = np.stack([g[0] + R * np.cos(phi), np.full_like(phi, y), g[2] + R * np.sin(phi)], 1)
            pr, _ = cam.to_pixels(rim, size)
            draw.line([tuple(p) for p in pr], fill=TARGET_COLOR, width=1)
    if text:
        draw.text((4, 4), text, fill=(30, 30, 30))
    return np.asarray(img, dtype=np.uint8)


def write_video(frames: Sequence[np.ndarray], path: str | Path, fps: int = 10) -> Path:
    """Write frames (H,W,3) uint8 to ``path`` (.mp4 via imageio-ffmpeg, .gif via PIL). Returns the
    path written: if MP4 writing fails the frames go to a GIF next to it (with a warning)."""
    path = Path(path)
    if len(frames) == 0:
        raise ValueError("no frames to write")
    path.parent.mkdir(parents=True, exist_ok=True)
    suffix = path.suffix.lower()
    if suffix not in (".mp4", ".gif"):
        raise ValueError(f"video path must end in .mp4 or .gif, got {path.name!r}")
    if suffix == ".mp4":
        try:
            import imageio.v2 as imageio

            with imageio.get_writer(path, fps=fps, codec="libx264", macro_block_size=1,
                                    ffmpeg_log_level="error") as w:
                for f in frames:
                    w.append_data(np.asarray(f, dtype=np.uint8))
            return path
        except Exception as e:  # noqa: BLE001 - any ffmpeg failure falls back to GIF
            warnings.warn(f"MP4 writing failed ({e}); writing a GIF instead", stacklevel=2)
            path = path.with_suffix(".gif")
    images = [Image.fromarray(np.asarray(f, dtype=np.uint8)) for f in frames]
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    return path
