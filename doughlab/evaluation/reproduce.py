"""``reproduce``: the whole study in one resumable command — demonstrations, training every method,
evaluation, table, figures, videos, report.

Stages (each skips what is already complete; every artifact is written to a temporary file and moved into
place, so an interrupted run never leaves a partial artifact where a finished one was):

1. ``demos``: expert demonstrations on the training configurations (:func:`doughlab.data.demos.generate_demos`,
   resumable per episode) into ``OUT/demos``.
2. ``train``: explicit BC, Gaussian BC, IBC-DFO, IBC-Langevin per seed (``OUT/train/<method>/seed<k>``; the
   trainer resumes from its last checkpoint; ``DONE.json`` marks a finished run), in parallel on the executor;
   then SAC per seed (:func:`doughlab.rl.train_sac`, resumable itself).
3. ``evaluate``: every method per seed, and the expert and the scripted warm start once (they do not depend on
   a training seed), on the held-out configurations and on a spread of training configurations
   (``OUT/eval/<method>/seed<k>/<split>``, resumable per configuration; :mod:`doughlab.evaluation.evaluate`).
4. ``report``: ``results.{md,json,csv}``, ``heatmap*.png``, ``contact_sheet.png``, ``rollouts/``,
   ``report.html`` (:mod:`doughlab.evaluation.report`).

The sizes of each preset are one :class:`ReproduceSettings` (:data:`REPRODUCE_PRESETS`); any field can be
overridden (``reproduce(..., overrides={"demo_episodes": 4})``, CLI ``--set demo_episodes=4``). A rerun into
the same ``OUT`` with other settings is refused (naming the fields), except the execution-only ones
(workers, executor) and the number of seeds (more seeds add runs; finished seeds are reused).
"""

from __future__ import annotations

import dataclasses
import math
import os
import platform
import shutil
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

from doughlab.evaluation.io import read_json, write_json

METHODS = ("expert", "bc", "bc-gaussian", "ibc-dfo", "ibc-langevin", "sac")
"""The methods of the results table (``results.json`` keys)."""
LEARNED = ("bc", "bc-gaussian", "ibc-dfo", "ibc-langevin")
BASELINES = ("scripted",)
"""Extra rows of the table (not in the paper): the scripted warm start."""
SEEDLESS = ("expert", "scripted")
LABELS = {"expert": "Expert (trajectory optimisation)", "bc": "Explicit BC (MSE)",
          "bc-gaussian": "Explicit BC (Gaussian NLL)", "ibc-dfo": "IBC (grad-free, DFO)",
          "ibc-langevin": "IBC (Langevin)", "sac": "SAC",
          "scripted": "Scripted warm start"}
PAPER_RESULTS = {"expert": (0.69, 0.05), "bc": (0.48, 0.15), "ibc-dfo": (0.50, 0.05), "ibc-langevin": (0.65, 0.10),
              "sac": (0.25, 0.12)}
"""The paper's held-out results (mean ± std, 10 held-out configurations); Gaussian BC is not reported."""
EXECUTION_FIELDS = ("workers",)


