"""The preference posterior: bank, sampler, MAP, concentration and the sampler-free reference."""

from __future__ import annotations

from dataclasses import replace
from typing import Any, ClassVar

import numpy as np
import pytest
from gymnasium import spaces
from numpy.typing import NDArray

from bayesrl.envs import make_core
from bayesrl.envs.core import BatchedCore, StepResult
from bayesrl.envs.rollout import rollout_from
from bayesrl.inference.preference import PreferencePosterior, SamplerSettings
from bayesrl.inference.preference_bank import BankSpec, build_bank
from bayesrl.inference.preference_reference import compare_with_reference, reference_posterior
from bayesrl.models.policy import SoftmaxPolicy, parametric_controller
from bayesrl.models.preference import bank_log_density, preference_model
from bayesrl.policies.preference.domains import PreferenceDomain, policy_distance
from bayesrl.policies.preference.expert import AutomatedExpert
from bayesrl.policies.preference.queries import QuerySettings, random_query

STEP = 0.25


class LineCore(BatchedCore):
    """A point on a line, deterministic: action 0 moves it left by 0.25, action 1 right.

    Features φ(s) = (x, 1): a two-action softmax with 4 parameters.
    """

    observation_names: ClassVar[tuple[str, ...]] = ("x",)

    def __init__(self, max_steps: int = 20) -> None:
        self.max_steps = max_steps
        self.observation_space = spaces.Box(-10.0, 10.0, (1,), np.float64)
        self.action_space = spaces.Discrete(2)
        self.n_features = 2

    def reset(self, n: int, rng: np.random.Generator) -> NDArray[np.float64]:
        return rng.uniform(-1.0, 1.0, (n, 1))

    def step(self, state: Any, action: Any, rng: np.random.Generator) -> StepResult:
        nxt = state + STEP * (2.0 * action[:, None] - 1.0)
        return StepResult(nxt, -np.abs(nxt[:, 0]), self.terminal(nxt))

    def observe(self, state: Any) -> Any:
        return state

    def features(self, obs: Any) -> Any:
        return np.concatenate([obs, np.ones_like(obs)], axis=-1)

    def terminal(self, obs: Any) -> NDArray[np.bool_]:
        return np.zeros(obs.shape[:-1], dtype=bool)


#: The target: push towards 0 (logit difference right − left = −4x).
TARGET = np.array([2.0, 0.0, -2.0, 0.0])


def line_domain(K: int = 4, deterministic_target: bool = False) -> PreferenceDomain:
    core = LineCore()
    policy = SoftmaxPolicy(n_features=2, n_actions=2)
    stochastic = parametric_controller(policy, TARGET, core)

    def target(obs: Any, rng: np.random.Generator) -> Any:
        if deterministic_target:
            return (obs[:, 0] < 0).astype(np.int64)
        return stochastic(obs, rng)

    return PreferenceDomain(
        name="line",
        core=core,
        policy=policy,
        action_table=np.array([[-1.0], [1.0]]),
        start_sampler=lambda n, rng: rng.uniform(-1.0, 1.0, (n, 1)),
        K=K,
        horizon=20,
        target=target,
    )


SMALL = SamplerSettings(draws=150, tune=300, chains=2, bank_size=24, max_treedepth=8)
PHI_GRID = np.stack([np.linspace(-1.5, 1.5, 13), np.ones(13)], axis=-1)


def ask(domain: PreferenceDomain, posterior: PreferencePosterior, n: int, rng: Any) -> tuple:
    expert = AutomatedExpert(domain, n_sims=4)
    queries, ys = [], []
    for _ in range(n):
        q, _ = random_query(domain, posterior, QuerySettings(), rng)
        queries.append(q)
        ys.append(expert.answer(q, rng))
    return queries, np.array(ys)


def test_rollout_from_starts_where_told_and_has_exactly_k_steps() -> None:
    core = make_core("bayesrl/MountainCar-v0")
    policy = SoftmaxPolicy(n_features=8, n_actions=2)
    starts = np.array([[0.49, 0.07], [-0.5, 0.0]])  # the first reaches the goal at once
    traj = rollout_from(core, policy, np.zeros((2, 16)), starts, 10, np.random.default_rng(0))
    np.testing.assert_allclose(traj.observations[:, 0], starts)
    assert traj.mask.shape == (2, 10)
    assert traj.mask[0].sum() == 1 and traj.mask[1].all()


