"""What a perfect episode scores: the normalized EMD of the target disc filled by *other* particles.

The target's own particles score exactly 1, but a rolled dough never consists of them: its particles are the
sphere's, moved. A final state that fills the disc exactly — uniform, of the same count, independent of the
target's draw — still scores below 1, because the exact EMD between two finite samples of one distribution is
not 0 (it shrinks as the subsample grows, roughly as k^(−1/3) in 3-D). :func:`perfect_disc_scores` scores such
states exactly as the env scores an episode's final state (the preset's particle count, EMD subsample size
and the configuration's seed), so its mean is the ceiling that a score can be read against.
"""

from __future__ import annotations

import numpy as np

from doughlab.tasks.configs import DISC_THICKNESS, TaskConfig
from doughlab.tasks.metric import emd, normalized_emd
from doughlab.tasks.presets import Preset, get_preset
from doughlab.tasks.scene import dough_particles, sample_disc, target_particles


def perfect_disc_scores(config: TaskConfig, preset: str | Preset = "quick", draws: int = 4, seed: int = 0,
                        emd_samples: int | None = None) -> np.ndarray:
    """Normalized EMD ``(draws,)`` of ``draws`` perfect final states of ``config``: the target disc (its centre,
    radius and thickness) filled uniformly by the preset's particle count, each draw seeded by ``seed`` and
    independent of the target's own particles. ``emd_samples`` overrides the preset's EMD subsample size."""
    if draws < 1:
        raise ValueError(f"draws must be ≥ 1, got {draws}")
    p = get_preset(preset) if isinstance(preset, str) else preset
    k = p.emd_samples if emd_samples is None else int(emd_samples)
    x0 = dough_particles(config, p.n_particles)
    target = target_particles(config, p.n_particles)
    d0 = emd(x0, target, k, config.seed)  # D(P0, Pg) as the env computes it
    centre = np.array([config.target_center[0], config.target_center[2]])
    rng = np.random.default_rng([seed, config.seed, 2])
    scores = []
    for _ in range(draws):
        disc = sample_disc(centre, config.disc_radius, DISC_THICKNESS, p.n_particles, rng)
        scores.append(normalized_emd(x0, disc, target, k, config.seed, d0=d0))
    return np.asarray(scores)


def score_ceiling(configs: list[TaskConfig], preset: str | Preset = "quick", draws: int = 4,
                  seed: int = 0) -> dict[str, object]:
    """``{"mean", "min", "max", "per_config": {name: mean over draws}}`` of :func:`perfect_disc_scores` over
    ``configs``: the score a perfect final state gets on them."""
    per = {c.name: float(perfect_disc_scores(c, preset, draws, seed).mean()) for c in configs}
    v = np.array(list(per.values()))
    return {"mean": float(v.mean()), "min": float(v.min()), "max": float(v.max()), "draws": draws,
            "per_config": per}
