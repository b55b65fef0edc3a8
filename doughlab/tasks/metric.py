"""The paper's metric: exact Earth Mover's Distance (POT ``ot.emd2``) and its normalised score.

D(P, Q) = exact optimal-transport cost between equal-size subsamples of two clouds with uniform weights
and Euclidean (not squared) cost, in PL length units. Subsamples are drawn without replacement with a
seeded generator; clouds with the same number of points share one index set (so identical clouds give
exactly 0). Default subsample size 1,024 (exact EMD costs ~0.1 s there, ~0.6 s at 2,000).

normalized EMD = (D(P₀, P_g) − D(P_T, P_g)) / D(P₀, P_g): 0 for a no-op, 1 for a perfect final state,
negative when the dough ends farther from the target than it started.
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict

import numpy as np
import ot
from scipy.spatial.distance import cdist

DEFAULT_EMD_SAMPLES = 1024


def _as_cloud(p, name: str) -> np.ndarray:
    if hasattr(p, "detach"):
        p = p.detach().cpu().numpy()
    a = np.asarray(p, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3 or len(a) == 0:
        raise ValueError(f"{name} must be a non-empty (N, 3) point cloud, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} contains NaN or inf")
    return a


def subsample_indices(n: int, k: int, seed: int) -> np.ndarray:
    """k distinct indices of range(n) (all of them, sorted, when k ≥ n), seeded."""
    if k >= n:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, size=k, replace=False))


def emd(p, q, n_samples: int = DEFAULT_EMD_SAMPLES, seed: int = 0) -> float:
    """Exact EMD between seeded subsamples of clouds p (N,3) and q (M,3) of size min(n_samples, N, M)."""
    a, b = _as_cloud(p, "p"), _as_cloud(q, "q")
    k = min(int(n_samples), len(a), len(b))
    if k < 1:
        raise ValueError(f"n_samples must be ≥ 1, got {n_samples}")
    ia = subsample_indices(len(a), k, seed)
    ib = ia if len(b) == len(a) else subsample_indices(len(b), k, seed + 1)
    cost = cdist(a[ia], b[ib])
    w = np.full(k, 1.0 / k)
    return float(ot.emd2(w, w, cost, numItermax=1_000_000))


_INITIAL_EMD: OrderedDict[tuple, float] = OrderedDict()
INITIAL_EMD_ENTRIES = 1024


def initial_emd(p, q, n_samples: int = DEFAULT_EMD_SAMPLES, seed: int = 0) -> float:
    """:func:`emd`, remembered per process by the clouds' exact bytes (the last :data:`INITIAL_EMD_ENTRIES`): for
    D(P₀, P_g), which every env built on a configuration asks for again — each closed-loop validation of a
    training run, each evaluation — at ≈ 0.14 s a call at ``quick``."""
    a, b = _as_cloud(p, "p"), _as_cloud(q, "q")
    key = (a.shape, b.shape, hashlib.blake2b(a.tobytes() + b.tobytes(), digest_size=16).digest(), int(n_samples),
           int(seed))
    if key in _INITIAL_EMD:
        _INITIAL_EMD.move_to_end(key)
        return _INITIAL_EMD[key]
    d = _INITIAL_EMD[key] = emd(a, b, n_samples, seed)
    while len(_INITIAL_EMD) > INITIAL_EMD_ENTRIES:
        _INITIAL_EMD.popitem(last=False)
    return d


def normalized_emd(initial, final, target, n_samples: int = DEFAULT_EMD_SAMPLES, seed: int = 0,
                   d0: float | None = None) -> float:
    """(D(P₀,P_g) − D(P_T,P_g)) / D(P₀,P_g) for clouds (N,3); ``d0`` reuses a computed D(P₀,P_g)."""
    if d0 is None:
        d0 = emd(initial, target, n_samples, seed)
    if d0 <= 0:
        raise ValueError("D(P0, Pg) is 0: the initial dough equals the target, the score is undefined")
    return (d0 - emd(final, target, n_samples, seed)) / d0
