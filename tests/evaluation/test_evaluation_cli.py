"""``doughlab evaluate`` / ``doughlab reproduce`` wiring and their error messages."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from doughlab.cli.main import app
from doughlab.evaluation import ReproduceError, reproduce
from doughlab.evaluation.settings import SettingsError

runner = CliRunner()


def test_evaluate_cli_json_summary(tmp_path):
    r = runner.invoke(app, ["evaluate", "--policy", "oracle", "--out", str(tmp_path / "o"), "--preset", "tiny",
                            "--configs", "heldout-02,heldout-07", "--workers", "1", "--videos", "0", "--json"])
    assert r.exit_code == 0, r.output
    s = json.loads(r.output[r.output.index("{"):])
    assert s["n"] == 2 and s["score_mean"] == 1.0 and s["split"] == "heldout"
    recs = json.loads((tmp_path / "o" / "per_config.json").read_text())
    assert [x["config"] for x in recs] == ["heldout-02", "heldout-07"]


def test_evaluate_cli_errors_name_the_problem(tmp_path):
    r = runner.invoke(app, ["evaluate", "--policy", str(tmp_path / "nope"), "--out", str(tmp_path / "o"),
                            "--preset", "tiny"])
    assert r.exit_code == 2 and "neither a checkpoint directory nor one of" in r.output
    r = runner.invoke(app, ["evaluate", "--policy", "noop", "--out", str(tmp_path / "o"), "--preset", "tiny",
                            "--configs", "train-003"])
    assert r.exit_code == 2 and "not in the heldout split" in r.output
    r = runner.invoke(app, ["evaluate", "--policy", "noop", "--out", str(tmp_path / "o"), "--split", "test"])
    assert r.exit_code == 2 and "split must be" in r.output
    r = runner.invoke(app, ["evaluate", "--policy", "noop", "--out", str(tmp_path / "o"), "--preset", "tiny",
                            "--policy-set", "samples"])
    assert r.exit_code == 2 and "key=value" in r.output
    r = runner.invoke(app, ["evaluate", "--policy", "noop", "--out", str(tmp_path / "o"), "--preset", "tiny",
                            "--policy-set", "samples=16"])
    assert r.exit_code == 2 and "apply to a checkpoint, not to 'noop'" in r.output


def test_reproduce_refuses_a_directory_of_other_settings(tmp_path):
    reproduce(tmp_path / "run", preset="tiny", overrides={"demo_episodes": 4}, stages=(), progress=False)
    reproduce(tmp_path / "run", preset="tiny", seeds=2, overrides={"demo_episodes": 4, "workers": 1}, stages=(),
              progress=False)  # more seeds and other workers are fine
    with pytest.raises(ReproduceError, match=r"other settings \(demo_episodes: 4 → 5\)"):
        reproduce(tmp_path / "run", preset="tiny", overrides={"demo_episodes": 5}, stages=(), progress=False)
    r = runner.invoke(app, ["reproduce", "--preset", "tiny", "--out", str(tmp_path / "run"), "--set", "demo_episodes=6",
                            "--stages", "", "--quiet"])
    assert r.exit_code == 2 and "other settings" in r.output
    r = runner.invoke(app, ["reproduce", "--preset", "tiny", "--out", str(tmp_path / "x"), "--set", "bogus=1"])
    assert r.exit_code == 2 and "unknown reproduce setting 'bogus'" in r.output


def test_reproduce_rerun_may_add_methods_not_drop_them(tmp_path):
    run = tmp_path / "run"
    base = {"demo_episodes": 4, "methods": "bc,expert"}
    reproduce(run, preset="tiny", overrides=base, stages=(), progress=False)
    reproduce(run, preset="tiny", overrides={**base, "methods": "expert,bc,ibc-dfo"}, stages=(), progress=False)
    recorded = json.loads((run / "settings.json").read_text())["settings"]
    assert recorded["methods"] == ["expert", "bc", "ibc-dfo"] and recorded["demo_episodes"] == 4
    with pytest.raises(ReproduceError, match=r"other settings \(methods: \['expert', 'bc', 'ibc-dfo'\] → \['bc'\]\)"):
        reproduce(run, preset="tiny", overrides={**base, "methods": "bc"}, stages=(), progress=False)
    with pytest.raises(ReproduceError, match=r"other settings \(demo_episodes: 4 → 5\)"):  # growth excuses only methods
        reproduce(run, preset="tiny", overrides={"demo_episodes": 5, "methods": "expert,bc,ibc-dfo,sac"}, stages=(),
                  progress=False)
    assert json.loads((run / "settings.json").read_text())["settings"]["methods"] == ["expert", "bc", "ibc-dfo"]


def test_eval_checkpoint_last_evaluates_the_final_weights_and_old_runs_resume(tmp_path):
    from doughlab.bench.policies import synthetic_clouds
    from doughlab.evaluation.context import RunContext
    from doughlab.evaluation.progress import Progress
    from doughlab.evaluation.settings import reproduce_settings
    from doughlab.evaluation.stages.evaluate import eval_specs
    from doughlab.io import write_json
    from doughlab.policies import build_policy

    policy = build_policy("bc", synthetic_clouds(8), preset="tiny")
    for choice in ("best", "last"):
        out = tmp_path / choice
        settings = reproduce_settings("tiny", {"methods": "bc,scripted", "eval_checkpoint": choice})
        ctx = RunContext(out=out, settings=settings, seeds=[0], executor="local", address=None,
                         progress=Progress(out, 1, enabled=False), timings={})
        (out / "eval_configs.json").parent.mkdir(parents=True)
        write_json(out / "eval_configs.json", {"heldout": ["heldout-00"], "train": ["train-000"],
                                               "train_demonstrated": []})
        write_json(ctx.done_marker("bc", 0), {"checkpoint": "best"})
        for sub in ("best", "last"):
            policy.save(ctx.train_dir("bc", 0) / sub)
        specs = [sp for sp in eval_specs(ctx) if sp.meta["method"] == "bc"]
        assert len(specs) == 2 and all(sp.agent.path.endswith(f"bc/seed0/{choice}") for sp in specs)
        assert all(sp.agent.kind == "scripted" for sp in eval_specs(ctx) if sp.meta["method"] == "scripted")
    with pytest.raises(SettingsError, match="eval_checkpoint = 'final'"):
        reproduce_settings("tiny", {"eval_checkpoint": "final"})
    # a run recorded before eval_checkpoint existed ran with its default, so it resumes
    _old_run_resumes_with_the_default(tmp_path / "old", "eval_checkpoint", "last", r"eval_checkpoint: 'best' → 'last'")


def _old_run_resumes_with_the_default(run, field: str, other: str, refusal: str) -> None:
    """A run whose settings.json lacks ``field`` (recorded before it existed) resumes with its default and refuses
    ``other`` with the message ``refusal``."""
    reproduce(run, preset="tiny", overrides={"demo_episodes": 4}, stages=(), progress=False)
    rec = json.loads((run / "settings.json").read_text())
    del rec["settings"][field]
    (run / "settings.json").write_text(json.dumps(rec))
    reproduce(run, preset="tiny", overrides={"demo_episodes": 4}, stages=(), progress=False)
    with pytest.raises(ReproduceError, match=refusal):
        reproduce(run, preset="tiny", overrides={"demo_episodes": 4, field: other}, stages=(), progress=False)


def test_eval_policy_set_loads_every_checkpoint_of_its_kind_with_the_overrides(tmp_path):
    from doughlab.bench.policies import synthetic_clouds
    from doughlab.evaluation.agents import PolicyAgent
    from doughlab.evaluation.context import RunContext
    from doughlab.evaluation.progress import Progress
    from doughlab.evaluation.settings import reproduce_settings
    from doughlab.evaluation.stages.evaluate import eval_specs
    from doughlab.io import write_json
    from doughlab.policies import build_policy

    settings = reproduce_settings("tiny", {"methods": "bc,ibc-dfo,ibc-dfo@single-frame",
                                           "eval_policy_set": "ibc-dfo:dfo.n_samples=96,ibc-dfo:dfo.n_iters=2"})
    assert settings.policy_overrides("eval_policy_set") == {"ibc-dfo": {"dfo.n_samples": 96, "dfo.n_iters": 2}}
    assert settings.policy_overrides() == {}  # training is untouched
    ctx = RunContext(out=tmp_path, settings=settings, seeds=[0], executor="local", address=None,
                     progress=Progress(tmp_path, 1, enabled=False), timings={})
    write_json(tmp_path / "eval_configs.json", {"heldout": ["heldout-00"], "train": ["train-000"],
                                                "train_demonstrated": []})
    data = synthetic_clouds(8)
    for method, kind in (("bc", "bc"), ("ibc-dfo", "ibc-dfo"), ("ibc-dfo@single-frame", "ibc-dfo")):
        write_json(ctx.done_marker(method, 0), {"checkpoint": "best"})
        build_policy(kind, data, preset="tiny").save(ctx.train_dir(method, 0) / "best")
    specs = {(sp.meta["method"], sp.split): sp for sp in eval_specs(ctx)}
    assert len(specs) == 6 and specs[("bc", "heldout")].agent.overrides is None
    for method in ("ibc-dfo", "ibc-dfo@single-frame"):
        agent = specs[(method, "train")].agent
        assert agent.overrides == {"dfo.n_samples": 96, "dfo.n_iters": 2} and agent.label == method
        loaded = PolicyAgent(agent)
        assert (loaded.policy.config.dfo.n_samples, loaded.policy.config.dfo.n_iters) == (96, 2)
    for bad, says in (("ibc-dfo:nope=1", "no field 'nope'"), ("ibc-dfo:setting.chunk=2", "not a eval_policy_set key")):
        with pytest.raises(SettingsError, match=f"eval_policy_set entry '{bad}'.*{says}"):
            reproduce_settings("tiny", {"eval_policy_set": bad})


def test_eval_execution_applies_to_the_chunked_rows_only(tmp_path):
    """``eval_ensemble`` / ``eval_execute``: every checkpoint with H > 1 is evaluated that way, an H = 1 row as it
    was trained; a bad pair is one SettingsError."""
    from doughlab.bench.policies import synthetic_clouds
    from doughlab.evaluation.context import RunContext
    from doughlab.evaluation.progress import Progress
    from doughlab.evaluation.settings import reproduce_settings
    from doughlab.evaluation.stages.evaluate import eval_specs
    from doughlab.io import write_json
    from doughlab.policies import Setting, build_policy

    settings = reproduce_settings("tiny", {"methods": "bc,bc@single-frame", "eval_ensemble": "0.01"})
    assert settings.execution() == {"ensemble": 0.01}
    ctx = RunContext(out=tmp_path, settings=settings, seeds=[0], executor="local", address=None,
                     progress=Progress(tmp_path, 1, enabled=False), timings={})
    write_json(tmp_path / "eval_configs.json", {"heldout": ["heldout-00"], "train": ["train-000"],
                                                "train_demonstrated": []})
    for method, chunk in (("bc", 4), ("bc@single-frame", 1)):
        write_json(ctx.done_marker(method, 0), {"checkpoint": "best"})
        setting = Setting(name=f"c{chunk}", chunk=chunk, execute=chunk)
        build_policy("bc", synthetic_clouds(8, chunk=chunk), preset="tiny", setting=setting).save(
            ctx.train_dir(method, 0) / "best")
    specs = {(sp.meta["method"], sp.split): sp.agent for sp in eval_specs(ctx)}
    assert specs[("bc", "heldout")].execution == {"ensemble": 0.01}
    assert specs[("bc@single-frame", "heldout")].execution is None
    with pytest.raises(SettingsError, match="execute 2 cannot go with it"):
        reproduce_settings("tiny", {"eval_execute": "2", "eval_ensemble": "0.01"})


def test_train_precision_reaches_every_imitation_job_and_old_runs_resume(tmp_path):
    from doughlab.bench.policies import synthetic_clouds
    from doughlab.evaluation.context import RunContext
    from doughlab.evaluation.methods import REGISTRY
    from doughlab.evaluation.progress import Progress
    from doughlab.evaluation.settings import reproduce_settings
    from doughlab.evaluation.stages.evaluate import eval_specs
    from doughlab.evaluation.stages.train import make_job
    from doughlab.evaluation.tables import _budget
    from doughlab.io import write_json
    from doughlab.policies import build_policy

    settings = reproduce_settings("tiny", {"methods": "bc,ibc-langevin@single-frame,sac",
                                           "train_precision": "bfloat16"})
    ctx = RunContext(out=tmp_path / "run", settings=settings, seeds=[0], executor="local", address=None,
                     progress=Progress(tmp_path / "run", 1, enabled=False), timings={})
    jobs = {m: make_job(ctx, REGISTRY[m], 0) for m in settings.methods}
    assert all(job.precision == "bfloat16" for job in jobs.values())
    # eval_precision: every checkpoint's queries at evaluation (chunked or not); the other agents have none
    settings = reproduce_settings("tiny", {"methods": "bc,scripted", "eval_precision": "bfloat16"})
    ctx = RunContext(out=tmp_path / "eval", settings=settings, seeds=[0], executor="local", address=None,
                     progress=Progress(tmp_path / "eval", 1, enabled=False), timings={})
    write_json(ctx.out / "eval_configs.json", {"heldout": ["heldout-00"], "train": ["train-000"],
                                               "train_demonstrated": []})
    write_json(ctx.done_marker("bc", 0), {"checkpoint": "best"})
    build_policy("bc", synthetic_clouds(8), preset="tiny").save(ctx.train_dir("bc", 0) / "best")
    runs = {sp.meta["method"]: sp.agent.execution for sp in eval_specs(ctx)}
    assert runs == {"bc": {"precision": "bfloat16"}, "scripted": None}
    assert _budget({"train_steps": 5, "train_precision": "bfloat16"}) == "5 steps under bfloat16 autocast"
    assert _budget({"train_steps": 5}) == "5 steps"  # results written before the field existed
    with pytest.raises(SettingsError, match="train_precision = 'float16': must be one of"):
        reproduce_settings("tiny", {"train_precision": "float16"})
    _old_run_resumes_with_the_default(tmp_path / "old", "train_precision", "bfloat16",
                                      r"train_precision: 'float32' → 'bfloat16'")


def test_train_obs_noise_reaches_every_imitation_job_s_train_config_and_old_runs_resume(tmp_path, monkeypatch):
    import doughlab.policies.data
    from doughlab.evaluation.context import RunContext
    from doughlab.evaluation.methods import REGISTRY
    from doughlab.evaluation.progress import Progress
    from doughlab.evaluation.settings import reproduce_settings
    from doughlab.evaluation.stages.train import imitation_job, make_job
    from doughlab.evaluation.tables import _budget

    settings = reproduce_settings("tiny", {"methods": "bc,ibc-dfo@single-frame", "train_obs_noise": "0.0025"})
    ctx = RunContext(out=tmp_path / "run", settings=settings, seeds=[0], executor="local", address=None,
                     progress=Progress(tmp_path / "run", 1, enabled=False), timings={})
    jobs = [make_job(ctx, REGISTRY[m], 0) for m in settings.methods]
    assert [job.obs_noise for job in jobs] == [0.0025, 0.0025]
    seen = []

    def fake_train(kind, data, out, cfg, **kw):
        seen.append(cfg.obs_noise_std)
        return None, {}
    monkeypatch.setattr(doughlab.policies.data, "train_from_store", fake_train)
    imitation_job(jobs[0])
    assert seen == [0.0025]
    assert _budget({"train_steps": 5, "train_obs_noise": 0.0025}) == "5 steps, clouds jittered by N(0, 0.0025)"
    for bad in ("-0.1", "nan"):
        with pytest.raises(SettingsError, match="train_obs_noise = .*: must be a finite number ≥ 0"):
            reproduce_settings("tiny", {"train_obs_noise": bad})
    _old_run_resumes_with_the_default(tmp_path / "old", "train_obs_noise", "0.0025",
                                      r"train_obs_noise: 0.0 → 0.0025")


def test_train_lr_reaches_every_imitation_job_s_train_config_and_old_runs_resume(tmp_path, monkeypatch):
    import doughlab.policies.data
    from doughlab.evaluation.context import RunContext
    from doughlab.evaluation.methods import REGISTRY
    from doughlab.evaluation.progress import Progress
    from doughlab.evaluation.settings import reproduce_settings
    from doughlab.evaluation.stages.train import imitation_job, make_job
    from doughlab.evaluation.tables import _budget
    from doughlab.policies import TrainConfig

    seen = []

    def fake_train(kind, data, out, cfg, **kw):
        seen.append(cfg.lr)
        return None, {}
    monkeypatch.setattr(doughlab.policies.data, "train_from_store", fake_train)
    for overrides, lr in (({"train_lr": "3e-4"}, 3e-4), ({}, TrainConfig.lr)):  # unset: TrainConfig's default
        settings = reproduce_settings("tiny", {"methods": "bc,ibc-langevin@single-frame,sac", **overrides})
        ctx = RunContext(out=tmp_path / "run", settings=settings, seeds=[0], executor="local", address=None,
                         progress=Progress(tmp_path / "run", 1, enabled=False), timings={})
        jobs = [make_job(ctx, REGISTRY[m], 0) for m in settings.methods]
        assert [job.lr for job in jobs[:2]] == [settings.train_lr] * 2
        imitation_job(jobs[1])
        assert seen[-1] == lr
    assert _budget({"train_steps": 5, "train_lr": 3e-4}) == "5 steps, learning rate 0.0003"
    assert _budget({"train_steps": 5, "train_lr": None}) == "5 steps"
    for bad in ("0", "-1e-3", "nan"):
        with pytest.raises(SettingsError, match="train_lr = .*: must be a finite number > 0"):
            reproduce_settings("tiny", {"train_lr": bad})
    _old_run_resumes_with_the_default(tmp_path / "old", "train_lr", "3e-4", r"train_lr: None → 0.0003")