@dataclass(frozen=True)
class ReproduceSettings:
    """Sizes of one reproduction run.

    demo_episodes: expert demonstrations (uniform over the 125 training configurations);
    expert_iterations / expert_lr: trajectory-optimisation overrides (None: the preset's
    :func:`doughlab.expert.expert_settings`); train_steps, batch_size, val_fraction: BC/IBC training
    (gradient steps; the held-out *episodes* of the demonstrations pick the best checkpoint by action MSE);
    sac_steps: SAC environment steps (None: :func:`doughlab.rl.sac_budget`); heldout_configs: held-out
    configurations evaluated (10 = all); train_configs: training configurations evaluated (a spread over
    radius × distance preferring demonstrated ones, :mod:`doughlab.evaluation.subsets`; 125 = all);
    expert_train: ``all`` evaluates the expert on every chosen training configuration (optimising the
    undemonstrated ones), ``demonstrated`` only on those with a demonstration (their stored plans are
    replayed: free; used at ``quick``, where one optimisation costs ~2 CPU-minutes);
    videos: held-out configurations recorded per method (seed 0); contact_configs: columns of the contact
    sheet; workers: parallel processes for demos, training and evaluation; methods: what to run.
    """

    preset: str
    demo_episodes: int
    train_steps: int
    batch_size: int = 100
    val_fraction: float = 0.1
    expert_iterations: int | None = None
    expert_lr: float | None = None
    sac_steps: int | None = None
    heldout_configs: int = 10
    train_configs: int = 25
    expert_train: str = "all"
    videos: int = 3
    contact_configs: int = 4
    workers: int = 2
    encoder: str = "pointnet2"
    methods: tuple[str, ...] = METHODS + BASELINES

    def validate(self) -> ReproduceSettings:
        from doughlab.tasks import get_preset

        get_preset(self.preset)
        checks = [("demo_episodes", self.demo_episodes >= 2, "must be ≥ 2"),
                  ("train_steps", self.train_steps >= 1, "must be ≥ 1"),
                  ("batch_size", self.batch_size >= 1, "must be ≥ 1"),
                  ("val_fraction", 0.0 <= self.val_fraction < 1.0, "must be in [0, 1)"),
                  ("heldout_configs", 1 <= self.heldout_configs, "must be ≥ 1"),
                  ("train_configs", 1 <= self.train_configs, "must be ≥ 1"),
                  ("expert_train", self.expert_train in ("all", "demonstrated"), "must be 'all' or 'demonstrated'"),
                  ("videos", self.videos >= 0, "must be ≥ 0"),
                  ("contact_configs", self.contact_configs >= 0, "must be ≥ 0"),
                  ("workers", self.workers >= 1, "must be ≥ 1"),
                  ("sac_steps", self.sac_steps is None or self.sac_steps >= 1, "must be ≥ 1"),
                  ("methods", bool(self.methods) and all(m in METHODS + BASELINES for m in self.methods),
                   f"must be a non-empty subset of {list(METHODS + BASELINES)}")]
        for name, ok, why in checks:
            if not ok:
                raise ValueError(f"reproduce setting {name} = {getattr(self, name)!r}: {why}")
        return self

    def expert_settings(self):
        from doughlab.expert import expert_settings

        return expert_settings(self.preset, iterations=self.expert_iterations, lr=self.expert_lr)

    def sac_budget(self) -> int:
        from doughlab.rl import sac_budget

        return int(self.sac_steps) if self.sac_steps else sac_budget(self.preset)

    def with_overrides(self, overrides: dict[str, Any] | None) -> ReproduceSettings:
        """A copy with fields replaced; string values (from the CLI) are converted to the field's type."""
        if not overrides:
            return self
        known = {f.name: f for f in fields(self)}
        changes = {}
        for key, value in overrides.items():
            if key not in known:
                raise ValueError(f"unknown reproduce setting {key!r}; known: {sorted(known)}")
            changes[key] = _convert(key, value, getattr(self, key))
        return dataclasses.replace(self, **changes).validate()


def _convert(key: str, value: Any, current: Any) -> Any:
    if not isinstance(value, str):
        return tuple(value) if isinstance(current, tuple) else value
    text = value.strip()
    if isinstance(current, tuple):
        return tuple(v.strip() for v in text.split(",") if v.strip())
    if text.lower() in ("none", "null", ""):
        return None
    try:
        if isinstance(current, bool):
            return text.lower() in ("1", "true", "yes")
        if isinstance(current, int) or key.endswith(("_steps", "_iterations", "_configs", "_episodes")):
            return int(text)
        if isinstance(current, float) or key in ("expert_lr", "val_fraction"):
            return float(text)
    except ValueError:
        raise ValueError(f"reproduce setting {key}: cannot read {value!r} as a number") from None
    return text


REPRODUCE_PRESETS: dict[str, ReproduceSettings] = {
    # CI: a few minutes on 2 cores (tests shrink it further with overrides).
    "tiny": ReproduceSettings(preset="tiny", demo_episodes=8, train_steps=200, batch_size=50, heldout_configs=10,
                              train_configs=10, videos=2, contact_configs=4),
    # the CPU default: ≤ 60 minutes on 2 cores for one seed.
    "quick": ReproduceSettings(preset="quick", demo_episodes=20, train_steps=400, batch_size=64, sac_steps=3000,
                               heldout_configs=10, train_configs=25, expert_train="demonstrated", videos=3,
                               contact_configs=5),
    # the paper's sizes (150 demonstrations, all configurations): a GPU and many cores.
    "paper": ReproduceSettings(preset="paper", demo_episodes=150, train_steps=20000, batch_size=100,
                               heldout_configs=10, train_configs=125, videos=5, contact_configs=5, workers=8),
}


