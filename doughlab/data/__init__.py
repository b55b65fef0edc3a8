"""Demonstration data: a zarr store with atomic episodes, resumable parallel generation, a torch Dataset.

``EpisodeStore`` (store.py) holds episodes of any arrays with the atomic commit protocol (its format checks and
repair: format.py; one episode: episode.py); ``DemoStore`` (schema.py) is the rolling task's store, checked by
its schema ``DEMO_SCHEMA``; ``generate_episodes`` (generate.py) fills it from ``Job`` s on any executor of
:mod:`doughlab.parallel`; ``DemoDataset`` (dataset.py, imports torch) serves ``(obs, action)`` pairs.
``synthetic.py`` holds a cheap deterministic episode function for tests.
"""

from typing import Any

from doughlab.data.errors import DatasetError
from doughlab.data.format import FORMAT_VERSION, read_header
from doughlab.data.generate import EpisodeResult, GenerationError, Job, generate_episodes, job_fingerprint
from doughlab.data.schema import DEMO_SCHEMA, REQUIRED_ARRAYS, DemoStore, EpisodeSchema, config_name
from doughlab.data.store import Episode, EpisodeStore, episode_digest

__all__ = [
    "DEMO_SCHEMA", "FORMAT_VERSION", "REQUIRED_ARRAYS", "PAPER_ACTION_NOISE_STD", "DatasetError", "DemoDataset",
    "DemoStore", "Episode", "EpisodeResult", "EpisodeSchema", "EpisodeStore", "GenerationError", "Job",
    "config_name", "episode_digest", "generate_episodes", "job_fingerprint", "read_header",
]


def __getattr__(name: str) -> Any:  # DemoDataset imports torch: load it only when asked for
    if name in ("DemoDataset", "PAPER_ACTION_NOISE_STD"):
        from doughlab.data import dataset

        return getattr(dataset, name)
    raise AttributeError(f"module 'doughlab.data' has no attribute {name!r}")
