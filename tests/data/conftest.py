"""Fixtures of the data-layer tests."""

from __future__ import annotations

from pathlib import Path

import pytest
from demo_helpers import N_REF

from doughlab.data import generate_episodes
from doughlab.data.synthetic import synthetic_episode, synthetic_jobs


@pytest.fixture(scope="session")
def reference_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An uninterrupted, inline generation of ``synthetic_jobs(N_REF)`` (tests must not modify it)."""
    path = tmp_path_factory.mktemp("ref") / "demos"
    out = generate_episodes(path, synthetic_jobs(N_REF), synthetic_episode, progress=False)
    assert out["written"] == N_REF
    return path
