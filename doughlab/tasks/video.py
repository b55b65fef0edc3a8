"""Record an episode of the env as a video (MP4/GIF) from an action sequence."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from doughlab.tasks.configs import TaskConfig, load_config
from doughlab.tasks.presets import Preset, get_preset
from doughlab.tasks.render import write_video


def load_actions(source: str | Path | np.ndarray, config: TaskConfig, preset: str | Preset) -> np.ndarray:
    """Actions (T,3) from an array, ``scripted``/``noop``, or a file: .npy, .json (list of triples or
    {"actions": ...}), or text/CSV (T rows of 3 numbers)."""
    import json

    if isinstance(source, np.ndarray):
        a = source
    elif str(source) in ("scripted", "noop"):
        from doughlab.tasks.scripted import scripted_actions

        p = get_preset(preset)
        a = scripted_actions(config, p) if str(source) == "scripted" else np.zeros((p.horizon, 3))
    else:
        path = Path(source)
        if not path.is_file():
            raise FileNotFoundError(f"actions file {path} does not exist (or pass 'scripted' / 'noop')")
        if path.suffix == ".npy":
            a = np.load(path)
        elif path.suffix == ".json":
            d = json.loads(path.read_text())
            a = np.asarray(d["actions"] if isinstance(d, dict) else d, dtype=float)
        else:
            a = np.loadtxt(path, delimiter="," if path.suffix == ".csv" else None, ndmin=2)
    a = np.asarray(a, dtype=float)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"actions must be a (T, 3) array, got shape {a.shape}")
    return a


def record_episode(config: TaskConfig | str | dict, actions: np.ndarray, path: str | Path,
                   preset: str | Preset = "quick", fps: int = 10, size: int = 256,
                   device: str | None = "cpu") -> tuple[Path, dict[str, Any]]:
    """Run the env on ``config`` with actions (T',3), T' ≤ T, render every step and write a video.

    Returns the path written (a GIF if MP4 failed) and the last step's info (loss terms, normalized
    EMD when the episode reached the horizon).
    """
    from doughlab.tasks.env import RollDoughEnv

    cfg = load_config(config)
    p = get_preset(preset)
    a = np.asarray(actions, dtype=float)
    if len(a) > p.horizon:
        raise ValueError(f"{len(a)} actions exceed the preset's horizon {p.horizon}")
    env = RollDoughEnv(preset=p, config=cfg, render_mode="rgb_array", device=device, render_size=size,
                       info_emd_every_step=False)
    _, info = env.reset(seed=0)
    frames = [env.render()]
    for act in a:
        _, _, term, trunc, info = env.step(act)
        frames.append(env.render())
        if term:
            break
    if "normalized_emd" not in info:
        info.update(env._emd_info(env._positions()))
    return write_video(frames, path, fps=fps), info
