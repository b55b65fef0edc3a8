"""The batched expert: B configurations in one batched simulation equal B one-at-a-time optimisations.

Tolerances: the batched losses are bit-identical to the single scene's; the batched gradients differ from
the single scene's by float32 rounding (≤ 4e-6 on entries of magnitude ~50, i.e. ~1e-7 relative: torch
reduces the batched roller kinematics in another order). The optimisation amplifies such differences:
measured at tiny, lr 0.1, a 1e-7 relative change of the warm start moves a configuration's score after
12 iterations by up to 0.04 in the one-at-a-time expert itself, while after 3 iterations the batched and
one-at-a-time scores agree to ~1e-5. So the test runs 3 iterations and asks for per-scene losses within
1e-3 relative and scores within 2e-3 — far below any difference between configurations or settings.
"""

import numpy as np
import pytest
import torch

from doughlab.expert import BatchRollout, BatchScorer, ExpertSettings, env_score, optimize_actions, optimize_batch
from doughlab.expert.batch import _clip_per_scene
from doughlab.tasks import Rollout, scripted_actions, train_configs

CFGS = [train_configs()[i] for i in (0, 62, 124)]
SETTINGS = ExpertSettings(iterations=3, lr=0.1, score_every=1, select="score")


def test_batch_scorer_is_the_env_score():
    plans = np.stack([scripted_actions(c, "tiny") for c in CFGS])
    plans[1] = np.clip(plans[1] + 0.3, -1, 1)  # a different plan per scene
    got = BatchScorer(CFGS, "tiny").scores(plans)
    want = [env_score(c, plans[b], "tiny") for b, c in enumerate(CFGS)]
    assert got == pytest.approx(want, abs=1e-9)
    assert len(set(np.round(got, 3))) == 3  # three different scenes, three different scores


def test_batch_losses_and_gradients_are_the_single_scenes():
    plans = torch.tensor(np.stack([scripted_actions(c, "tiny") for c in CFGS]), dtype=torch.float32,
                         requires_grad=True)
    losses = BatchRollout(CFGS, "tiny").losses(plans)
    losses.sum().backward()
    for b, c in enumerate(CFGS):
        a = plans.detach()[b].clone().requires_grad_(True)
        loss = Rollout(c, "tiny", device="cpu").loss(a)
        loss.backward()
        assert float(losses[b].detach()) == pytest.approx(float(loss.detach()), rel=1e-6)
        assert torch.allclose(plans.grad[b], a.grad, rtol=1e-5, atol=1e-5 * float(a.grad.abs().max()))
        assert float(a.grad.abs().max()) > 1.0  # a real gradient


def test_batched_expert_equals_one_at_a_time():
    batched = optimize_batch(CFGS, "tiny", SETTINGS)
    for c, rb in zip(CFGS, batched, strict=True):
        rs = optimize_actions(c, "tiny", SETTINGS)
        assert len(rb.loss_curve) == len(rs.loss_curve) == 4
        assert rb.loss_curve == pytest.approx(rs.loss_curve, rel=1e-3)
        assert rb.init_score == pytest.approx(rs.init_score, abs=1e-9)
        assert [s for _, s in rb.score_curve] == pytest.approx([s for _, s in rs.score_curve], abs=2e-3)
        assert rb.score == pytest.approx(rs.score, abs=2e-3)
        # per-scene bookkeeping: the best scored iterate of this scene, its loss, its plan
        assert rb.score == max(s for _, s in [(0, rb.init_score), *rb.score_curve])
        assert rb.best_loss == rb.loss_curve[rb.best_iteration]
        assert np.abs(rb.actions).max() <= 1.0
    assert min(r.loss_curve[-1] - r.loss_curve[0] for r in batched) < -1.0  # it optimised


def test_batched_select_by_loss_scores_the_lowest_loss_plan():
    timings = {}
    rs = optimize_batch(CFGS[:2], "tiny", ExpertSettings(iterations=2, lr=0.1), timings=timings)
    assert set(timings) == {"setup", "forward", "loss", "backward", "score"}
    assert all(v > 0 for v in timings.values()) and sum(timings.values()) <= 2 * rs[0].seconds + 1e-6
    for c, r in zip(CFGS[:2], rs, strict=True):
        assert r.best_loss == min(r.loss_curve)
        assert r.score == pytest.approx(env_score(c, r.actions, "tiny"), abs=1e-6)