def reproduce_settings(preset: str, overrides: dict[str, Any] | None = None) -> ReproduceSettings:
    """The :class:`ReproduceSettings` of a preset with overrides."""
    if preset not in REPRODUCE_PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {sorted(REPRODUCE_PRESETS)}")
    return REPRODUCE_PRESETS[preset].with_overrides(overrides).validate()


# ----------------------------------------------------------------------------------------------------
# progress display
# ----------------------------------------------------------------------------------------------------
class Progress:
    """Stage lines, a tqdm bar per stage (done/total, ETA) and running results; mirrored to
    ``OUT/progress.json`` (stage, done, total, eta_s, elapsed_s, results) for scripts."""

    def __init__(self, out: Path, n_stages: int, enabled: bool = True, stream=None):
        self.out, self.n_stages, self.enabled = out, n_stages, enabled
        self.stream = stream or sys.stderr
        self.t0 = time.perf_counter()
        self.stage_name, self.stage_index, self.bar = "", 0, None
        self.results: dict[str, str] = {}
        self._done = self._total = 0
        self._stage_t0 = self.t0

    def log(self, msg: str) -> None:
        if not self.enabled:
            return
        if self.bar is not None:
            self.bar.write(msg, file=self.stream)
        else:
            print(msg, file=self.stream, flush=True)

    def stage(self, name: str, total: int | None = None, unit: str = "it") -> None:
        self.close_bar()
        self.stage_index += 1
        self.stage_name, self._done, self._total = name, 0, total or 0
        self._stage_t0 = time.perf_counter()
        el = time.perf_counter() - self.t0
        self.log(f"[{self.stage_index}/{self.n_stages}] {name}  (elapsed {_fmt_s(el)})")
        if self.enabled and total:
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc=f"  {name}", unit=unit, file=self.stream, dynamic_ncols=True,
                            leave=False)
        self._write()

    def advance(self, n: int = 1, postfix: str | None = None) -> None:
        self._done += n
        if self.bar is not None:
            self.bar.update(n)
            if postfix:
                self.bar.set_postfix_str(postfix)
        self._write()

    def result(self, key: str, text: str) -> None:
        self.results[key] = text
        self.log(f"    {key}: {text}")
        self._write()

    def close_bar(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None

    def eta(self) -> float | None:
        if not self._done or not self._total:
            return None
        rate = (time.perf_counter() - self._stage_t0) / self._done
        return rate * (self._total - self._done)

    def _write(self) -> None:
        try:
            write_json(self.out / "progress.json", {
                "stage": self.stage_name, "stage_index": self.stage_index, "stages": self.n_stages,
                "done": self._done, "total": self._total, "eta_s": self.eta(),
                "elapsed_s": time.perf_counter() - self.t0, "results": self.results})
        except OSError:
            pass


def _fmt_s(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


# ----------------------------------------------------------------------------------------------------
# training jobs (worker side)
# ----------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class TrainJob:
    """One BC/IBC training run (picklable; :func:`train_job`)."""

    kind: str
    seed: int
    data: str
    out: str
    preset: str
    steps: int
    batch_size: int
    val_fraction: float
    encoder: str = "pointnet2"


def train_job(job: TrainJob) -> dict[str, Any]:
    """Train one policy with :func:`doughlab.policies.data.train_from_store` (validation on whole held-out
    demonstration episodes; resumes a partial run in ``job.out``); returns the checkpoint and log summary."""
    import torch

    from doughlab.policies import TrainConfig
    from doughlab.policies.data import train_from_store

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    every = max(1, job.steps // 5)
    cfg = TrainConfig(steps=job.steps, batch_size=job.batch_size, seed=job.seed, ckpt_every=every, eval_every=every,
                      progress=False, tensorboard=False)
    _, log = train_from_store(job.kind, job.data, job.out, cfg, val_fraction=job.val_fraction, preset=job.preset,
                              encoder=job.encoder)
    out = Path(job.out)
    ckpt = "best" if (out / "best" / "config.json").is_file() else "last"
    hist = log.get("history") or [{}]
    data = log.get("data") or {}
    return {"checkpoint": ckpt, "seconds": time.perf_counter() - t0, "best": log.get("best"),
            "final_loss": hist[-1].get("loss"), "n_train": log.get("n_train"), "n_val": log.get("n_val"),
            "val_episodes": data.get("val_episodes"), "steps": job.steps,
            "samples_per_s": log.get("samples_per_s")}


# ----------------------------------------------------------------------------------------------------
# the pipeline
# ----------------------------------------------------------------------------------------------------
class ReproduceError(RuntimeError):
    """The output directory belongs to another run, or a stage failed."""


@dataclass
class RunContext:
    out: Path
    settings: ReproduceSettings
    seeds: list[int]
    executor: str
    address: str | None
    progress: Progress
    timings: dict[str, Any]

    @property
    def demos(self) -> Path:
        return self.out / "demos"

    def train_dir(self, method: str, seed: int) -> Path:
        return self.out / "train" / method / f"seed{seed}"

    def eval_dir(self, method: str, seed: int, split: str) -> Path:
        return self.out / "eval" / method / f"seed{seed}" / split

    def method_seeds(self, method: str) -> list[int]:
        return [0] if method in SEEDLESS else list(self.seeds)


def _check_settings(out: Path, settings: ReproduceSettings) -> None:
    path = out / "settings.json"
    mine = {k: v for k, v in asdict(settings).items() if k not in EXECUTION_FIELDS}
    old = read_json(path)
    if old is not None:
        prev = {k: v for k, v in old.get("settings", {}).items() if k not in EXECUTION_FIELDS}
        mine_j = read_json_roundtrip(mine)
        diff = sorted(k for k in set(prev) | set(mine_j) if prev.get(k) != mine_j.get(k))
        if diff:
            what = ", ".join(f"{k}: {prev.get(k)!r} → {mine_j.get(k)!r}" for k in diff)
            raise ReproduceError(f"{out} holds a run with other settings ({what}); use another --out or the same "
                                 "settings")
    else:
        write_json(path, {"settings": asdict(settings)})


def read_json_roundtrip(obj: Any) -> Any:
    import json

    from doughlab.evaluation.io import jsonable

    return json.loads(json.dumps(jsonable(obj)))


def _stage_time(ctx: RunContext, name: str, seconds: float) -> None:
    run = ctx.timings["runs"][-1]
    run["stages"][name] = run["stages"].get(name, 0.0) + seconds
    run["total_s"] = sum(run["stages"].values())
    write_json(ctx.out / "timings.json", ctx.timings)


def stage_demos(ctx: RunContext) -> dict[str, Any]:
    """Generate (or resume) the demonstrations; returns the store summary."""
    from doughlab.data import DemoStore
    from doughlab.data.demos import generate_demos

    s = ctx.settings
    store_path = ctx.demos
    if store_path.exists():
        with DemoStore(store_path, mode="r") as st:
            if st.n_episodes >= s.demo_episodes:
                ctx.progress.log(f"    {st.n_episodes} demonstrations already in {store_path}: skipped")
                return st.summary()
    summary = generate_demos(store_path, preset=s.preset, split="train", episodes=s.demo_episodes,
                             workers=s.workers, executor=ctx.executor, address=ctx.address, seed=0,
                             settings=s.expert_settings(), progress=ctx.progress.enabled)
    if summary.get("failed"):
        raise ReproduceError(f"demonstrations failed: {summary['failed']}")
    with DemoStore(store_path, mode="r") as st:
        out = st.summary()
    ctx.progress.result("demos", f"{out['episodes']} episodes, expert score {out['expert_score_mean']:.3f} "
                        f"± {out['expert_score_std']:.3f}")
    return out


def _done_marker(ctx: RunContext, method: str, seed: int) -> Path:
    return ctx.train_dir(method, seed) / "DONE.json"


def checkpoint_of(ctx: RunContext, method: str, seed: int) -> Path | None:
    """The finished checkpoint of a training run (None while unfinished)."""
    done = read_json(_done_marker(ctx, method, seed))
    if done is None:
        return None
    return ctx.train_dir(method, seed) / done["checkpoint"]


def stage_train(ctx: RunContext) -> None:
    """Train the BC/IBC methods (parallel jobs) and SAC (in this process) for every seed."""
    from doughlab.parallel import make_executor

    s = ctx.settings
    jobs = [TrainJob(kind=m, seed=sd, data=str(ctx.demos), out=str(ctx.train_dir(m, sd)), preset=s.preset,
                     steps=s.train_steps, batch_size=s.batch_size, val_fraction=s.val_fraction, encoder=s.encoder)
            for m in LEARNED if m in s.methods for sd in ctx.seeds if checkpoint_of(ctx, m, sd) is None]
    sac_seeds = [sd for sd in ctx.seeds if "sac" in s.methods and checkpoint_of(ctx, "sac", sd) is None]
    total = len(jobs) + len(sac_seeds)
    ctx.progress.stage("train", total=total, unit="run")
    if total == 0:
        ctx.progress.log("    every method is trained: skipped")
    if jobs:
        with make_executor(ctx.executor, workers=min(s.workers, len(jobs)), address=ctx.address) as ex:
            for k, res in ex.imap_unordered(train_job, jobs):
                job = jobs[k]
                write_json(_done_marker(ctx, job.kind, job.seed), res)
                best = res.get("best") or {}
                ctx.progress.advance(postfix=f"{job.kind} seed{job.seed}")
                ctx.progress.result(f"train {job.kind} seed{job.seed}",
                                    f"{res['seconds']:.0f} s, {job.steps} steps, val action MSE "
                                    f"{_num(best.get('metric'))} at step {best.get('step')}")
    for sd in sac_seeds:
        from doughlab.rl import train_sac

        t0 = time.perf_counter()
        out = ctx.train_dir("sac", sd)
        ckpt = train_sac(s.preset, steps=s.sac_budget(), seed=sd, out=out, progress=False,
                         log=lambda m: ctx.progress.log(f"    sac: {m}"))
        summary = read_json(out / "summary.json", default={})
        res = {"checkpoint": str(Path(ckpt).relative_to(out)), "seconds": time.perf_counter() - t0,
               "steps": s.sac_budget(), "final_eval": summary.get("final_eval")}
        write_json(_done_marker(ctx, "sac", sd), res)
        ctx.progress.advance(postfix=f"sac seed{sd}")
        ctx.progress.result(f"train sac seed{sd}", f"{res['seconds']:.0f} s, {res['steps']} env steps")


def _num(x: Any, digits: int = 4) -> str:
    return f"{x:.{digits}g}" if isinstance(x, int | float) and math.isfinite(x) else "–"


def eval_configs(ctx: RunContext) -> dict[str, list[str]]:
    """The configurations evaluated per split (fixed at first use in ``OUT/eval_configs.json``)."""
    from doughlab.data import DemoStore
    from doughlab.evaluation.subsets import spread_configs

    path = ctx.out / "eval_configs.json"
    saved = read_json(path)
    if saved is not None:
        return saved
    with DemoStore(ctx.demos, mode="r") as st:
        demonstrated = {st.meta(i).get("config_name") for i in range(st.n_episodes)}
    s = ctx.settings
    chosen = {"heldout": [c.name for c in spread_configs("heldout", s.heldout_configs)],
              "train": [c.name for c in spread_configs("train", s.train_configs, prefer=demonstrated)]}
    chosen["train_demonstrated"] = [c for c in chosen["train"] if c in demonstrated]
    write_json(path, chosen)
    return chosen


def eval_specs(ctx: RunContext) -> list:
    """Every evaluation of the run (methods × seeds × splits) as :class:`EvalSpec` s."""
    from doughlab.evaluation.agents import AgentSpec, agent_spec
    from doughlab.evaluation.evaluate import EvalSpec

    s = ctx.settings
    cfgs = eval_configs(ctx)
    specs = []
    for m in [m for m in METHODS + BASELINES if m in s.methods]:
        for sd in ctx.method_seeds(m):
            if m == "expert":
                agent: AgentSpec = agent_spec("expert", s.expert_settings(), plan_cache=ctx.demos, label=m)
            elif m == "scripted":
                agent = agent_spec("scripted", label=m)
            else:
                ckpt = checkpoint_of(ctx, m, sd)
                if ckpt is None:
                    raise ReproduceError(f"{m} seed {sd} is not trained (no {_done_marker(ctx, m, sd)})")
                agent = agent_spec(ckpt, label=m)
            for split in ("heldout", "train"):
                names = list(cfgs[split])
                if m == "expert" and split == "train" and s.expert_train == "demonstrated":
                    names = list(cfgs["train_demonstrated"]) or names[:1]
                specs.append(EvalSpec(out=ctx.eval_dir(m, sd, split), agent=agent, preset=s.preset, split=split,
                                      configs=names, seed=sd,
                                      videos=s.videos if (split == "heldout" and sd == ctx.method_seeds(m)[0]) else 0,
                                      meta={"method": m}))
    return specs


def stage_evaluate(ctx: RunContext) -> None:
    from doughlab.evaluation.evaluate import _EvalState, run_evaluations

    specs = eval_specs(ctx)
    pending = sum(len(_EvalState(sp).pending) for sp in specs)
    ctx.progress.stage("evaluate", total=pending, unit="episode")
    if not pending:
        ctx.progress.log("    every evaluation is complete: skipped")

    def on_record(spec, record, prog):
        sc = record.get("score")
        ctx.progress.advance(postfix=f"{spec.meta['method']} {record['config']}: "
                             f"{sc:.3f}" if isinstance(sc, float) else None)

    def on_complete(spec, summary):
        ctx.progress.result(f"{spec.meta['method']} seed{spec.seed} {spec.split}",
                            f"{_num(summary.get('score_mean'), 3)} ± {_num(summary.get('score_std'), 3)} "
                            f"over {summary.get('n')} configurations, "
                            f"{_num(summary.get('inference_ms_per_step'), 3)} ms/step")

    run_evaluations(specs, workers=ctx.settings.workers, kind=ctx.executor, address=ctx.address,
                    on_record=on_record, on_complete=on_complete)


def collect(ctx: RunContext) -> dict[str, Any]:
    """Per method: ``{"records": {split: {seed: [records]}}, "summaries": ...}`` of finished evaluations."""
    from doughlab.evaluation.evaluate import load_evaluation

    data: dict[str, Any] = {}
    for m in [m for m in METHODS + BASELINES if m in ctx.settings.methods]:
        recs: dict[str, Any] = {"heldout": {}, "train": {}, "dirs": {"heldout": {}, "train": {}}}
        for sd in ctx.method_seeds(m):
            for split in ("heldout", "train"):
                d = ctx.eval_dir(m, sd, split)
                records, summary = load_evaluation(d)
                if summary is None:
                    raise ReproduceError(f"evaluation {d} is incomplete")
                recs[split][sd] = records
                recs["dirs"][split][sd] = d
        data[m] = recs
    return data


def machine_info() -> dict[str, Any]:
    """CPU model, core count, memory, OS and library versions (for the report)."""
    info: dict[str, Any] = {"platform": platform.platform(), "python": platform.python_version(),
                            "cpu_count": os.cpu_count()}
    try:
        info["cores_available"] = len(os.sched_getaffinity(0))
    except AttributeError:
        pass
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                info["cpu"] = line.split(":", 1)[1].strip()
                break
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                info["memory_gb"] = round(int(line.split()[1]) / 2**20, 1)
                break
    except OSError:
        pass
    for mod in ("torch", "warp", "numpy"):
        try:
            info[mod] = __import__(mod).__version__
        except Exception:  # noqa: BLE001
            pass
    try:
        import torch

        info["cuda"] = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    except Exception:  # noqa: BLE001
        info["cuda"] = None
    return info


def stage_report(ctx: RunContext) -> dict[str, Any]:
    from doughlab.evaluation import report

    ctx.progress.stage("report")
    data = collect(ctx)
    results = report.build_results(data, ctx.settings.methods)
    digest = _inputs_digest(ctx, data)
    old = read_json(ctx.out / "run.json", default={})
    if old.get("inputs_digest") == digest and all((ctx.out / f).is_file() for f in REPORT_FILES):
        ctx.progress.log("    the report is up to date with every evaluation: skipped")
        return results
    run_meta = {"inputs_digest": digest, "preset": ctx.settings.preset, "seeds": ctx.seeds,
                "settings": asdict(ctx.settings),
                "expert_settings": asdict(ctx.settings.expert_settings()), "eval_configs": eval_configs(ctx),
                "machine": machine_info(), "timings": ctx.timings, "train": _train_meta(ctx),
                "demos": _demo_meta(ctx)}
    report.write_all(ctx.out, results, data, run_meta)
    for m in METHODS + BASELINES:
        if m in results["methods"]:
            r = results["methods"][m]
            ctx.progress.result(f"result {m}", f"held-out {_num(r['heldout_mean'], 3)} ± {_num(r['heldout_std'], 3)}, "
                                f"train {_num(r['train_mean'], 3)} ± {_num(r['train_std'], 3)}")
    return results


REPORT_FILES = ("results.json", "results.md", "results.csv", "heatmap.png", "report.html", "run.json")


def _inputs_digest(ctx: RunContext, data: dict[str, Any]) -> str:
    """Hash of what the report is made of: settings, seeds and every evaluation's per-configuration file."""
    import hashlib

    h = hashlib.sha256(json_dumps({"settings": asdict(ctx.settings), "seeds": ctx.seeds}).encode())
    for m in sorted(data):
        for split in ("heldout", "train"):
            for sd in sorted(data[m]["dirs"][split]):
                h.update(f"{m}/{split}/{sd}".encode())
                h.update((Path(data[m]["dirs"][split][sd]) / "per_config.json").read_bytes())
    return h.hexdigest()[:16]


def json_dumps(obj: Any) -> str:
    import json

    from doughlab.evaluation.io import jsonable

    return json.dumps(jsonable(obj), sort_keys=True)


def _train_meta(ctx: RunContext) -> dict[str, Any]:
    out = {}
    for m in [m for m in LEARNED + ("sac",) if m in ctx.settings.methods]:
        out[m] = {f"seed{sd}": read_json(_done_marker(ctx, m, sd)) for sd in ctx.seeds}
    return out


def _demo_meta(ctx: RunContext) -> dict[str, Any]:
    from doughlab.data import DemoStore

    with DemoStore(ctx.demos, mode="r") as st:
        s = st.summary()
    return {k: s.get(k) for k in ("episodes", "steps", "expert_score_mean", "expert_score_std", "bytes")}


def reproduce(out: str | Path, preset: str = "quick", seeds: int = 1, overrides: dict[str, Any] | None = None,
              executor: str = "local", address: str | None = None, progress: bool = True,
              stages: Sequence[str] = ("demos", "train", "evaluate", "report"),
              on_stage: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run (or resume) the whole study into ``out``; returns the results (as in ``results.json`` plus
    confidence intervals and per-seed numbers under ``"methods"``).

    seeds: training seeds 0..seeds−1 of every learned method; overrides: :class:`ReproduceSettings` fields;
    executor/address: ``local`` processes or ``ray`` (see :func:`doughlab.parallel.make_executor`);
    stages: run only some stages (later ones need the earlier ones' artifacts).
    """
    if seeds < 1:
        raise ValueError(f"seeds must be ≥ 1, got {seeds}")
    settings = reproduce_settings(preset, overrides)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    _check_settings(out, settings)
    timings = read_json(out / "timings.json", default={"runs": []})
    timings["runs"].append({"started": time.strftime("%Y-%m-%d %H:%M:%S"), "stages": {}, "total_s": 0.0,
                            "seeds": seeds, "workers": settings.workers, "executor": executor})
    prog = Progress(out, n_stages=len(stages), enabled=progress)
    ctx = RunContext(out=out, settings=settings, seeds=list(range(seeds)), executor=executor, address=address,
                     progress=prog, timings=timings)
    prog.log(f"doughlab reproduce: preset {preset}, {seeds} seed(s), {settings.workers} worker(s) → {out}")
    results: dict[str, Any] = {}
    try:
        for name in stages:
            if on_stage:
                on_stage(name)
            t0 = time.perf_counter()
            if name == "demos":
                prog.stage("demos")
                stage_demos(ctx)
            elif name == "train":
                stage_train(ctx)
            elif name == "evaluate":
                stage_evaluate(ctx)
            elif name == "report":
                results = stage_report(ctx)
            else:
                raise ValueError(f"unknown stage {name!r}; stages are demos, train, evaluate, report")
            _stage_time(ctx, name, time.perf_counter() - t0)
    finally:
        prog.close_bar()
    prog.log(f"done in {_fmt_s(time.perf_counter() - prog.t0)}: {out / 'report.html'}")
    return results


def copy_atomic(src: Path, dst: Path) -> Path:
    """Copy ``src`` to ``dst`` through a temporary file (``os.replace``)."""
    from doughlab.evaluation.io import atomic_path

    with atomic_path(dst) as tmp:
        shutil.copyfile(src, tmp)
    return dst
