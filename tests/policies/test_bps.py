"""Bayesian Policy Search over role-based team policies (thesis ch. 4, alg. 6–7)."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from bayesrl.envs.battle import BattleCore, BattleMap, evaluate, expert_theta, play
from bayesrl.inference.role_prior import (
    RoleExperience,
    SelectedPolicy,
    canonical_partition,
    importance_diagnostics,
)
from bayesrl.models.role_prior import episode_log_probs, log_importance_return
from bayesrl.policies.bps import BayesianPolicySearch, BPSSettings, transferred_roles

#: Two archers against one: short battles, so importance weights stay tame.
SKIRMISH = BattleMap(
    "skirmish",
    16,
    8,
    friendly=(("archer", 3, 3), ("archer", 3, 5)),
    enemy=(("archer", 12, 4),),
)

FAST = BPSSettings(draws=30, tune=30, max_treedepth=3, eval_episodes=40)


@pytest.fixture(scope="module")
def skirmish_random_battles():
    """3000 battles of the uniform policy on :data:`SKIRMISH`."""
    core = BattleCore(SKIRMISH, max_epochs=20)
    rng = np.random.default_rng(0)
    behaviour = np.zeros((2, 20))
    experience = RoleExperience(core.unit_features(), core.return_bounds())
    experience.add(play(core, behaviour, 3000, rng), behaviour)
    return core, rng, behaviour, experience.data()


def test_importance_sampled_return_matches_on_policy_monte_carlo(skirmish_random_battles):
    core, rng, behaviour, data = skirmish_random_battles
    target = 0.1 * expert_theta(core)  # wins ~88% of battles, the behaviour ~56%
    # The recorded log-probabilities are the model's, episode by episode.
    assert episode_log_probs(behaviour, data) == pytest.approx(data.log_behaviour, abs=1e-6)
    low, high = core.return_bounds()
    on_policy = (evaluate(core, target, 3000, rng).returns - low) / (high - low)
    standard_error = on_policy.std() / np.sqrt(len(on_policy))
    assert on_policy.mean() - data.utility.mean() > 0.2  # the target really differs
    for estimator in ("ordinary", "weighted"):
        estimate = np.exp(
            log_importance_return(
                episode_log_probs(target, data), data.log_behaviour, data.utility, estimator
            )
        )
        assert estimate == pytest.approx(on_policy.mean(), abs=0.01 + 4 * standard_error)


def test_importance_diagnostics_flag_targets_far_from_the_behaviour(skirmish_random_battles):
    core, _, behaviour, data = skirmish_random_battles
    near = importance_diagnostics(0.1 * expert_theta(core), data)
    far = importance_diagnostics(0.3 * expert_theta(core), data)
    assert importance_diagnostics(behaviour, data).ess == pytest.approx(3000)
    assert 150 < near.ess < 500 and near.pareto_k < 0.7  # docs/decisions.md: ESS 275
    assert far.ess < 10 and far.pareto_k > 0.7 and far.top_share > 0.2


def test_auto_estimator_is_ordinary_on_observed_battles_and_weighted_on_its_own():
    core = BattleCore(1)
    rng = np.random.default_rng(3)
    auto = BayesianPolicySearch(core, BPSSettings(estimator="auto"), seed=0)
    assert auto.estimator == "ordinary"
    theta = expert_theta(core)
    auto.observe(play(core, theta, 2, rng), theta)
    assert auto.estimator == "ordinary" and auto.own_episodes == 0
    auto.act(3)
    assert auto.estimator == "weighted" and auto.own_episodes == 3
    for chosen in ("ordinary", "weighted"):
        explicit = BayesianPolicySearch(core, BPSSettings(estimator=chosen), seed=0)
        explicit.act(1)
        assert explicit.estimator == chosen
    with pytest.raises(ValueError, match="estimator"):
        BPSSettings(estimator="normalised")  # type: ignore[arg-type]


def test_bps_learns_to_win_map_1_from_expert_battles():
    core = BattleCore(1)
    rng = np.random.default_rng(1)
    search = BayesianPolicySearch(core, FAST, seed=2)
    before = search.evaluate()
    theta = expert_theta(core)
    search.observe(play(core, theta, 20, rng), theta)
    iteration = search.infer()
    assert before.win_rate <= 0.1
    assert iteration.evaluation.win_rate >= 0.85
    assert iteration.episodes == 20
    assert iteration.importance is not None and iteration.importance.episodes == 20
    # The ballista (unit 5) never shares a role with an archer: its expert row differs.
    roles = iteration.policy.assignment
    assert all(roles[5] != roles[u] for u in range(5))
    assert set(iteration.idata.posterior["assignment"].dims) == {"chain", "draw", "unit"}


@pytest.mark.parametrize(
    ("structure", "expected"), [("single", [0] * 6), ("independent", range(6))]
)
def test_fixed_structures_keep_their_assignments(structure, expected):
    core = BattleCore(1)
    search = BayesianPolicySearch(
        core, BPSSettings(structure=structure, draws=5, tune=5, max_treedepth=2), seed=3
    )
    iterations = search.run(10)
    assert [it.episodes for it in iterations] == [0, 10]
    assert iterations[-1].policy.assignment.tolist() == list(expected)
    assert "assignment" not in iterations[-1].idata.posterior


def test_transferred_roles_keep_only_occupied_roles_renumbered():
    theta = np.arange(12.0).reshape(4, 3)
    policy = SelectedPolicy(theta, np.array([3, 3, 1, 3]), np.zeros(2), 0.0)
    roles = transferred_roles(policy, np.eye(4), frozen=False)
    assert roles.assignments.tolist() == [0, 0, 1, 0]
    assert roles.theta.tolist() == [theta[3].tolist(), theta[1].tolist()]
    assert not roles.frozen
    assert canonical_partition([3, 3, 1, 3]) == (0, 0, 1, 0)


def test_transfer_starts_new_units_in_similar_old_roles():
    source = BattleCore(1)
    policy = SelectedPolicy(expert_theta(source)[[0, 5]], np.array([0] * 5 + [1]), np.zeros(9), 0)
    target = BattleCore(4)
    search = BayesianPolicySearch(target, FAST, transferred_roles(policy, source.unit_features()))
    kinds = target.unit_types[: target.n_friendly]
    start = search.policy.assignment
    assert [start[u] for u, k in enumerate(kinds) if k == "archer"] == [0] * kinds.count("archer")
    assert start[kinds.index("ballista")] == 1
    # The transferred roles already win on map 4 (they are the expert's rows).
    assert search.evaluate(40).win_rate >= 0.9


def test_bad_settings_are_named():
    with pytest.raises(ValueError, match="structure must be one of"):
        BPSSettings(structure="pairs")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="draws must be"):
        BPSSettings(draws=0)
    policy = SelectedPolicy(np.zeros((1, 20)), np.zeros(6, int), np.zeros(0), 0.0)
    with pytest.raises(ValueError, match="transferred roles need structure='dp'"):
        BayesianPolicySearch(
            BattleCore(1),
            BPSSettings(structure="single"),
            transferred_roles(policy, BattleCore(1).unit_features()),
        )


def test_a_restored_search_plays_the_battles_the_saved_one_would():
    """state()/restore() carry the stored battles, the policy and the generator: a search
    restored from another's state plays the same next battles; a state of another battle's
    units is refused, naming both."""
    core = BattleCore(1)
    saved = BayesianPolicySearch(core, seed=3)
    saved.act(4)
    restored, other = BayesianPolicySearch(core, seed=99), BayesianPolicySearch(core, seed=99)
    restored.restore(copy.deepcopy(saved.state()))  # as a save and load would
    assert restored.experience.n_episodes == 4 and restored.own_episodes == 4
    a, b, c = saved.act(3), restored.act(3), other.act(3)
    np.testing.assert_array_equal(a.returns, b.returns)
    assert saved.experience.n_episodes == restored.experience.n_episodes == 7
    assert not np.array_equal(a.returns, c.returns)  # the generator is what made them equal
    with pytest.raises(ValueError, match="not this battle's"):
        BayesianPolicySearch(BattleCore(2)).restore(saved.state())
    with pytest.raises(ValueError, match=r"a BayesianPolicySearch\.state\(\)"):
        restored.restore({"rng": saved.state()["rng"]})
