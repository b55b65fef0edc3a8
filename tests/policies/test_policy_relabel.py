"""DAgger-style relabelling (`doughlab demos relabel`): the store it writes, what the dataset makes of it, resume,
refusals — on real tiny demonstrations and a real (briefly trained) policy."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from doughlab.cli.main import app
from doughlab.data import DemoDataset, DemoStore
from doughlab.data.demos import generate_demos
from doughlab.evaluation.agents import load_plan_cache
from doughlab.expert import ExpertSettings
from doughlab.policies import TrainConfig, load_policy
from doughlab.policies.data import train_from_store
from doughlab.policies.relabel import RelabelError, from_step_draws, relabel_store
from doughlab.policies.runner import closed_loop

SETTINGS = ExpertSettings(iterations=3, lr=0.1, score_every=1, select="score")


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """Three tiny demonstrations, a BC policy trained 12 steps on them, and their relabelled store."""
    root = tmp_path_factory.mktemp("relabel")
    generate_demos(root / "demos", "tiny", episodes=3, workers=1, settings=SETTINGS, progress=False)
    cfg = TrainConfig(steps=12, batch_size=8, tensorboard=False, progress=False)
    train_from_store("bc", root / "demos", root / "bc", cfg, val_fraction=0.0, preset="tiny", setting="tool-frame")
    summary = relabel_store(root / "demos", root / "bc" / "best", root / "rel", from_steps=(2, 6), workers=1,
                            batch=2, settings=SETTINGS, progress=False)
    return root, summary


def test_the_store_holds_the_source_then_the_policy_prefix_and_the_experts_re_plan(made):
    root, summary = made
    assert summary["copied"] == 3 and summary["relabelled"] == 3 and summary["written"] == 3
    with DemoStore(root / "demos") as src, DemoStore(root / "rel") as st:
        assert st.episode_keys == [*src.episode_keys, "relabel_00000", "relabel_00001", "relabel_00002"]
        for i in range(3):  # the source's episodes, every step labelled
            assert np.array_equal(st.episode(i)["action"], src.episode(i)["action"])
            assert np.array_equal(st.episode(i)["labelled"], np.ones(10, np.float32))
        relabels = [st.episode(k) for k in st.episode_keys[3:]]
    names = sorted({e.meta["config_name"] for e in relabels})
    assert [e.meta["config_name"] for e in relabels] == names  # one per configuration, in name order
    policy = load_policy(root / "bc" / "best")
    acts, scores, ran, failed = closed_loop(policy, [e.meta["config"] for e in relabels], "tiny", 0)
    assert list(ran) == [10, 10, 10] and not failed.any()
    for b, (e, t) in enumerate(zip(relabels, from_step_draws(3, (2, 6), 0), strict=True)):
        assert e.meta["relabel"] == {"from_step": int(t)} and 2 <= t <= 6
        assert np.array_equal(e["labelled"], (np.arange(10) >= t).astype(np.float32))
        assert np.array_equal(e["action"][:t], acts[b, :t])  # the policy's own first t actions, to the bit
        assert e.meta["init_score"] == pytest.approx(scores[b], abs=1e-5)  # its plan is the policy's episode
        assert e.meta["expert_score"] >= e.meta["init_score"] - 1e-5  # the expert never does worse
    assert summary["policy_score_mean"] == pytest.approx(np.mean(scores), abs=1e-5)
    assert summary["relabel_score_mean"] > summary["policy_score_mean"]  # a policy of 12 steps is far from expert


def test_the_expert_agent_never_replays_a_relabelled_plan(made, tmp_path):
    root, _ = made
    with DemoStore(root / "rel") as st, DemoStore(tmp_path / "only", mode="w") as only:
        for k in st.episode_keys[3:]:
            e = st.episode(k)
            only.append_episode(k, e.arrays, e.meta)
        settings = st.episode(3).meta["settings"]
    assert load_plan_cache(tmp_path / "only", "tiny", settings) == {}
    src = load_plan_cache(root / "demos", "tiny", settings)
    rel = load_plan_cache(root / "rel", "tiny", settings)
    assert len(src) == 3 and rel.keys() == src.keys() and all(np.array_equal(rel[k], src[k]) for k in src)


def test_the_dataset_samples_labelled_steps_with_the_policy_history_before_them(made):
    root, _ = made
    d = DemoDataset(root / "rel", obs_frames=2, prev_actions=1)
    with DemoStore(root / "rel") as st:
        eps = [st.episode(i) for i in range(st.n_episodes)]
    assert len(d) == sum(int(e["labelled"].sum()) for e in eps) == 30 + sum(10 - e.meta["relabel"]["from_step"]
                                                                            for e in eps[3:])
    e, i = eps[3], d.episode_index.tolist().index(3)  # the first sample of the first relabelled episode
    t = e.meta["relabel"]["from_step"]
    assert int(d.step_index[i]) == t
    assert np.array_equal(d.obs["points"][i][0].numpy(), e["points"][t - 1])  # the policy's frame before t
    assert np.array_equal(d.obs["prev_action"][i][0].numpy(), e["action"][t - 1])  # and its action
    assert np.array_equal(d.actions[i].numpy(), e["action"][t])  # the target: the expert's action at t
    assert np.array_equal(d.action_low, np.concatenate([x["action"][x["labelled"] > 0] for x in eps]).min(0))


def test_a_rerun_resumes_and_other_inputs_or_bad_input_are_refused(made, tmp_path):
    root, _ = made
    again = relabel_store(root / "demos", root / "bc" / "best", root / "rel", from_steps=(2, 6), workers=1,
                          batch=2, settings=SETTINGS, progress=False)
    assert again["written"] == 0 and again["skipped"] == 3 and again["copied"] == 0 and again["episodes"] == 6
    cfg = TrainConfig(steps=3, batch_size=8, tensorboard=False, progress=False, seed=5)
    train_from_store("bc", root / "demos", tmp_path / "bc", cfg, val_fraction=0.0, preset="tiny",
                     setting="tool-frame")
    for policy, kwargs, changed in ((tmp_path / "bc" / "best", {}, "policy, policy_digest"),
                                    (root / "bc" / "best", {"from_steps": (2, 5)}, "from_steps"),
                                    (root / "bc" / "best", {"seed": 1}, "seed")):
        with pytest.raises(RelabelError, match=f"other inputs \\({changed} differ\\)"):
            relabel_store(root / "demos", policy, root / "rel", **{"from_steps": (2, 6), "settings": SETTINGS,
                                                                    "progress": False, **kwargs})
    with DemoStore(root / "rel") as st:
        assert st.n_episodes == 6  # nothing written was lost
    for kwargs, message in (({"from_steps": (0, 4)}, "1 ≤ lo ≤ hi < 10"), ({"from_steps": (5, 10)}, "< 10"),
                            ({"from_steps": (2, 6), "batch": 0}, "must be ≥ 1")):
        with pytest.raises(RelabelError, match=message):
            relabel_store(root / "demos", root / "bc" / "best", tmp_path / "x", **kwargs)
    with pytest.raises(RelabelError, match="no demonstration store"):
        relabel_store(tmp_path / "nothing", root / "bc" / "best", tmp_path / "x")
    with pytest.raises(RelabelError, match="must be a new store"):
        relabel_store(root / "demos", root / "bc" / "best", root / "demos")
    with pytest.raises(RelabelError, match="itself a relabelled store"):
        relabel_store(root / "rel", root / "bc" / "best", tmp_path / "x")
    with pytest.raises(RelabelError, match="cannot load the policy"):
        relabel_store(root / "demos", tmp_path / "no-policy", tmp_path / "x")


def test_cli_relabels_and_refuses_bad_input_in_one_line(made, tmp_path):
    root, _ = made
    runner = CliRunner()
    out = tmp_path / "cli"
    r = runner.invoke(app, ["demos", "relabel", str(root / "demos"), "--policy", str(root / "bc" / "best"), "--out",
                            str(out), "--from-steps", "3:3", "--configs", "1", "--iterations", "2", "--workers", "1",
                            "--batch", "1"])
    assert r.exit_code == 0, r.output
    summary = json.loads(r.stdout)
    assert summary["copied"] == 3 and summary["relabelled"] == 1 and summary["episodes"] == 4
    with DemoStore(out) as st:
        e = st.episode("relabel_00000")
        assert e.meta["relabel"] == {"from_step": 3} and e.meta["settings"]["iterations"] == 2
        assert st.attrs["relabel"]["policy_digest"] and st.attrs["relabel"]["from_steps"] == [3, 3]
        stats = st.summary()
    assert stats["expert_score_count"] == 4  # every episode, the re-plan's apart under "relabelled":
    assert stats["relabelled"] == {"episodes": 1, "expert_score_mean": pytest.approx(e.meta["expert_score"]),
                                   "policy_score_mean": pytest.approx(e.meta["init_score"])}
    r = runner.invoke(app, ["demos", "info", str(out)])
    assert r.exit_code == 0 and "relabelled" in r.output and "1 episodes" in r.output, r.output
    for args, message in ((["--from-steps", "3"], "--from-steps must be lo:hi"),
                          (["--from-steps", "a:b"], "--from-steps must be lo:hi"),
                          (["--configs", "0"], "--configs must be ≥ 1"),
                          (["--lr", "-1"], "lr must be a finite number > 0")):
        r = runner.invoke(app, ["demos", "relabel", str(root / "demos"), "--policy", str(root / "bc" / "best"),
                                "--out", str(tmp_path / "y"), *args])
        assert r.exit_code == 2 and r.stderr.count("\n") == 1 and message in r.stderr, r.output
    assert not (tmp_path / "y").exists()  # refused before anything was written
