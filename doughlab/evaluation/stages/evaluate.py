"""Stage ``evaluate``: every method per seed — the untrained agents (expert, scripted warm start) once — on the
held-out configurations and on a spread of training configurations (``OUT/eval/<method>/seed<k>/<split>``,
resumable per configuration; :mod:`doughlab.evaluation.evaluate`)."""

from __future__ import annotations

import json

from doughlab.evaluation.context import SPLITS, ReproduceError, RunContext
from doughlab.evaluation.evaluate import EvalSpec, pending_configs, run_evaluations
from doughlab.evaluation.progress import num


def eval_specs(ctx: RunContext) -> list[EvalSpec]:
    """Every evaluation of the run (methods × seeds × splits) as :class:`EvalSpec` s."""
    from doughlab.evaluation.agents import agent_spec

    s = ctx.settings
    cfgs = ctx.eval_configs()
    overrides = s.policy_overrides("eval_policy_set") if s.eval_policy_set else {}
    execution = s.execution()  # chunk execution: chunked learners only
    precision = {"precision": s.eval_precision} if s.eval_precision != "float32" else {}  # every checkpoint
    specs = []
    for m in ctx.methods():
        seeds = ctx.method_seeds(m.name)
        for sd in seeds:
            if m.agent == "expert":
                agent = agent_spec("expert", s.expert_settings(), plan_cache=ctx.demos, label=m.name)
            elif m.agent != "checkpoint":
                agent = agent_spec(m.agent, label=m.name)
            else:
                ckpt = ctx.checkpoint_of(m.name, sd)
                if ckpt is None:
                    raise ReproduceError(f"{m.name} seed {sd} is not trained (no {ctx.done_marker(m.name, sd)})")
                chunked = execution and _chunk(ckpt) > 1
                run = {**(execution if chunked else {}), **precision} or None
                agent = agent_spec(ckpt, label=m.name, overrides=overrides.get(m.policy), execution=run)
            for split in SPLITS:
                names = list(cfgs[split])
                if m.agent == "expert" and split == "train" and s.expert_train == "demonstrated":
                    names = list(cfgs["train_demonstrated"]) or names[:1]
                specs.append(EvalSpec(out=ctx.eval_dir(m.name, sd, split), agent=agent, preset=s.preset, split=split,
                                      configs=names, seed=sd,
                                      videos=s.videos if (split == "heldout" and sd == seeds[0]) else 0,
                                      meta={"method": m.name}))
    return specs


def _chunk(ckpt) -> int:
    """The chunk H of a checkpoint's setting (1 where it has none: SAC, a checkpoint from before settings)."""
    from doughlab.evaluation.agents import resolve_checkpoint
    from doughlab.policies.setting import setting_from_dict

    config = json.loads((resolve_checkpoint(ckpt) / "config.json").read_text()).get("config") or {}
    return setting_from_dict(config.get("setting")).chunk


def run(ctx: RunContext) -> None:
    """Run (or resume) every evaluation of the run on one executor."""
    specs = eval_specs(ctx)
    pending = sum(len(pending_configs(sp)) for sp in specs)
    ctx.progress.stage("evaluate", total=pending, unit="episode")
    if not pending:
        ctx.progress.log("    every evaluation is complete: skipped")

    def on_record(spec, record, prog):
        sc = record.get("score")
        ctx.progress.advance(postfix=f"{spec.meta['method']} {record['config']}: "
                             f"{sc:.3f}" if isinstance(sc, float) else None)

    def on_complete(spec, summary):
        ctx.progress.result(f"{spec.meta['method']} seed{spec.seed} {spec.split}",
                            f"{num(summary.get('score_mean'), 3)} ± {num(summary.get('score_std'), 3)} "
                            f"over {summary.get('n')} configurations, "
                            f"{num(summary.get('inference_ms_per_step'), 3)} ms/step")

    run_evaluations(specs, workers=ctx.settings.workers, kind=ctx.executor, address=ctx.address,
                    batch=ctx.settings.eval_batch,
                    on_record=on_record, on_complete=on_complete)
