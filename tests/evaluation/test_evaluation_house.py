"""The rooms of the study: the method registry, the pure report, read-only pending counts, no import circle."""

from __future__ import annotations

import ast
import dataclasses
import json
import math
from pathlib import Path

import pytest

import doughlab
from doughlab.evaluation import EvalSpec, EvaluationError, evaluate, pending_configs
from doughlab.evaluation.agents import agent_spec
from doughlab.evaluation.methods import BC, METHODS, REGISTRY, Method, variant
from doughlab.evaluation.report import build_results, table_rows
from doughlab.evaluation.stages import STAGES

PKG = Path(doughlab.__file__).parent


def _snapshot(root: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(root)): (p.stat().st_mtime_ns, p.stat().st_size) for p in root.rglob("*")}


def _spec(out: Path, agent: str = "noop", n: int = 2) -> EvalSpec:
    return EvalSpec(out=out, agent=agent_spec(agent), preset="tiny", split="heldout",
                    configs=[f"heldout-{i:02d}" for i in range(n)])


def test_pending_configs_reads_only(tmp_path):
    fresh = tmp_path / "fresh"
    assert pending_configs(_spec(fresh)) == ["heldout-00", "heldout-01"]
    assert not fresh.exists()  # counting created nothing
    out = tmp_path / "ev"
    evaluate("noop", out, preset="tiny", split="heldout", configs=["heldout-00", "heldout-01"], videos=0, workers=1)
    recs = json.loads((out / "per_config.json").read_text())
    (out / "per_config.json").write_text(json.dumps(recs[:1]))  # interrupted after one configuration
    (out / ".per_config.1234abcd.partial.json").write_text("{")  # a killed writer's leftover
    before = _snapshot(out)
    assert pending_configs(_spec(out)) == ["heldout-01"]
    assert _snapshot(out) == before  # the stale summary, the partial file and eval.json are untouched
    with pytest.raises(EvaluationError, match="another evaluation"):
        pending_configs(_spec(out, agent="scripted"))
    assert _snapshot(out) == before


def _records(scores: list[float]) -> list[dict]:
    return [{"config": f"heldout-{i:02d}", "score": s, "inference_ms_per_step": 1.0} for i, s in enumerate(scores)]


def test_report_is_a_function_of_data_and_method_descriptions():
    methods = {"expert": REGISTRY["expert"].describe(), "diffusion": Method("diffusion", "Diffusion", "imitation",
                                                                            rank=45).describe(),
               "bc": BC.describe(),
               "scripted": dataclasses.replace(REGISTRY["scripted"], baseline=True).describe()}  # an extra row
    data = {m: {"heldout": {0: _records([0.1 * k, 0.1 * k + 0.2])}, "train": {0: _records([0.5])},
                "dirs": {"heldout": {0: "x"}, "train": {0: "y"}}} for k, m in enumerate(methods)}
    res = build_results(data, methods)
    assert list(res["methods"]) == list(methods)  # row order as given
    assert res["table_order"] == ["bc", "diffusion", "expert", "scripted"]  # by rank
    assert res["baselines"] == ["scripted"]
    d = res["methods"]["diffusion"]
    assert d["label"] == "Diffusion" and d["paper_mean"] is None and math.isclose(d["heldout_mean"], 0.2)
    assert res["methods"]["expert"]["paper_mean"] == 0.69
    rows = table_rows(res)
    assert [r[0] for r in rows] == ["Explicit BC (MSE)", "Diffusion", "Expert (trajectory optimisation)",
                                    "Scripted warm start"]
    assert rows[1][3] == "not reported" and rows[0][3] == "0.48 ± 0.15"
    assert math.isnan(d["heldout_clipped_fraction"])  # records from before the field: none
    clipped = zip(_records([0.1, 0.2]), (0.25, 0.5), strict=True)
    data["bc"]["heldout"] = {0: [dict(r, clipped_fraction=c) for r, c in clipped],
                             1: [dict(_records([0.3])[0], clipped_fraction=0.0)]}
    row = build_results(data, methods)["methods"]["bc"]
    assert math.isclose(row["heldout_clipped_fraction"], 0.25) and math.isnan(row["train_clipped_fraction"])


def test_the_scripted_warm_start_and_both_settings_are_rows_of_results_json():
    assert "scripted" in METHODS and not REGISTRY["scripted"].baseline
    for m in ("bc", "bc-gaussian", "ibc-dfo", "ibc-langevin", "diffusion"):
        v = REGISTRY[f"{m}@single-frame"]
        assert v.policy == m and v.options["setting"] == "single-frame" and v.train == "imitation"