def test_gradient_clipping_is_per_scene():
    g = torch.tensor([[[3.0, 4.0, 0.0]], [[0.3, 0.4, 0.0]]])  # norms 5 and 0.5
    _clip_per_scene(g, 1.0)
    assert torch.allclose(g[0].norm(), torch.tensor(1.0), atol=1e-5)  # clipped
    assert torch.allclose(g[1], torch.tensor([[0.3, 0.4, 0.0]]))     # left alone


def test_bad_batch_input_is_refused():
    with pytest.raises(ValueError, match="at least one configuration"):
        optimize_batch([], "tiny", SETTINGS)
    with pytest.raises(ValueError, match="actions must have shape"):
        BatchScorer(CFGS[:2], "tiny").scores(np.zeros((3, 10, 3)))


def test_a_fixed_prefix_is_kept_and_the_rest_re_planned_from_the_given_plan():
    """``init_actions`` + ``fixed_steps`` (``doughlab demos relabel``): each scene's first steps stay the given plan
    to the bit, the rest moves, and the best plan scores at least the given one (it is among the scored)."""
    rng = np.random.default_rng(3)
    given = np.clip(np.stack([scripted_actions(c, "tiny") for c in CFGS[:2]])
                    + rng.normal(0, 0.3, (2, 10, 3)), -1, 1).astype(np.float32)
    fixed = [4, 7]
    rs = optimize_batch(CFGS[:2], "tiny", SETTINGS, init_actions=given, fixed_steps=fixed)
    for b, (r, t) in enumerate(zip(rs, fixed, strict=True)):
        assert r.init_score == pytest.approx(env_score(CFGS[b], given[b], "tiny"), abs=1e-9)
        assert r.score >= r.init_score
        assert r.best_iteration > 0  # it found a better plan than the given one ...
        assert np.array_equal(r.actions[:t], given[b, :t])  # ... without touching the kept steps
        assert np.abs(r.actions[t:] - given[b, t:]).max() > 1e-3
    # no fixed steps and the scripted plans given: the default run, to the bit
    scripted = np.stack([scripted_actions(c, "tiny") for c in CFGS[:2]])
    a = optimize_batch(CFGS[:2], "tiny", SETTINGS, init_actions=scripted, fixed_steps=[0, 0])
    b = optimize_batch(CFGS[:2], "tiny", SETTINGS)
    assert all(np.array_equal(x.actions, y.actions) and x.loss_curve == y.loss_curve for x, y in zip(a, b, strict=True))
    for bad in ([10, 0], [-1, 0], [1]):
        with pytest.raises(ValueError, match="fixed_steps must be 2 integers"):
            optimize_batch(CFGS[:2], "tiny", SETTINGS, init_actions=given, fixed_steps=bad)


def test_the_projected_step_drops_only_the_momentum_that_pushes_out_of_the_box():
    from doughlab.expert.optimize import clipped_step

    def run(reset: bool) -> tuple[torch.Tensor, torch.Tensor]:
        a = torch.tensor([0.99, -0.99, 0.0, 0.99], requires_grad=True)
        opt = torch.optim.Adam([a], lr=0.05)
        # the gradient pushes components 0 and 1 out through +1 / −1, component 2 inside, component 3 inwards
        a.grad = torch.tensor([-1.0, 1.0, -1.0, 1.0])
        clipped_step(opt, a, reset)
        return a.detach().clone(), opt.state[a]["exp_avg"].clone()

    kept_a, kept_m = run(False)
    reset_a, reset_m = run(True)
    assert torch.equal(kept_a, reset_a) and kept_a.tolist() == pytest.approx([1.0, -1.0, 0.05, 0.94])
    assert kept_m.tolist() == pytest.approx([-0.1, 0.1, -0.1, 0.1])
    assert reset_m.tolist() == pytest.approx([0.0, 0.0, -0.1, 0.1])  # only the two at a bound pushing outwards
    # the next step with the gradient turned: the reset components move back in at once, the kept ones stay put
    for reset, expect_inside in ((False, False), (True, True)):
        a = torch.tensor([1.0], requires_grad=True)
        opt = torch.optim.Adam([a], lr=0.05)
        for g in (-1.0, -1.0, -1.0, 0.5):
            a.grad = torch.tensor([g])
            clipped_step(opt, a, reset)
        assert (a.item() < 1.0) == expect_inside
