"""The settings measurement (README "Observation and action settings"): which observation/action setting lets
the learners learn the rolling task, on a cheap testbed.

Data: a demo store (the study used the scripted warm-start plan of every training configuration at ``quick``,
``doughlab demos generate --iterations 0``). For each learner kind × setting: train on the store's training
configurations (split by configuration as ``doughlab train``), then roll out closed loop on the 10 held-out
configurations and a few training ones, next to the scripted plan on the same configurations. To fit a shared
2-core CPU, the clouds are subsampled to ``n_points`` (training and rollouts alike, a fixed seeded subset of the
env's resampled cloud) and the encoder is the plain PointNet; every run gets the same steps and batch size.

Run: ``python -m doughlab.policies.settings_study --data STORE --out docs/settings/study.json`` (resumable: runs
already in the JSON are kept).
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from doughlab.policies.data import load_demo_splits
from doughlab.policies.runner import rollout_scores
from doughlab.policies.setting import parse_setting
from doughlab.policies.train import ArrayDataset, TrainConfig, build_policy, train


def subsample(obs: dict[str, Any], n_points: int, seed: int = 0) -> dict[str, Any]:
    """The first ``n_points`` of a seeded permutation of every cloud's points (``points`` and ``goal``)."""
    out = dict(obs)
    for key in ("points", "goal"):
        x = obs[key]
        n = x.shape[-2]
        if n_points and n > n_points:
            idx = np.random.default_rng([seed, n]).permutation(n)[:n_points]
            out[key] = x[..., torch.as_tensor(idx) if isinstance(x, torch.Tensor) else idx, :]
    return out


def scripted_scores(configs: list[Any], preset: str) -> list[float]:
    """Final normalized EMD of the scripted press-and-roll plan, open loop, per configuration."""
    from doughlab.tasks import RollDoughEnv, get_preset, load_config, scripted_actions

    out = []
    for c in configs:
        cfg = load_config(c)
        env = RollDoughEnv(preset=preset, config=cfg)
        env.reset(seed=0)
        info: dict = {}
        for a in scripted_actions(cfg, get_preset(preset)):
            _, _, _, _, info = env.step(a)
        out.append(float(info["normalized_emd"]))
    return out


def run(data: str, out: str, kinds: list[str], settings: list[str], steps: int, batch_size: int, n_points: int,
        encoder: str, n_train_eval: int, seed: int, preset: str) -> dict:
    from doughlab.tasks import heldout_configs

    path = Path(out)
    result = json.loads(path.read_text()) if path.is_file() else {"runs": {}}
    heldout = [c.to_dict() for c in heldout_configs()]
    _, _, info = load_demo_splits(data, 0.1, seed)
    train_eval = [info["config_dicts"][n] for n in info["train_configs"][:n_train_eval]]
    result["meta"] = {"data": data, "steps": steps, "batch_size": batch_size, "n_points": n_points, "encoder": encoder,
                      "seed": seed, "preset": preset, "train_samples_single_frame": info["train_samples"],
                      "heldout_configs": [c["name"] for c in heldout],
                      "train_eval_configs": [c["name"] for c in train_eval],
                      "machine": "shared 2-core CPU (other jobs running), torch 1 thread"}
    if "scripted" not in result:
        result["scripted"] = {"heldout": scripted_scores(heldout, preset), "train": scripted_scores(train_eval, preset)}
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(result, indent=2))
    for kind in kinds:
        for name in settings:
            key = f"{kind}@{name}"
            if key in result["runs"]:
                continue
            setting = parse_setting(name)
            tr, _, inf = load_demo_splits(data, 0.1, seed, setting)
            tr = ArrayDataset(subsample(tr.obs, n_points, seed), tr.actions)
            torch.manual_seed(seed)
            policy = build_policy(kind, tr, preset, encoder, setting=setting)
            cfg = TrainConfig(steps=steps, batch_size=batch_size, seed=seed, ckpt_every=steps, tensorboard=False,
                              progress=False, log_every=max(1, steps // 20))
            t0 = time.perf_counter()
            log = train(policy, tr, None, path.parent / "runs" / key, cfg)
            t_train = time.perf_counter() - t0
            t0 = time.perf_counter()
            hs = rollout_scores(policy, heldout, preset, seed, lambda o: subsample(o, n_points, seed))
            ts = rollout_scores(policy, train_eval, preset, seed, lambda o: subsample(o, n_points, seed))
            result["runs"][key] = {
                "kind": kind, "setting": asdict(setting), "heldout": hs, "train": ts,
                "heldout_mean": float(np.mean(hs)), "train_mean": float(np.mean(ts)),
                "train_seconds": round(t_train, 1), "eval_seconds": round(time.perf_counter() - t0, 1),
                "loss_curve": [(h["step"], round(h["loss"], 5)) for h in log["history"]],
                "n_train_samples": len(tr)}
            path.write_text(json.dumps(result, indent=2))
            print(f"{key}: held-out {np.mean(hs):.3f}, train {np.mean(ts):.3f} "
                  f"(train {t_train:.0f} s)", flush=True)
    return result


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--kinds", default="bc,ibc-dfo")
    ap.add_argument("--settings", default="single-frame;history",
                    help="';'-separated settings, each NAME or NAME:field=value,... (e.g. history:chunk=1,execute=1)")
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--n-points", type=int, default=128)
    ap.add_argument("--encoder", default="pointnet")
    ap.add_argument("--train-eval", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--preset", default="quick")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    run(a.data, a.out, a.kinds.split(","), a.settings.split(";"), a.steps, a.batch_size, a.n_points, a.encoder,
        a.train_eval, a.seed, a.preset)


if __name__ == "__main__":
    main()
