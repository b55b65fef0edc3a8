"""Child process of the kill-and-resume tests: generate synthetic episodes, optionally dying mid-commit.

Usage: python _generate_child.py '{"store": ..., "n": 12, "delay": 0.0, "workers": 1,
                                   "crash": ["meta_written", 2] | null}'
"""

import json
import os
import signal
import sys

import doughlab.data.store as store_mod
from doughlab.data import generate_episodes
from doughlab.data.synthetic import synthetic_episode, synthetic_jobs
from doughlab.parallel import make_executor


def main() -> None:
    cfg = json.loads(sys.argv[1])
    if cfg.get("crash"):
        phase, index = cfg["crash"]

        def die(p: str, i: int) -> None:
            if p == phase and i == index:
                os.kill(os.getpid(), signal.SIGKILL)  # as abrupt as it gets: no cleanup, no flush

        store_mod._after_phase = die
    jobs = synthetic_jobs(cfg["n"], delay=cfg.get("delay", 0.0))
    with make_executor("local", workers=cfg.get("workers", 1)) as ex:
        generate_episodes(cfg["store"], jobs, synthetic_episode, ex, progress=False)


if __name__ == "__main__":
    main()
