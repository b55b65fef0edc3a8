"""The trajectory-optimisation expert and its demonstrations."""

import numpy as np
import pytest
import torch

from doughlab.expert import ExpertSettings, env_score, make_demo, optimize_actions
from doughlab.expert.demo import DemoSpec
from doughlab.tasks import get_preset, scripted_actions, train_configs

CFG = train_configs()[62]


@pytest.fixture(scope="module")
def tiny_expert():
    return optimize_actions(CFG, "tiny", ExpertSettings(iterations=12, lr=0.1, score_every=3, select="score"))


def test_expert_beats_scripted_and_zero(tiny_expert):
    r = tiny_expert
    zero = env_score(CFG, np.zeros((get_preset("tiny").horizon, 3)), "tiny")
    scripted = env_score(CFG, scripted_actions(CFG, "tiny"), "tiny")
    assert abs(zero) < 0.05                  # the no-op leaves the dough where it was
    assert r.init_score == pytest.approx(scripted)
    assert r.score > scripted + 0.05, (r.score, scripted)
    assert r.score > zero + 0.4
    assert min(r.loss_curve) < r.loss_curve[0] - 1.0   # the optimiser lowered the loss
    assert len(r.loss_curve) == 13 and r.best_loss == r.loss_curve[r.best_iteration]
    assert r.score == max(s for _, s in [(0, r.init_score), *r.score_curve])  # best scored iterate kept
    assert np.abs(r.actions).max() <= 1.0 and r.actions.shape == (get_preset("tiny").horizon, 3)


def test_demo_records_what_the_env_observes(tiny_expert):
    p = get_preset("tiny")
    spec = DemoSpec("tiny", CFG.to_dict(), seed=3, settings=ExpertSettings(iterations=2, lr=0.1))
    arrays, meta = make_demo(spec)
    T = p.horizon
    assert arrays["points"].shape == (T, p.n_obs, 3) and arrays["goal"].shape == (T, p.n_goal, 3)
    assert arrays["tool"].shape == (T, 7) and arrays["action"].shape == (T, 3)
    assert all(np.isfinite(a).all() for a in arrays.values())
    # the first observation is the reset observation; the first tool pose is the configured start
    assert np.allclose(arrays["tool"][0, :3], CFG.roller_pos, atol=1e-6)
    assert meta["config"] == CFG.to_dict() and len(meta["loss_curve"]) == 3
    assert meta["expert_score"] == pytest.approx(env_score(CFG, arrays["action"], "tiny"), abs=1e-9)
    again, _ = make_demo(spec)
    for k in arrays:
        assert np.array_equal(arrays[k], again[k])  # deterministic


def test_bad_init_is_rejected():
    with pytest.raises(ValueError, match="init must be"):
        optimize_actions(CFG, "tiny", ExpertSettings(iterations=1, init="random"))


def test_select_by_loss_keeps_the_lowest_loss():
    r = optimize_actions(CFG, "tiny", ExpertSettings(iterations=4, lr=0.1))
    assert r.best_loss == min(r.loss_curve) and r.loss_curve[r.best_iteration] == r.best_loss
    assert r.score == pytest.approx(env_score(CFG, r.actions, "tiny"), abs=1e-6)


def test_the_emd_weight_changes_the_optimised_loss_and_only_then_the_fingerprint():
    from doughlab.tasks.metric import emd
    from doughlab.tasks.rollout import get_rollout

    s = ExpertSettings(iterations=1, lr=0.1)
    with pytest.raises(ValueError, match="emd_weight"):
        ExpertSettings(emd_weight=-1.0)
    p = get_preset("tiny")
    assert s.loss_preset(p) is p
    assert ExpertSettings(emd_weight=50.0).loss_preset(p).weights.emd == 50.0
    a = optimize_actions(CFG, "tiny", s, final_score=False)
    b = optimize_actions(CFG, "tiny", ExpertSettings(iterations=1, lr=0.1, emd_weight=300.0), final_score=False)
    assert a.loss_curve[0] < b.loss_curve[0]  # the loss adds 300 × the final EMD (> 0)
    start = get_rollout(CFG, p).run(torch.as_tensor(scripted_actions(CFG, "tiny")))
    d_final = emd(start.x[-1], get_rollout(CFG, p).target.particles, p.emd_samples)
    assert b.loss_curve[0] - a.loss_curve[0] == pytest.approx(300 * d_final, rel=0.15)
    grads = []
    for w in (0.0, 300.0):
        plan = torch.as_tensor(scripted_actions(CFG, "tiny"), dtype=torch.float32).requires_grad_(True)
        get_rollout(CFG, ExpertSettings(emd_weight=w).loss_preset(p)).loss(plan).backward()
        grads.append(plan.grad)
    assert (grads[1] - grads[0]).norm() > 0.05 * grads[0].norm()  # the EMD term steers the plan
    _fingerprint_changes_only_when_set(ExpertSettings(iterations=1, lr=0.1, emd_weight=1.0))


