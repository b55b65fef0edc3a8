"""A history/chunk policy end to end at ``tiny``: warm-start demos, `train_from_store` with closed-loop
validation on held-out configurations, then `evaluate` through the runner (re-plans every `execute` steps)."""

from __future__ import annotations

import json
import math

import numpy as np

from doughlab.evaluation import evaluate
from doughlab.tasks import get_preset


def test_history_policy_trains_and_evaluates_closed_loop(tmp_path):
    import torch

    from doughlab.data import DemoStore
    from doughlab.data.demos import generate_demos
    from doughlab.expert import expert_settings
    from doughlab.policies import TrainConfig, get_setting, load_policy
    from doughlab.policies.data import train_from_store

    torch.set_num_threads(1)
    store = tmp_path / "demos"
    generate_demos(store, preset="tiny", episodes=4, workers=1, settings=expert_settings("tiny", iterations=0),
                   progress=False)
    with DemoStore(store) as st:
        assert all(st.meta(i)["expert_score"] == st.meta(i)["init_score"] for i in range(4))  # the warm start
    setting = get_setting("history", chunk=4, execute=3)
    cfg = TrainConfig(steps=12, batch_size=8, ckpt_every=6, progress=False, tensorboard=False)
    _, log = train_from_store("bc", store, tmp_path / "run", cfg, val_fraction=0.25, preset="tiny",
                              encoder="pointnet", setting=setting, val_rollouts=1)
    assert log["val_metric"].startswith("-normalized_emd") and log["val_rollouts"] == 1
    assert [v["step"] for v in log["val"]] == [6, 12]
    for v in log["val"]:  # the metric is minus the mean closed-loop score of the validation configuration
        assert v["metric"] == -v["score"] and len(v["scores"]) == 1 and -1 <= v["score"] < 1
    assert set(log["data"]["val_config_names"]).isdisjoint(log["data"]["train_configs"])
    assert load_policy(tmp_path / "run" / "best").setting == setting
    saved = json.loads((tmp_path / "run" / "train_log.json").read_text())
    assert saved["setting"]["chunk"] == 4 and saved["history"]

    s = evaluate(tmp_path / "run", tmp_path / "ev", preset="tiny", split="heldout", episodes=1, workers=1)
    assert s["n"] == 1 and s["n_failed"] == 0 and np.isfinite(s["score_mean"])
    rec = json.loads((tmp_path / "ev" / "per_config.json").read_text())[0]
    T = get_preset("tiny").horizon
    assert rec["steps"] == T
    assert rec["agent_info"]["replans"] == math.ceil(T / 3) and rec["agent_info"]["setting"] == setting.name
