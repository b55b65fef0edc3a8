"""Stage ``demos``: expert demonstrations on the training configurations into ``OUT/demos`` (resumable per
episode, :func:`doughlab.data.demos.generate_demos`)."""

from __future__ import annotations

from typing import Any

from doughlab.evaluation.context import ReproduceError, RunContext


def run(ctx: RunContext) -> dict[str, Any]:
    """Generate (or resume) the demonstrations; returns the store summary."""
    from doughlab.data import DemoStore
    from doughlab.data.demos import generate_demos

    ctx.progress.stage("demos")
    s = ctx.settings
    store_path = ctx.demos
    if store_path.exists():
        with DemoStore(store_path, mode="r") as st:
            if st.n_episodes >= s.demo_episodes:
                ctx.progress.log(f"    {st.n_episodes} demonstrations already in {store_path}: skipped")
                return st.summary()

    def on_result(finished: int, todo: int) -> None:  # mirrors the demonstrations done into progress.json
        if finished == 0:
            ctx.progress.set_total(todo, "demo")
        else:
            ctx.progress.advance()

    summary = generate_demos(store_path, preset=s.preset, split="train", episodes=s.demo_episodes,
                             workers=s.workers, executor=ctx.executor, address=ctx.address, seed=0,
                             settings=s.expert_settings(), progress=False, batch=s.demo_batch, on_result=on_result)
    if summary.get("failed"):
        raise ReproduceError(f"demonstrations failed: {summary['failed']}")
    with DemoStore(store_path, mode="r") as st:
        out = st.summary()
    ctx.progress.result("demos", f"{out['episodes']} episodes, expert score {out['expert_score_mean']:.3f} "
                        f"± {out['expert_score_std']:.3f}")
    return out