def _fingerprint_changes_only_when_set(changed: ExpertSettings) -> None:
    """Stores made before ``emd_weight``, ``softness``, ``reset_at_bounds`` and the relabelling fields
    (``init_actions``, ``fixed_steps``) existed keep their fingerprints; ``changed``, which sets one of them, makes
    another store."""
    from dataclasses import asdict

    from doughlab.data.demos import demo_jobs
    from doughlab.data.generate import job_fingerprint

    old_style = demo_jobs("tiny", episodes=1, settings=ExpertSettings(iterations=1, lr=0.1))[0]
    spec = asdict(old_style.args)
    del spec["settings"]["emd_weight"], spec["settings"]["softness"], spec["settings"]["reset_at_bounds"]
    del spec["init_actions"], spec["fixed_steps"]
    assert old_style.fingerprint == job_fingerprint({"preset": get_preset("tiny").summary(), "spec": spec})
    assert demo_jobs("tiny", episodes=1, settings=changed)[0].fingerprint != old_style.fingerprint


def test_the_softness_changes_the_optimised_contact_and_only_then_the_fingerprint():
    from doughlab.tasks.rollout import get_rollout

    p = get_preset("tiny")
    with pytest.raises(ValueError, match="softness"):
        ExpertSettings(softness=-1.0)
    with pytest.raises(ValueError, match="softness"):
        ExpertSettings(softness=float("nan"))
    assert ExpertSettings().loss_preset(p) is p and ExpertSettings(softness=p.opt_softness).loss_preset(p) is p
    hard = ExpertSettings(softness=0.0).loss_preset(p)
    assert hard.opt_softness == 0.0 and hard.weights == p.weights
    assert get_rollout(CFG, hard).softness == 0.0
    # the same plan, another contact model: the soft roller (666) pushes dough it does not touch, the hard one
    # (0, the env's) only dough inside it, so the episodes and their losses differ
    plan = torch.as_tensor(scripted_actions(CFG, "tiny"), dtype=torch.float32)
    soft_x = get_rollout(CFG, p).run(plan).x[-1]
    hard_x = get_rollout(CFG, hard).run(plan).x[-1]
    assert (soft_x - hard_x).abs().max() > 1e-3
    a = optimize_actions(CFG, "tiny", ExpertSettings(iterations=1, lr=0.1), final_score=False)
    b = optimize_actions(CFG, "tiny", ExpertSettings(iterations=1, lr=0.1, softness=0.0), final_score=False)
    assert a.loss_curve[0] != pytest.approx(b.loss_curve[0], rel=1e-4)
    _fingerprint_changes_only_when_set(ExpertSettings(iterations=1, lr=0.1, softness=0.0))


def test_the_projected_adam_changes_the_plan_and_only_then_the_fingerprint():
    # train-124 at tiny: the warm start leaves actions at the bound that the gradient pushes outwards
    kept = optimize_actions("train-124", "tiny", ExpertSettings(iterations=4, lr=0.3), final_score=False)
    reset = optimize_actions("train-124", "tiny", ExpertSettings(iterations=4, lr=0.3, reset_at_bounds=True),
                             final_score=False)
    assert kept.loss_curve[:2] == reset.loss_curve[:2]  # the same first step: nothing to reset before it
    assert kept.loss_curve != reset.loss_curve
    _fingerprint_changes_only_when_set(ExpertSettings(iterations=1, lr=0.1, reset_at_bounds=True))
