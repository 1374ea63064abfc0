"""Fitting the role DP prior: stored experience, the compound-step sampler, eq. 4.11."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from scipy.special import softmax

from bayesrl.inference.role_prior import (
    RoleExperience,
    canonical_partition,
    coassignment_matrix,
    fit_role_posterior,
    importance_diagnostics,
    n_roles_per_draw,
    nearest_transferred_roles,
    partition_changes,
    partition_mode,
    select_policy,
)
from bayesrl.models.role_prior import (
    RoleData,
    TransferredRoles,
    build_role_prior,
    episode_log_probs,
)


@dataclass
class Decisions:
    features: np.ndarray
    mask: np.ndarray
    actions: np.ndarray
    unit: np.ndarray
    episode: np.ndarray


@dataclass
class FakeBattles:
    """Synthetic team decisions: i.i.d. random candidate features at every step."""

    d: Decisions
    returns: np.ndarray

    def decisions(self) -> Decisions:
        return self.d


def play(theta_units, n_episodes, rng, steps=30, n_actions=5):
    n_units, n_feat = theta_units.shape
    rows = n_episodes * steps * n_units
    g = rng.normal(size=(rows, n_actions, n_feat)).astype(np.float32)
    unit = np.tile(np.arange(n_units), n_episodes * steps)
    p = softmax(np.einsum("raf,rf->ra", g, theta_units[unit]), axis=1)
    actions = np.array([rng.choice(n_actions, p=row) for row in p])
    episode = np.repeat(np.arange(n_episodes), steps * n_units)
    returns = rng.uniform(4.0, 6.0, n_episodes)
    return FakeBattles(Decisions(g, np.ones(p.shape, bool), actions, unit, episode), returns)


UNIT_FEATURES = np.array([[40, 4.0], [40, 4.2], [40, 3.9], [110, 8.0], [110, 7.8], [90, 1.0]])
TRUE_ROLES = np.array([0, 0, 0, 1, 1, 2])


def expert_experience(rng, n_episodes=12):
    # Three clearly different roles: each prefers candidates high in a different feature.
    theta = 2.5 * np.array([[1.0, 0, 0, -1], [0, 1.0, 0, 1], [0, 0, 1.0, 0]])
    experience = RoleExperience(UNIT_FEATURES, (0.0, 10.0))
    experience.add(play(theta[TRUE_ROLES], n_episodes, rng), theta[TRUE_ROLES])
    return experience, theta


def test_experience_uses_the_mixture_of_behaviour_policies():
    rng = np.random.default_rng(0)
    experience = RoleExperience(UNIT_FEATURES, (0.0, 10.0))
    a, b = rng.normal(size=(6, 4)), rng.normal(size=(6, 4))
    experience.add(play(a, 3, rng), a)
    experience.add(play(b, 5, rng), b)
    data = experience.data()
    assert data.n_episodes == 8
    expected = np.log(
        3 / 8 * np.exp(episode_log_probs(a, data)) + 5 / 8 * np.exp(episode_log_probs(b, data))
    )
    assert data.log_behaviour == pytest.approx(expected, rel=1e-9)
    assert data.utility == pytest.approx(np.concatenate([r for r in experience._returns]) / 10)
    with pytest.raises(ValueError, match="leave the return bounds"):
        bad = play(a, 1, rng)
        bad.returns = np.array([11.0])
        experience.add(bad, a)


@pytest.mark.parametrize("start", ["apart", "shuffled"])
def test_sampler_finds_the_expert_partition_from_a_wrong_start(start):
    rng = np.random.default_rng(1)
    experience, _ = expert_experience(rng)
    model = build_role_prior(experience.data(), max_roles=6, sigma=3.0)
    assignment = np.arange(6) if start == "apart" else np.array([0, 1, 2, 0, 1, 2])
    theta0 = np.zeros((6, 4))
    idata = fit_role_posterior(
        model,
        draws=150,
        tune=150,
        seed=2,
        initvals={"assignment": assignment, "theta": theta0},
    )
    mode, frequency = partition_mode(idata)
    assert mode == canonical_partition(TRUE_ROLES)
    assert frequency > 0.8
    chosen = select_policy(idata)
    assert canonical_partition(chosen.assignment) == canonical_partition(TRUE_ROLES)
    co = coassignment_matrix(idata)
    assert co[0, 1] > 0.9 and co[3, 4] > 0.9 and co[0, 3] < 0.1 and co[5, 3] < 0.1
    assert set(idata.posterior["theta"].dims) == {"chain", "draw", "role", "action_feature"}
    assert n_roles_per_draw(idata)[-50:].mean() == pytest.approx(3, abs=0.2)


def test_selection_maximises_the_estimated_return():
    rng = np.random.default_rng(3)
    experience, _ = expert_experience(rng, n_episodes=6)
    data = experience.data()
    model = build_role_prior(data, structure="single")
    idata = fit_role_posterior(model, draws=40, tune=40, seed=4)
    chosen = select_policy(idata, fixed_assignment=np.zeros(6, int))
    all_log_u = idata.posterior["log_expected_return"].values.ravel()
    assert chosen.log_expected_return == pytest.approx(all_log_u.max())
    from bayesrl.models.role_prior import log_importance_return

    recomputed = log_importance_return(
        episode_log_probs(chosen.theta_units, data), data.log_behaviour, data.utility
    )
    assert recomputed == pytest.approx(chosen.log_expected_return, rel=1e-6)
    with pytest.raises(ValueError, match="pass fixed_assignment"):
        select_policy(idata)


def test_new_units_start_in_the_role_of_their_nearest_transferred_unit():
    old = TransferredRoles(np.zeros((2, 4)), UNIT_FEATURES[[0, 3]], np.array([1, 0]))
    got = nearest_transferred_roles(UNIT_FEATURES[[4, 1, 2]], old)
    assert got.tolist() == [0, 1, 1]


def test_partition_changes_count_moves_between_partitions():
    import arviz as az

    draws = np.array([[[0, 0, 1], [1, 1, 0], [0, 1, 1], [0, 1, 1], [2, 2, 2]]])
    idata = az.from_dict(posterior={"assignment": draws})
    # [0,0,1] and [1,1,0] are the same partition; then two changes.
    assert partition_changes(idata) == (2, 3)
    mode, frequency = partition_mode(idata)
    assert mode in {(0, 0, 1), (0, 1, 1)} and frequency == pytest.approx(0.4)
    assert coassignment_matrix(idata)[0, 1] == pytest.approx(0.6)


def test_importance_diagnostics_by_hand():
    # One unit, one decision per battle, two actions with features [1, 0] and [0, 0]:
    # θ = (log 3, 0) plays action 0 with probability 3/4 against the behaviour's 1/2.
    data = RoleData(
        features=np.tile(np.array([[1.0, 0.0], [0.0, 0.0]], np.float32), (3, 1, 1)),
        mask=np.ones((3, 2), bool),
        actions=np.array([0, 0, 1]),
        unit=np.zeros(3, int),
        episode=np.arange(3),
        log_behaviour=np.log(np.full(3, 0.5)),
        utility=np.array([0.2, 0.6, 0.9]),
        unit_features=np.zeros((1, 1)),
    )
    d = importance_diagnostics(np.array([[np.log(3.0), 0.0]]), data)
    # w = (1.5, 1.5, 0.5); w·u = (0.3, 0.9, 0.45).
    assert d.ess == pytest.approx(3.5**2 / (1.5**2 + 1.5**2 + 0.5**2))
    assert d.top_share == pytest.approx(0.9 / 1.65)
    assert (d.top_utility, d.max_utility, d.episodes) == (0.6, 0.9, 3)
    assert np.isnan(d.pareto_k)  # three battles: no tail to fit
    on_policy = importance_diagnostics(np.zeros((1, 2)), data)
    assert on_policy.ess == pytest.approx(3.0)
    assert on_policy.as_metrics("x_")["x_ess"] == pytest.approx(3.0)
