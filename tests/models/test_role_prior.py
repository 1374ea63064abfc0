"""The role DP prior (thesis ch. 4): CRP conditionals, policy log-probabilities, Û."""

from __future__ import annotations

import numpy as np
import pytensor
import pytensor.tensor as pt
import pytest
from scipy.special import softmax

from bayesrl.models.role_prior import (
    RoleData,
    TransferredRoles,
    build_role_prior,
    decision_log_probs,
    episode_log_probs,
    kernel_crp_log_prob,
    log_importance_return,
    mixture_log_density,
)


def direct_crp(c, f, log_width, alpha, n_roles, fixed_f=None, fixed_c=None):
    """Eq. 4.7–4.9 written out unit by unit, role by role."""
    all_f = f if fixed_f is None else np.concatenate([f, fixed_f])
    all_c = c if fixed_c is None else np.concatenate([c, fixed_c])
    n, phi, total = len(all_f), np.exp(log_width), 0.0
    for u in range(len(c)):
        others = [v for v in range(n) if v != u]
        k = {v: np.exp(-0.5 * np.sum((f[u] - all_f[v]) ** 2 / phi**2)) for v in others}
        occupied = {int(all_c[v]) for v in others}
        empty = n_roles - len(occupied)
        weight = np.array(
            [
                (n - 1) * sum(k[v] for v in others if all_c[v] == j) / sum(k.values())
                if j in occupied
                else alpha / empty
                for j in range(n_roles)
            ]
        )
        total += np.log(weight[c[u]] / weight.sum())
    return total


@pytest.mark.parametrize("with_fixed", [False, True])
def test_kernel_crp_matches_direct_computation(with_fixed):
    rng = np.random.default_rng(0)
    f = rng.normal(size=(5, 3))
    fixed_f = rng.normal(size=(3, 3)) if with_fixed else None
    fixed_c = np.array([0, 0, 2]) if with_fixed else None
    c_var, w_var = pt.lvector(), pt.dvector()
    compiled = pytensor.function(
        [c_var, w_var], kernel_crp_log_prob(c_var, f, w_var, 0.7, 4, fixed_f, fixed_c)
    )
    for _ in range(5):
        c, log_width = rng.integers(0, 4, 5), rng.normal(size=3)
        expected = direct_crp(c, f, log_width, 0.7, 4, fixed_f, fixed_c)
        assert kernel_crp_log_prob(c, f, log_width, 0.7, 4, fixed_f, fixed_c) == pytest.approx(
            expected, rel=1e-10
        )
        assert compiled(c, log_width) == pytest.approx(expected, rel=1e-10)


def test_kernel_crp_reduces_to_the_crp_for_wide_kernels():
    # With φ → ∞ every K = 1, so n_{-u,j} is the plain count of eq. 4.7.
    c = np.array([0, 0, 1, 0])
    got = kernel_crp_log_prob(c, np.eye(4), np.full(4, 30.0), 0.5, 3)
    n, a = 4, 0.5
    # unit 0, 1, 3 in a role of 2 others; unit 2 alone: 'new' slot, 2 empty slots.
    expected = 3 * np.log(2 / (n - 1 + a)) + np.log(a / 2 / (n - 1 + a))
    assert got == pytest.approx(expected, rel=1e-6)


def test_narrow_kernel_does_not_underflow():
    f = np.array([[0.0], [50.0], [100.0]])
    value = kernel_crp_log_prob(np.array([0, 0, 1]), f, np.array([-5.0]), 1.0, 3)
    assert np.isfinite(value)


def _toy_data(rng, n_episodes=30, steps=3, n_actions=3, n_feat=2, theta=None):
    """One unit, fixed features per step (same in every episode): E_θ[u] is analytic."""
    g = rng.normal(size=(steps, n_actions, n_feat)).astype(np.float32)
    theta = np.zeros((1, n_feat)) if theta is None else theta
    actions = np.concatenate(
        [
            [rng.choice(n_actions, p=softmax(g[t] @ theta[0])) for t in range(steps)]
            for _ in range(n_episodes)
        ]
    )
    features = np.tile(g, (n_episodes, 1, 1))
    episode = np.repeat(np.arange(n_episodes), steps)
    utility = np.bincount(episode, weights=(actions == 0), minlength=n_episodes) / steps
    utility = 0.05 + 0.9 * utility
    data = RoleData(
        features,
        np.ones(features.shape[:2], bool),
        actions,
        np.zeros(len(actions), int),
        episode,
        np.zeros(n_episodes),
        utility,
        np.zeros((1, 1)),
    )
    return g, data


def test_decision_log_probs_is_log_softmax_with_masks():
    rng = np.random.default_rng(1)
    features = rng.normal(size=(4, 3, 2)).astype(np.float32)
    mask = np.array([[1, 1, 1], [1, 0, 1], [0, 1, 1], [1, 1, 0]], bool)
    actions = np.array([0, 2, 1, 1])
    theta = rng.normal(size=(2, 2))
    unit = np.array([0, 1, 1, 0])
    got = decision_log_probs(theta, features, mask, actions, unit)
    for r in range(4):
        logits = features[r].astype(float) @ theta[unit[r]]
        p = np.where(mask[r], np.exp(logits), 0.0)
        assert got[r] == pytest.approx(np.log(p[actions[r]] / p.sum()), rel=1e-6)


