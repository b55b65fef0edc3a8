"""Helpers of the data-layer tests (imported by name: tests/data is on sys.path under pytest)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from doughlab.data import DemoStore

N_REF = 12


def assert_same_store(a: str | Path, b: str | Path) -> None:
    """Same keys in the same order, same per-episode arrays (bitwise), meta, fingerprints and digests."""
    with DemoStore(a) as sa, DemoStore(b) as sb:
        assert sa.episode_keys == sb.episode_keys
        assert np.array_equal(sa.episode_ends, sb.episode_ends)
        assert sa.array_names == sb.array_names
        for i in range(sa.n_episodes):
            ea, eb = sa.episode(i), sb.episode(i)
            assert ea.digest == eb.digest
            assert ea.meta == eb.meta
            assert ea.fingerprint == eb.fingerprint
            for name in sa.array_names:
                assert ea.arrays[name].dtype == eb.arrays[name].dtype
                assert np.array_equal(ea.arrays[name], eb.arrays[name]), (i, name)