def test_bank_proposal_density_is_the_mixture_of_its_proposals() -> None:
    domain = line_domain()
    rng = np.random.default_rng(1)
    posterior = PreferencePosterior(domain.bank_spec, settings=SMALL, rng=rng)
    queries, ys = ask(domain, posterior, 2, rng)
    proposals = rng.normal(size=(5, 4))
    bank = build_bank(domain.bank_spec, queries, ys, proposals, rng)
    per_policy = np.stack([bank_log_density(p, bank, domain.policy) for p in proposals])
    expected = np.log(np.mean(np.exp(per_policy), axis=0))
    np.testing.assert_allclose(bank.log_proposal, expected, rtol=1e-10)
    # Trajectory n of every query was drawn by proposal n: it has positive density under it.
    assert bank.dist_i.shape == (2, 5)


@pytest.fixture(scope="module")
def learned() -> dict[str, Any]:
    """One learner on the line: posterior summaries after 0, 6 and 20 random queries."""
    domain = line_domain(deterministic_target=True)
    rng = np.random.default_rng(7)
    posterior = PreferencePosterior(domain.bank_spec, settings=SMALL, rng=rng)
    out: dict[str, Any] = {"domain": domain, "posterior": posterior}
    out["distance_0"] = policy_distance(domain.policy, posterior.samples, TARGET, PHI_GRID)
    queries, ys = ask(domain, posterior, 20, rng)
    posterior.update(queries[:6], ys[:6])
    out["nutpie_model"] = posterior._nutpie
    out["distance_6"] = policy_distance(domain.policy, posterior.samples, TARGET, PHI_GRID)
    out["samples_6"] = posterior.samples.copy()
    out["queries_6"] = (queries[:6], ys[:6])
    out["diag_6"] = posterior.history[-1]
    for n in (12, 20):
        posterior.update(queries[:n], ys[:n])
    out["distance_20"] = policy_distance(domain.policy, posterior.samples, TARGET, PHI_GRID)
    return out


def test_posterior_concentrates_on_the_target_policy(learned: dict[str, Any]) -> None:
    # Mean total variation of the actions of posterior draws against the target's.
    d0, d6, d20 = learned["distance_0"], learned["distance_6"], learned["distance_20"]
    assert d0 > 0.3
    assert d6 < 0.8 * d0
    assert d20 < 0.7 * d6
    assert d20 < 0.15


def test_every_update_reports_converged_chains(learned: dict[str, Any]) -> None:
    for diag in learned["posterior"].history:
        assert diag.r_hat_max < 1.1
        assert diag.ess_bulk_min > 50
        assert diag.divergences == 0


def test_default_sampler_builds_its_model_once_and_swaps_the_bank(
    learned: dict[str, Any],
) -> None:
    posterior = learned["posterior"]
    assert posterior.settings.sampler == "nutpie"
    assert posterior._nutpie is learned["nutpie_model"]  # 6, 12, 20 queries: one model
    assert posterior.idata.posterior["theta"].shape == (2, SMALL.draws, 4)
    assert posterior.bank.n_queries == 20


def test_map_is_the_highest_energy_draw(learned: dict[str, Any]) -> None:
    """Energies against the compiled PyMC log-density of the model on the last bank (the
    graph PyMC's samplers sample, against the energies nutpie's log-density reports)."""
    posterior = learned["posterior"]
    model = preference_model(
        posterior.bank,
        learned["domain"].policy,
        posterior.prior_mu,
        posterior.prior_sigma,
        posterior.sigma_r,
    )
    assert [v.name for v in model.value_vars] == ["theta"]  # no transform, no Jacobian
    logp = model.compile_logp()
    reference = np.array([logp({"theta": theta}) for theta in posterior.samples])
    assert np.isfinite(reference).all() and np.ptp(reference) > 1.0  # the draws differ
    # Measured: agreement to 3.3e-9 relative (PyMC's log Φ is not scipy's log_ndtr).
    np.testing.assert_allclose(posterior.energy, reference, rtol=1e-7, atol=0.0)
    best = int(np.argmax(reference))
    assert reference[best] > np.delete(reference, best).max() + 1e-5  # an unambiguous MAP
    np.testing.assert_array_equal(posterior.map_theta, posterior.samples[best])
    np.testing.assert_allclose(posterior.mean_theta, posterior.samples.mean(axis=0))


@pytest.fixture(scope="module")
def reference_6(learned: dict[str, Any]) -> Any:
    """Fresh-simulation importance sampling from 6000 prior draws, given the first 6 answers."""
    queries, ys = learned["queries_6"]
    return reference_posterior(
        learned["domain"].bank_spec, queries, ys, 6000, 8, np.random.default_rng(3)
    )


def test_default_posterior_agrees_with_importance_sampling_from_the_prior(
    learned: dict[str, Any], reference_6: Any
) -> None:
    """The bank likelihood + the default sampler against fresh-simulation IS (no bank, no
    sampler)."""
    assert reference_6.ess > 100
    cmp = compare_with_reference(learned["samples_6"], reference_6)
    assert cmp["max_abs_mean_z"] < 0.5
    assert 0.6 < cmp["sd_ratio_min"] and cmp["sd_ratio_max"] < 1.5


