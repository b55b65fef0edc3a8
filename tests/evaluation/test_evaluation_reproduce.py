"""``doughlab reproduce --preset tiny`` end to end: interrupted, resumed, rerun; every artifact checked.

The run uses the tiny preset shrunk by the documented ``--set`` knob (TEST_SETTINGS) so that it takes
about two minutes on two cores; the assertions are those of the full tiny run.
"""

from __future__ import annotations

import csv
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest
from PIL import Image

from doughlab.evaluation.reproduce import LABELS, METHODS
from doughlab.policies import DEFAULT_SETTING

TEST_SETTINGS = ["demo_episodes=4", "train_steps=60", "heldout_configs=3", "train_configs=3", "sac_steps=250",
                 "expert_iterations=4", "videos=1", "contact_configs=2"]


def _cmd(out: Path) -> list[str]:
    args = [sys.executable, "-m", "doughlab.cli.main", "reproduce", "--preset", "tiny", "--seeds", "1",
            "--out", str(out), "--workers", "2", "--quiet"]
    for s in TEST_SETTINGS:
        args += ["--set", s]
    return args


def _run(out: Path, timeout: float = 1800) -> subprocess.CompletedProcess:
    """The study at the test sizes (about 3 min on 2 idle cores; the timeout only guards against a hang)."""
    return subprocess.run(_cmd(out), capture_output=True, text=True, timeout=timeout)