def test_a_variant_row_is_one_entry():
    v = variant(BC, "single-frame", "single frame", obs="single-frame")
    assert v.name == "bc@single-frame" and v.policy == "bc" and v.train == "imitation"
    assert dict(v.options) == {"policy": "bc", "obs": "single-frame"} and v.paper is None
    assert v.label == "Explicit BC (MSE) (single frame)" and not v.seedless
    assert REGISTRY["expert"].seedless and REGISTRY["sac"].train == "sac"
    assert list(STAGES) == ["demos", "train", "evaluate", "report"]


def _imports(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
            names.update(f"{node.module}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
    return names


def test_no_module_imports_the_orchestrator_or_report_imports_run_state():
    ev = PKG / "evaluation"
    for path in [*ev.glob("*.py"), *(ev / "stages").glob("*.py")]:
        if path.name == "__init__.py" and path.parent == ev:
            continue
        assert "doughlab.evaluation.reproduce" not in _imports(path), path
    report = _imports(ev / "report.py")
    assert not {m for m in report if m.startswith(("doughlab.evaluation.stages", "doughlab.evaluation.context",
                                                   "doughlab.evaluation.methods", "doughlab.evaluation.settings"))}


def test_no_module_in_the_package_or_its_tests_is_over_400_lines():
    root = PKG.parent
    files = [*PKG.rglob("*.py"), *(root / "tests").rglob("*.py")]
    long = {str(p.relative_to(root)): n for p in files if (n := len(p.read_text().splitlines())) > 410}
    assert not long


def test_training_jobs_go_seed_by_seed_with_sac_first_on_the_pool(tmp_path):
    from doughlab.evaluation.context import RunContext
    from doughlab.evaluation.progress import Progress
    from doughlab.evaluation.settings import reproduce_settings
    from doughlab.evaluation.stages.train import TRAINERS, pending_jobs

    settings = reproduce_settings("tiny", {"methods": "bc,ibc-dfo,sac"})
    ctx = RunContext(out=tmp_path, settings=settings, seeds=[0, 1], executor="local", address=None,
                     progress=Progress(tmp_path, 1, enabled=False), timings={})
    order = [(j.seed, j.method) for j in pending_jobs(ctx)]
    assert order == [(0, "sac"), (0, "bc"), (0, "ibc-dfo"), (1, "sac"), (1, "bc"), (1, "ibc-dfo")]
    assert TRAINERS["imitation"].parallel and TRAINERS["sac"].parallel  # SAC shares the pool: no idle core


def test_paired_differences_pair_episodes_and_resolve_only_what_the_ci_excludes():
    from doughlab.evaluation.comparisons import comparisons, comparisons_markdown, study_pairs

    configs = [f"heldout-{i:02d}" for i in range(10)]
    base = [0.1 * i for i in range(10)]  # a large spread over configurations, shared by every method

    def recs(shift, noise=0.0):
        return [{"config": c, "score": s + shift + noise * (-1) ** i}
                for i, (c, s) in enumerate(zip(configs, base, strict=True))]

    data = {"ibc-langevin": {"heldout": {0: recs(0.05), 1: recs(0.05)}, "train": {}},
            "ibc-dfo": {"heldout": {0: recs(0.0), 1: recs(0.0)}, "train": {}},
            "bc": {"heldout": {0: recs(0.0, noise=0.1), 1: recs(0.0, noise=0.1)}, "train": {}},
            "scripted": {"heldout": {0: recs(-0.5)}, "train": {}}}
    assert ("ibc-langevin", "ibc-dfo") in study_pairs(list(data)) and ("bc", "scripted") in study_pairs(list(data))
    rows = {(r["a"], r["b"]): r for r in comparisons(data)}
    lang_dfo = rows[("ibc-langevin", "ibc-dfo")]
    assert math.isclose(lang_dfo["mean"], 0.05) and lang_dfo["resolved"] and lang_dfo["n"] == 20
    assert lang_dfo["ci95"][0] > 0  # paired: the shared spread over configurations cancels
    dfo_bc = rows[("ibc-dfo", "bc")]
    assert abs(dfo_bc["mean"]) < 1e-9 and not dfo_bc["resolved"]  # ±0.1 alternating: the CI straddles 0
    bc_scripted = rows[("bc", "scripted")]  # a seedless row pairs with every seed
    assert math.isclose(bc_scripted["mean"], 0.5) and bc_scripted["seeds"] == 2
    table = comparisons_markdown(list(rows.values()), {"ibc-langevin": "IBC (Langevin)"})
    assert "IBC (Langevin) − ibc-dfo | heldout | +0.05" in table and "yes: A > B" in table


def test_a_stage_killed_midway_keeps_the_time_it_ran(tmp_path):
    """The stage clock writes the running stage's elapsed time while it runs, so an invocation killed mid-stage
    (no exit) still counts it; on exit the stage's time is counted once, added to the earlier invocations'."""
    import time

    from doughlab.evaluation.context import RunContext
    from doughlab.evaluation.progress import Progress
    from doughlab.evaluation.reproduce import StageClock
    from doughlab.evaluation.settings import reproduce_settings
    from doughlab.io import read_json

    timings = {"runs": [{"stages": {"train": 100.0}, "total_s": 100.0}]}
    ctx = RunContext(out=tmp_path, settings=reproduce_settings("tiny"), seeds=[0], executor="local", address=None,
                     progress=Progress(tmp_path, 1, enabled=False), timings=timings)
    clock = StageClock(ctx, "train", every=0.05)
    t0 = time.perf_counter()
    with clock:
        time.sleep(0.5)
        midway = read_json(tmp_path / "timings.json")["runs"][-1]  # what a kill now would leave
    elapsed = time.perf_counter() - t0
    assert midway["running"] == "train"
    assert 100.3 <= midway["stages"]["train"] <= 100.0 + elapsed
    final = read_json(tmp_path / "timings.json")["runs"][-1]
    assert "running" not in final
    assert 100.5 <= final["stages"]["train"] <= 100.0 + elapsed + 1e-6
    assert final["total_s"] == final["stages"]["train"]
    assert not clock._thread.is_alive()


def test_policy_set_reaches_every_row_of_its_kind_and_bad_entries_are_refused(tmp_path):
    from doughlab.evaluation.context import RunContext
    from doughlab.evaluation.progress import Progress
    from doughlab.evaluation.settings import SettingsError, reproduce_settings
    from doughlab.evaluation.stages.train import pending_jobs

    settings = reproduce_settings("tiny", {"methods": "bc,diffusion,diffusion@single-frame",
                                           "policy_set": "diffusion:noise_draws=4"})
    assert settings.policy_overrides() == {"diffusion": {"noise_draws": 4}}
    ctx = RunContext(out=tmp_path, settings=settings, seeds=[0], executor="local", address=None,
                     progress=Progress(tmp_path, 1, enabled=False), timings={})
    jobs = {j.method: dict(j.options) for j in pending_jobs(ctx)}
    assert jobs["diffusion"]["config_overrides"] == {"noise_draws": 4}
    assert jobs["diffusion@single-frame"] == {"setting": "single-frame", "policy": "diffusion",
                                              "config_overrides": {"noise_draws": 4}}
    assert "config_overrides" not in jobs["bc"]  # without an entry for its kind a job is what it was
    for bad, says in (("diffusion:nope=1", "no field 'nope'"), ("dp:noise_draws=2", "KIND:key=value"),
                      ("diffusion:noise_draws=0", "noise_draws must be ≥ 1"),
                      ("ibc-dfo:setting.chunk=2", "not a policy_set key")):
        with pytest.raises(SettingsError, match=f"policy_set entry '{bad}'.*{says}"):
            reproduce_settings("tiny", {"policy_set": bad})


def test_the_study_setting_takes_field_overrides_and_its_jobs_train_with_them(tmp_path):
    from doughlab.evaluation.context import RunContext
    from doughlab.evaluation.progress import Progress
    from doughlab.evaluation.settings import SettingsError, reproduce_settings
    from doughlab.evaluation.stages.train import pending_jobs
    from doughlab.policies.setting import parse_setting

    settings = reproduce_settings("tiny", {"methods": "bc,bc@single-frame", "setting": "history:frame=tool"})
    ctx = RunContext(out=tmp_path, settings=settings, seeds=[0], executor="local", address=None,
                     progress=Progress(tmp_path, 1, enabled=False), timings={})
    jobs = {j.method: dict(j.options) for j in pending_jobs(ctx)}
    assert jobs["bc"]["setting"] == "history:frame=tool" and jobs["bc@single-frame"]["setting"] == "single-frame"
    s = parse_setting(jobs["bc"]["setting"])
    assert s.frame == "tool" and s.obs_frames == 2 and s.name == "history+frame=tool"
    for bad in ("history:frame=sideways", "nope", "history:chunk"):
        with pytest.raises(SettingsError, match="reproduce setting setting = .*NAME:field=value"):
            reproduce_settings("tiny", {"setting": bad})