def test_nuts_reuses_its_compiled_step_and_agrees_with_the_reference(
    learned: dict[str, Any], reference_6: Any
) -> None:
    queries, ys = learned["queries_6"]
    nuts = replace(SMALL, sampler="nuts", draws=200, tune=300)
    posterior = PreferencePosterior(
        learned["domain"].bank_spec, settings=nuts, rng=np.random.default_rng(11)
    )
    posterior.update(queries[:3], ys[:3])
    step = posterior._step
    posterior.update(queries, ys)  # a bank of another size: pm.set_data, no new compile
    assert posterior._step is step
    assert posterior.idata.posterior.sizes["draw"] == 200
    cmp = compare_with_reference(posterior.samples, reference_6)
    assert cmp["max_abs_mean_z"] < 0.5
    assert 0.6 < cmp["sd_ratio_min"] and cmp["sd_ratio_max"] < 1.5
    assert posterior.history[-1].r_hat_max < 1.1


def test_a_flagged_update_is_sampled_again_at_twice_the_length(
    learned: dict[str, Any],
) -> None:
    """retry_r_hat = 1 flags every update (an R-hat is never exactly 1): the update is
    sampled twice, the second run twice as long and thinned back to ``draws`` per chain, its
    diagnostics those of the second run; with retry_r_hat = inf the first run is kept and is
    the default learner's run bit for bit (the retry draws nothing from the learner's rng)."""
    import dataclasses

    domain = learned["domain"]
    runs = {}
    for name, threshold in (("always", 1.0), ("never", float("inf"))):
        settings = dataclasses.replace(SMALL, retry_r_hat=threshold)
        rng = np.random.default_rng(7)  # as the fixture's learner
        posterior = PreferencePosterior(domain.bank_spec, settings=settings, rng=rng)
        queries, ys = ask(domain, posterior, 20, rng)
        runs[name] = (posterior, posterior.update(queries[:6], ys[:6]))
    (always, diag_always), (never, diag_never) = runs["always"], runs["never"]
    assert diag_always.attempts == 2 and diag_never.attempts == 1
    assert always.idata.posterior["theta"].shape == (2, SMALL.draws, 4)
    assert always.samples.shape == never.samples.shape
    assert not np.array_equal(always.samples, never.samples)
    assert learned["diag_6"].attempts == 1  # the default kept its first run: the same draws
    np.testing.assert_array_equal(never.samples, learned["samples_6"])
    assert diag_always.r_hat_max < 1.1
    with pytest.raises(ValueError, match="retry_r_hat must be at least 1"):
        SamplerSettings(retry_r_hat=0.5).validate()


def test_bad_settings_are_named() -> None:
    with pytest.raises(ValueError, match="prior_fraction"):
        SamplerSettings(prior_fraction=2.0).validate()
    with pytest.raises(ValueError, match="sigma_r"):
        PreferencePosterior(line_domain().bank_spec, sigma_r=0.0)
    with pytest.raises(ValueError, match="at least one"):
        build_bank(line_domain().bank_spec, [], np.array([]), np.zeros((2, 4)), None)  # type: ignore[arg-type]
    assert isinstance(line_domain().bank_spec, BankSpec)


@pytest.mark.parametrize("sampler", ["nutpie", "slice"])
def test_a_restored_posterior_updates_as_the_saved_one_would(sampler: str) -> None:
    """state()/restore() carry everything the next update reads: the bank's proposals come
    from the sample, the chains start at its draws and PyMC's Slice keeps its tuned widths
    from one update to the next (nutpie's tuning starts afresh at every update)."""
    import copy

    domain = line_domain()
    settings = SamplerSettings(sampler=sampler, draws=30, tune=30, chains=2, bank_size=6)
    rng = np.random.default_rng(3)
    saved = PreferencePosterior(domain.bank_spec, settings=settings, rng=rng)
    queries, ys = ask(domain, saved, 3, rng)
    saved.update(queries[:2], ys[:2])
    state, rng_state = copy.deepcopy(saved.state()), copy.deepcopy(rng.bit_generator.state)
    saved.update(queries, ys)

    other_rng = np.random.default_rng(99)
    restored = PreferencePosterior(domain.bank_spec, settings=settings, rng=other_rng)
    restored.restore(state)
    other_rng.bit_generator.state = rng_state
    restored.update(queries, ys)
    np.testing.assert_array_equal(restored.samples, saved.samples)
    np.testing.assert_array_equal(restored.energy, saved.energy)
    assert restored.map_theta.tolist() == saved.map_theta.tolist()