def _snapshot(root: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(root)): (p.stat().st_mtime_ns, p.stat().st_size) for p in root.rglob("*") if p.is_file()}


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> dict:
    out = tmp_path_factory.mktemp("reproduce") / "run"
    # 1. start, and interrupt (Ctrl-C) as soon as the first training run is finished
    # Ctrl-C's default action even when the tests themselves run with SIGINT ignored (nohup, `cmd &` in a script)
    proc = subprocess.Popen(_cmd(out), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.time() + 400
    try:
        while time.time() < deadline and proc.poll() is None:
            if list((out / "train").glob("*/seed0/DONE.json")):
                break
            time.sleep(0.2)
        assert proc.poll() is None, f"the run ended before it could be interrupted:\n{proc.stdout.read()}"
        os.killpg(proc.pid, signal.SIGINT)
        proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    interrupted = {"done": {p.parent.parent.name: p.read_text() for p in (out / "train").glob("*/seed0/DONE.json")},
                   "snapshot": _snapshot(out)}
    assert not (out / "results.json").exists()
    # 2. rerun: resumes and finishes
    r = _run(out)
    assert r.returncode == 0, r.stdout + r.stderr
    after = _snapshot(out)
    # 3. rerun again: everything is complete, nothing is rewritten
    r3 = _run(out)
    assert r3.returncode == 0, r3.stdout + r3.stderr
    return {"out": out, "interrupted": interrupted, "after": after, "after_rerun": _snapshot(out), "stdout": r.stdout}


@pytest.mark.slow
def test_interrupted_run_resumed_without_redoing_finished_work(run_dir):
    out, before = run_dir["out"], run_dir["interrupted"]
    assert before["done"], "no training run had finished before the interruption"
    for method, text in before["done"].items():  # finished training runs were not redone
        marker = f"train/{method}/seed0/DONE.json"
        assert (out / marker).read_text() == text
        assert run_dir["after"][marker] == before["snapshot"][marker]
    demo_files = [k for k in before["snapshot"] if k.startswith("demos/")]
    assert demo_files and all(run_dir["after"][k] == before["snapshot"][k] for k in demo_files)
    # a third run finds everything complete and rewrites nothing but its progress and timing logs
    changed = {k for k, v in run_dir["after_rerun"].items() if run_dir["after"].get(k) != v}
    assert changed <= {"progress.json", "timings.json"}, changed
    timings = json.loads((out / "timings.json").read_text())
    assert len(timings["runs"]) == 3 and "evaluate" in timings["runs"][1]["stages"]
    assert not [p for p in out.rglob(".*partial*") if "demos" not in p.parts]


@pytest.mark.slow
def test_results_table_has_every_method_with_finite_scores(run_dir):
    out = run_dir["out"]
    res = json.loads((out / "results.json").read_text())
    assert set(METHODS) <= set(res)
    for m in METHODS:
        for key in ("heldout_mean", "heldout_std", "train_mean", "train_std"):
            v = res[m][key]
            assert isinstance(v, float) and np.isfinite(v) and -1.0 <= v <= 1.0, (m, key, v)
        assert res[m]["heldout_n"] == 3 and res[m]["train_n"] == 3
        lo, hi = res[m]["heldout_ci95"]
        assert lo <= res[m]["heldout_mean"] <= hi
    assert res["expert"]["heldout_mean"] > 0.3  # trajectory optimisation moves the dough onto the target
    assert res["ibc-langevin"]["paper_mean"] == 0.65 and res["bc-gaussian"]["paper_mean"] is None
    rows = list(csv.DictReader((out / "results.csv").open()))
    assert {r["method"] for r in rows} == set(METHODS)
    md = (out / "results.md").read_text()
    for m in METHODS:
        assert re.search(rf"^\| {re.escape(LABELS[m])} \| -?\d\.\d\d ± \d\.\d\d \|", md, re.M), m
    assert res["scripted"]["heldout_mean"] > 0.1
    meta = res["_meta"]
    assert meta["seeds"] == 1 and meta["demo_episodes"] == 4 and meta["demo_configs"] == 4  # coverage first
    assert meta["setting"]["name"] == DEFAULT_SETTING and meta["paper_setting"] == "single-frame"
    assert meta["wall_time_s"] > 0 and set(meta["stage_times_s"]) >= {"demos", "train", "evaluate"}
    assert re.search(rf"wall time {meta['wall_time_s'] / 60:.1f} min over {meta['invocations']} invocation", md)
    assert {"bc@single-frame", "ibc-langevin@single-frame", "diffusion"} <= set(METHODS)
    run = json.loads((out / "run.json").read_text())
    from doughlab.tasks.ceiling import score_ceiling
    from doughlab.tasks.configs import load_config

    held = [load_config(n) for n in run["eval_configs"]["heldout"]]
    ceiling = meta["score_ceiling"]
    assert 0.5 < ceiling["heldout"] < 1 and 0.5 < ceiling["train"] < 1 and ceiling["draws"] == 4
    assert ceiling["heldout"] == pytest.approx(score_ceiling(held, "tiny", 4)["mean"], abs=1e-4)
    assert f"scores {ceiling['heldout']:.2f} on these held-out configurations" in md
    assert f"; SAC: {run['sac_steps']} environment steps." in md
    assert run["machine"]["cpu_count"] >= 1 and run["settings"]["demo_episodes"] == 4
    pairs = {(c["a"], c["b"], c["split"]): c for c in res["_comparisons"]}
    lang_bc = pairs[("ibc-langevin", "bc", "heldout")]
    diff = res["ibc-langevin"]["heldout_mean"] - res["bc"]["heldout_mean"]  # same configurations and seed
    assert lang_bc["n"] == 3 and abs(lang_bc["mean"] - diff) < 1e-9
    assert ("bc", "bc@single-frame", "heldout") in pairs and ("bc", "scripted", "train") in pairs
    assert "Paired differences" in md
    scores = json.loads((out / "per_config_scores.json").read_text())
    assert set(METHODS) <= set(scores) and len(scores["bc"]["heldout"]["0"]) == 3


@pytest.mark.slow
def test_expert_on_demonstrated_configurations_replays_the_demonstrations(run_dir):
    from doughlab.data import DemoStore

    out = run_dir["out"]
    with DemoStore(out / "demos", mode="r") as st:
        scores = {st.meta(i)["config_name"]: st.meta(i)["expert_score"] for i in range(st.n_episodes)}
    recs = json.loads((out / "eval" / "expert" / "seed0" / "train" / "per_config.json").read_text())
    chosen = json.loads((out / "eval_configs.json").read_text())
    replayed = [r for r in recs if r["config"] in scores]
    assert replayed and len(replayed) == len(chosen["train_demonstrated"])
    for r in replayed:
        assert r["agent_info"]["plan_source"] == "demos" and r["score"] == scores[r["config"]]


@pytest.mark.slow
def test_figures_videos_and_report(run_dir):
    out = run_dir["out"]
    for name in ("heatmap.png", "heatmap_all.png", "contact_sheet.png", *[f"heatmap_{m}.png" for m in METHODS]):
        with Image.open(out / name) as im:
            im.load()
            assert im.size[0] > 300 and im.size[1] > 200, name
    # the heatmap shows coloured markers, not an empty axis
    img = np.asarray(Image.open(out / "heatmap.png").convert("RGB")).astype(int)
    assert (np.abs(img - img.mean(-1, keepdims=True)).sum(-1) > 60).sum() > 500
    videos = sorted((out / "rollouts").iterdir())
    assert {v.name.split("_heldout")[0] for v in videos} == set(METHODS) | {"scripted"}
    for v in videos:
        frames = iio.imread(v)
        assert frames.shape[0] == 11 and frames.shape[-1] == 3 and frames.std() > 5, v.name
    html = (out / "report.html").read_text()
    links = re.findall(r"(?:src|href)='([^']+)'", html)
    assert "heatmap.png" in links and "contact_sheet.png" in links and any(x.startswith("rollouts/") for x in links)
    for link in links:
        assert (out / link).is_file(), link
    assert "Timings" in html and "Machine" in html and "IBC (Langevin)" in html


def test_training_runs_record_the_steps_they_ran(run_dir):
    """DONE.json and the report give each imitation run's steps run and its budget (from its training log)."""
    out = run_dir["out"]
    from doughlab.evaluation.methods import REGISTRY

    imitation = sorted(m for m in METHODS if REGISTRY[m].train == "imitation")
    assert len(imitation) == 10  # five learners in two settings
    logs = [out / "train" / m / "seed0" / "train_log.json" for m in imitation]
    for log_path in logs:
        log, done = json.loads(log_path.read_text()), json.loads((log_path.parent / "DONE.json").read_text())
        budget = log["train_config"]["steps"]
        assert done["budget_steps"] == budget == 60, log_path  # train_steps=60, no plateau stop at tiny
        assert done["steps"] == (log.get("plateau_stop") or {}).get("step", budget)
    assert "60 of 60" in (out / "report.html").read_text()
    # the convergence summary of every imitation learner, from the same logs
    res = json.loads((out / "results.json").read_text())
    for m in imitation:
        log = json.loads((out / "train" / m / "seed0" / "train_log.json").read_text())
        t = res[m]["training"]
        assert t["runs"] == 1 and t["plateau"] == 0, m  # no plateau stop at tiny
        steps, best = log["val"][-1]["step"], log["best"]["step"]  # tiny ends with a validation at its budget
        at_end = best > steps - (log["val"][1]["step"] - log["val"][0]["step"])
        assert t["per_seed"]["0"]["best_at_end"] == at_end and t["budget_bound"] == int(at_end), m
    assert "training" not in res["expert"]
    assert "Did the budget suffice" in (out / "results.md").read_text()
    assert "Did the budget suffice?" in (out / "report.html").read_text()


def test_publish_copies_the_small_outputs_with_their_hashes(run_dir, tmp_path):
    import hashlib

    from typer.testing import CliRunner

    from doughlab.cli.main import app
    from doughlab.evaluation.publish import REQUIRED

    out, dest = run_dir["out"], tmp_path / "docs"
    dest.mkdir()
    (dest / "budget.png").write_bytes(b"an older figure")  # made by another command: kept, not deleted
    r = CliRunner().invoke(app, ["publish", str(out), str(dest)])
    assert r.exit_code == 0, r.output
    manifest = json.loads((dest / "published.json").read_text())
    assert set(REQUIRED) <= set(manifest["files"]) and "heatmap.png" in manifest["files"]
    own = [n for n in manifest["files"] if n.startswith("heatmap_") and n != "heatmap_all.png"]
    assert own == [] and "heatmap_all.png" in manifest["files"] and not (dest / "train").exists()
    for name, digest in manifest["files"].items():
        assert (dest / name).read_bytes() == (out / name).read_bytes(), name
        assert hashlib.sha256((dest / name).read_bytes()).hexdigest() == digest
    assert manifest["kept"] == ["budget.png"] and (dest / "budget.png").read_bytes() == b"an older figure"
    assert "kept from before" in r.output and manifest["study"]["seeds"] == 1
    r = CliRunner().invoke(app, ["publish", str(out), str(tmp_path / "all"), "--all-heatmaps"])
    assert r.exit_code == 0 and (tmp_path / "all" / f"heatmap_{METHODS[0]}.png").is_file()
    # a directory that is not a finished run: one line, nothing written
    (tmp_path / "half").mkdir()
    (tmp_path / "half" / "settings.json").write_text("{}")
    r = CliRunner().invoke(app, ["publish", str(tmp_path / "half"), str(tmp_path / "x")])
    assert r.exit_code == 2 and "has not finished its report" in r.output and not (tmp_path / "x").exists()
    r = CliRunner().invoke(app, ["publish", str(tmp_path), str(tmp_path / "x")])
    assert r.exit_code == 2 and "not a reproduce run" in r.output


@pytest.mark.slow
def test_a_later_seed_run_elsewhere_merges_into_the_study(run_dir, tmp_path):
    """``--first-seed 1`` on a copy of the demonstrations trains and evaluates seed 1 only; ``merge`` joins it with
    the study's seed 0 and reproduces both parts' own numbers."""
    import shutil

    from doughlab.evaluation.merge import merge_studies

    out, part = run_dir["out"], tmp_path / "seed1"
    shutil.copytree(out / "demos", part / "demos")
    shutil.copy(out / "settings.json", part / "settings.json")
    r = subprocess.run(_cmd(part) + ["--first-seed", "1"], capture_output=True, text=True, timeout=1800)
    assert r.returncode == 0, r.stdout + r.stderr
    assert {p.name for p in (part / "train" / "bc").iterdir()} == {"seed1"}
    one = json.loads((part / "results.json").read_text())
    assert one["bc"]["seeds"] == [1] and one["expert"]["seeds"] == [0]
    merged = merge_studies([out, part], tmp_path / "merged")
    zero = json.loads((out / "results.json").read_text())
    for m in ("bc", "ibc-dfo", "ibc-langevin"):
        row = merged["methods"][m]
        assert row["seeds"] == [0, 1], m
        assert row["per_seed"]["0"] == zero[m]["per_seed"]["0"] and row["per_seed"]["1"] == one[m]["per_seed"]["1"]
        assert row["heldout_mean"] == pytest.approx(np.mean([zero[m]["per_seed"]["0"]["heldout_mean"],
                                                             one[m]["per_seed"]["1"]["heldout_mean"]]))
    drift = json.loads((tmp_path / "merged" / "run.json").read_text())["seedless_max_abs_diff"]
    assert set(drift) == {"expert", "scripted"} and max(drift.values()) < 1e-6  # the same episodes again
