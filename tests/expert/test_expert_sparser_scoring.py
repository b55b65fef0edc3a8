"""`doughlab.bench.expert.sparser_scoring`: what shorter runs and sparser scoring keep, from every-iteration scores."""

import numpy as np
import pytest

from doughlab.bench.expert import scored_iterations, sparser_scoring


def _rows(curves: list[list[float]]) -> list[dict]:
    return [{"batched": {"score_curve": [[i, v] for i, v in enumerate(c)]}} for c in curves]


def test_scored_iterations_match_the_expert_schedule():
    assert scored_iterations(20, 3) == [0, 3, 6, 9, 12, 15, 18, 20]
    assert scored_iterations(4, 1) == [0, 1, 2, 3, 4]
    assert scored_iterations(5, 10) == [0, 5]


def test_best_score_per_budget_and_schedule_and_the_estimated_seconds():
    rng = np.random.default_rng(0)
    a = list(rng.uniform(0, 0.5, 41))
    a[7], a[9], a[40] = 0.9, 0.8, 0.85  # 7 is scored only every 1 or 7; 9 every 1 or 3; 40 at T = 40 always
    b = list(rng.uniform(0, 0.5, 41))
    b[0] = 0.6  # the warm start is always among the candidates
    phases = {"setup": 1.0, "forward": 41 * 0.4, "loss": 41 * 0.1, "backward": 40 * 0.5}
    out = sparser_scoring(_rows([a, b]), 40, phases, 0.25, budgets=(20, 40), everies=(1, 3))
    assert set(out) == {"T20_every1", "T20_every3", "T40_every1", "T40_every3"}
    assert out["T20_every1"]["per_config"] == [0.9, 0.6]
    assert out["T20_every3"]["per_config"] == [0.8, 0.6]
    assert out["T40_every3"]["per_config"] == [0.85, 0.6]
    assert out["T20_every3"]["mean"] == pytest.approx(0.7)
    assert out["T20_every3"]["scorings"] == 8
    # setup + 21 × (forward + loss) + 20 × backward + 8 scorings
    assert out["T20_every3"]["seconds_per_demo"] == pytest.approx(1.0 + 21 * 0.5 + 20 * 0.5 + 8 * 0.25)


def test_a_run_not_scored_at_every_iteration_is_refused():
    rows = [{"batched": {"score_curve": [[0, 0.1], [3, 0.2], [6, 0.3]]}}]
    with pytest.raises(ValueError, match="a score at every iteration"):
        sparser_scoring(rows, 6, {}, 0.1)
