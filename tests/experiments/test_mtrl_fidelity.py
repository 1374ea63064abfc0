"""Ch. 3 fidelity: the thesis figures use the thesis's class rule and new-class candidate."""

from __future__ import annotations

import numpy as np

from bayesrl.experiments.base import apply_settings
from bayesrl.experiments.mtrl import EXPERIMENT
from bayesrl.experiments.registry import get_figure
from bayesrl.inference.mdp_mixture import Hierarchy
from bayesrl.inference.task_posterior import TaskPosterior
from bayesrl.models.mdp_mixture import ClassPrior


def test_thesis_figures_take_the_most_probable_class_and_g0s_predictive() -> None:
    """Sec. 3.5: "the algorithm selects the most probable class assignment c, and then
    samples an MDP from class c"; Thompson sampling of the class stays the key's default."""
    assert EXPERIMENT.default_config().class_rule == "sample"
    for fig in ("fig3.4", "fig3.5", "fig3.6"):
        config = apply_settings(EXPERIMENT.default_config(), get_figure(fig).settings)
        assert config.class_rule == "map"
        assert config.agent_settings().class_rule == "map"
        assert config.agent_settings().new_class == "predictive"


def test_map_rule_always_plans_in_the_most_probable_class() -> None:
    prior = ClassPrior(np.zeros(2), np.ones(2), np.full(2, 3.0), np.full(2, 1.0))
    hierarchy = Hierarchy(
        np.array([[0.0, 0.0], [0.3, 0.3]]), np.full((2, 2), 0.5), np.array([3.0, 2.0]), 1.0, prior
    )
    post = TaskPosterior(hierarchy, 1.0, np.random.default_rng(0))
    p = post.class_probabilities()
    assert 0.3 < p.max() < 0.9  # a genuinely uncertain class posterior
    rng = np.random.default_rng(1)
    picks = {post.choose_class(rng, "map") for _ in range(50)}
    assert picks == {int(np.argmax(p))}
    assert len({post.choose_class(rng, "sample") for _ in range(200)}) > 1


def test_a_task_that_never_reaches_the_optimum_counts_at_all_its_steps() -> None:
    # Two test tasks with optimum −10 (2% tolerance: −10.2). The first reaches it in its
    # second episode (5 + 4 steps); the second never does (3 episodes, 30 steps in all). The
    # mean is (9 + 30) / 2, not 9 (the mean over the tasks that got there).
    from bayesrl.experiments.mtrl import _test_metrics
    from bayesrl.policies.mtrl import TaskOutcome

    def outcome(expected: list[float], steps: list[int]) -> TaskOutcome:
        return TaskOutcome(
            returns=np.array(expected),
            expected_returns=np.array(expected),
            steps=np.array(steps),
            optimal=-10.0,
            estimate=np.zeros(2),
            class_probabilities=np.ones(1),
        )

    reached = outcome([-12.0, -10.1, -10.0], [5, 4, 4])
    never = outcome([-13.0, -12.0, -11.0], [10, 10, 10])
    assert reached.steps_to_optimal() == 9
    assert never.steps_to_optimal() is None
    metrics = _test_metrics([reached, never], tolerance=0.02)
    assert metrics["steps_to_optimal"] == 19.5
    assert metrics["fraction_reaching_optimal"] == 0.5