def test_ordinary_importance_estimate_matches_the_analytic_return():
    rng = np.random.default_rng(2)
    g, data = _toy_data(rng, n_episodes=4000)
    data = RoleData(**{**data.__dict__, "log_behaviour": episode_log_probs(np.zeros((1, 2)), data)})
    target = np.array([[1.5, -0.5]])
    exact = 0.05 + 0.9 * np.mean([softmax(g[t] @ target[0])[0] for t in range(len(g))])
    estimate = np.exp(
        log_importance_return(episode_log_probs(target, data), data.log_behaviour, data.utility)
    )
    assert estimate == pytest.approx(exact, abs=0.02)
    # Behaviour = target: both estimators are the plain mean.
    same = episode_log_probs(np.zeros((1, 2)), data)
    for est in ("ordinary", "weighted"):
        value = log_importance_return(same, data.log_behaviour, data.utility, est)
        assert np.exp(value) == pytest.approx(data.utility.mean(), rel=1e-9)


def test_importance_estimates_agree_between_numpy_and_pytensor():
    rng = np.random.default_rng(3)
    lt, lb, u = rng.normal(size=6), rng.normal(size=6), rng.uniform(0.1, 1, 6)
    for est in ("ordinary", "weighted"):
        sym = log_importance_return(pt.as_tensor(lt), pt.as_tensor(lb), pt.as_tensor(u), est)
        assert sym.eval() == pytest.approx(log_importance_return(lt, lb, u, est), rel=1e-12)
    w = np.exp(lt - lb)
    assert np.exp(log_importance_return(lt, lb, u, "weighted")) == pytest.approx(
        (w * u).sum() / w.sum()
    )


def test_mixture_log_density_weights_policies_by_their_episodes():
    log_d = np.log(np.array([[0.2, 0.4], [0.1, 0.7]]))
    got = mixture_log_density(log_d, [1, 3])
    assert np.exp(got) == pytest.approx([0.25 * 0.2 + 0.75 * 0.4, 0.25 * 0.1 + 0.75 * 0.7])
    with pytest.raises(ValueError, match="counts must be positive"):
        mixture_log_density(log_d, [0, 3])


def test_model_logp_is_the_sum_of_its_factors():
    rng = np.random.default_rng(4)
    _, data = _toy_data(rng, n_episodes=5)
    data = RoleData(
        **{
            **data.__dict__,
            "unit_features": np.array([[1.0, 2.0]]),
            "log_behaviour": rng.normal(size=5),
        }
    )
    model = build_role_prior(data, max_roles=2, sigma=2.0, alpha=0.5)
    point = {
        "theta": rng.normal(size=(2, 2)),
        "assignment": np.array([1]),
        "log_kernel_width": np.array([0.3, -0.2]),
    }
    logp = model.compile_logp()(
        {
            "theta": point["theta"],
            "assignment": point["assignment"],
            "log_kernel_width": point["log_kernel_width"],
        }
    )
    theta_units = point["theta"][point["assignment"]]
    log_u = log_importance_return(
        episode_log_probs(theta_units, data), data.log_behaviour, data.utility
    )
    from scipy.stats import norm

    prior = (
        norm(0, 2).logpdf(point["theta"]).sum()
        + norm(0, 1).logpdf(point["log_kernel_width"]).sum()
        + np.log(0.5)
    )  # uniform Categorical over 2 slots
    crp = np.log(1 / 2)  # one unit alone: two empty slots share α equally
    assert logp == pytest.approx(log_u + prior + crp, rel=1e-8)


def test_frozen_transferred_roles_are_constants():
    rng = np.random.default_rng(5)
    _, data = _toy_data(rng, n_episodes=3)
    data = RoleData(**{**data.__dict__, "unit_features": np.array([[1.0]])})
    old = TransferredRoles(np.ones((2, 2)), np.array([[0.0], [2.0]]), np.array([0, 1]))
    model = build_role_prior(data, max_roles=1, transferred=old)
    assert {v.name for v in model.free_RVs} == {"theta_new", "assignment", "log_kernel_width"}
    thawed = TransferredRoles(old.theta, old.unit_features, old.assignments, frozen=False)
    model = build_role_prior(data, max_roles=1, transferred=thawed)
    assert model["theta"].owner.inputs[2].eval() == pytest.approx(
        np.concatenate([old.theta, np.zeros((1, 2))])
    )


def test_bad_inputs_are_named():
    rng = np.random.default_rng(6)
    _, data = _toy_data(rng, n_episodes=3)
    with pytest.raises(ValueError, match="utility must lie in"):
        RoleData(**{**data.__dict__, "utility": np.zeros(3)})
    with pytest.raises(ValueError, match="chosen actions are masked"):
        RoleData(**{**data.__dict__, "mask": np.zeros_like(data.mask)})
    with pytest.raises(ValueError, match="structure must be one of"):
        build_role_prior(data, structure="pairs")  # type: ignore[arg-type]


def test_masked_actions_with_huge_logits_do_not_overflow_the_normaliser():
    # An invalid action whose features give a logit 1000 above the valid ones.
    features = np.array([[[1.0], [2.0], [1000.0]]], dtype=np.float32)
    mask = np.array([[True, True, False]])
    data = RoleData(
        features,
        mask,
        np.array([1]),
        np.array([0]),
        np.array([0]),
        np.zeros(1),
        np.ones(1),
        np.zeros((1, 1)),
    )
    model = build_role_prior(data, structure="single", sigma=3.0)
    from scipy.stats import norm

    logp = model.compile_logp()({"theta": np.array([[1.0]])})
    value = logp - norm(0, 3).logpdf(1.0)
    expected = episode_log_probs(np.array([[1.0]]), data)[0]
    assert value == pytest.approx(expected) and expected == pytest.approx(-np.log1p(np.e**-1))
