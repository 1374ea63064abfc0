"""Active policy learning from trajectory preference queries (thesis ch. 6, sec. 6.3–6.4).

The learner never sees a reward. It shows an expert pairs of K-step trajectories from a
common start state (TPQs), the expert says which one looks more like its target behaviour,
and the learner updates its posterior over the target policy θ* (sec. 6.2; the model is
:mod:`bayesrl.models.preference`, the sampler :mod:`bayesrl.inference.preference`).

Query selection (sec. 6.3, 6.4.1):

- ``random``: a start state from P̂0 and two policies drawn i.i.d. from the *prior*.
- ``qbd``, query by disagreement (sec. 6.3.1): start states from P̂0 and policy pairs from the
  posterior until the disagreement g = E f(ξ_i, ξ_j) (estimated from sampled K-step
  trajectories) exceeds t with Φ(t/σ_r) = 0.95; after ``qbd_tries`` draws the most
  disagreeing pair is used.
- ``ebc``, expected belief change (sec. 6.3.2): ``n_candidates`` candidate queries from
  posterior pairs; each scored by the expected variational distance between the current and
  the updated posterior (:func:`expected_belief_change`), the ratio of normalising constants
  estimated from prior draws.
- ``pairwise-gp``: the peer a user might reach for, BoTorch's ``PairwiseGP`` (probit
  preference likelihood, Chu & Ghahramani 2005) over policy parameters with the analytic EUBO
  acquisition (Lin et al. 2022), asking the same expert about the same kind of queries.

The :class:`AutomatedExpert` knows a target controller and answers by the model's own response
distribution, y ~ Bernoulli(Φ((d(ξ_j) − d(ξ_i))/σ_r)), with d estimated from its own
trajectories (sec. 6.4.1). Each domain's target is a hand-designed controller of
:mod:`bayesrl.policies.reference` (see :data:`DOMAINS`).
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from scipy import special, stats
from tqdm.auto import tqdm

from bayesrl.envs import make_core
from bayesrl.envs.bicycle import FALL_ANGLE, MAX_HANDLEBAR, Y_F, L
from bayesrl.envs.cartpole import THETA_THRESHOLD, X_THRESHOLD
from bayesrl.envs.core import BatchedCore, check_positive, check_positive_int
from bayesrl.inference.preference import (
    BankSpec,
    PreferencePosterior,
    SamplerSettings,
    UpdateDiagnostics,
    controller_from,
    kernel_arrays,
    rollout_from,
    simulated_dissimilarity,
)
from bayesrl.models.preference import (
    PRIOR_MU,
    PRIOR_SIGMA,
    SIGMA_R,
    StateActionKernel,
    TrajectoryPreferenceQuery,
    response_probability,
    state_action_distance,
    trajectory_distance,
)
from bayesrl.policies.learners import evaluate, parametric_controller
from bayesrl.policies.parametric import SoftmaxPolicy, policy_for
from bayesrl.policies.reference import reference_controller
from bayesrl.policies.rollout import rollout

FloatArray = NDArray[np.float64]
StartSampler = Callable[[int, np.random.Generator], FloatArray]
Controller = Callable[[FloatArray, np.random.Generator], NDArray[Any]]
STRATEGIES = ("random", "qbd", "ebc")


# --- P̂0: candidate start states of queries, per domain (sec. 6.3, 6.4.2) -------------------


def mountain_car_starts(n: int, rng: np.random.Generator) -> FloatArray:
    """P̂0 for mountain car: uniform on the state box, x ∈ [−1.2, 0.5), v ∈ [−0.07, 0.07]."""
    return np.stack([rng.uniform(-1.2, 0.5, n), rng.uniform(-0.07, 0.07, n)], axis=-1)


def acrobot_starts(n: int, rng: np.random.Generator) -> FloatArray:
    """P̂0 for the acrobot: both angles uniform on [−π, π), both rates uniform on [−2, 2]."""
    angles = rng.uniform(-np.pi, np.pi, (n, 2))
    return np.concatenate([angles, rng.uniform(-2.0, 2.0, (n, 2))], axis=1)


def cartpole_starts(n: int, rng: np.random.Generator) -> FloatArray:
    """P̂0 for cart-pole: x ∈ ±1.2, ẋ ∈ ±0.5, ω ∈ ±6°, ω̇ ∈ ±0.5 (half the failure bounds)."""
    scale = np.array([X_THRESHOLD / 2, 0.5, THETA_THRESHOLD / 2, 0.5])
    state = rng.uniform(-1.0, 1.0, (n, 4)) * scale
    return np.concatenate([state, np.zeros((n, 1))], axis=1)


def bicycle_starts(n: int, rng: np.random.Generator) -> FloatArray:
    """P̂0 for the bicycle: near-balanced states only (sec. 6.4.2).

    (ω, ω̇, θ, θ̇) uniform within ±(π/15 · 0.1, 0.1, 80° · 0.05, 0.1), i.e. a tenth of the fall
    angle; upright elsewhere, back tyre at the origin heading along +y. Most other states
    spiral into a fall whatever the policy does, which makes queries uninformative.
    """
    state = np.zeros((n, 9))
    state[:, Y_F] = L
    scale = np.array([0.1 * FALL_ANGLE, 0.1, 0.05 * MAX_HANDLEBAR, 0.1])
    state[:, :4] = rng.uniform(-1.0, 1.0, (n, 4)) * scale
    return state


@dataclass(frozen=True)
class DomainSpec:
    """A chapter-6 benchmark: the env variant, its action vectors, P̂0, K and horizon."""

    env_id: str
    kwargs: dict[str, Any]
    action_table: FloatArray
    start_sampler: StartSampler
    K: int
    horizon: int
    description: str


#: The four domains of sec. 6.4.1. Actions enter the kernel as the thesis's real vectors:
#: the push ±1 (mountain car), the torque −1, 0, +1 (acrobot), the force direction −1, 0, +1
#: (cart-pole), (torque ∈ {−1, 0, 1}, displacement ∈ {−0.02, 0, 0.02}) for the bicycle.
#: Targets are the reference controllers (energy pumping, energy pumping, PD feedback on the
#: sign, steering into the lean); their measured returns are in the experiment summary.
DOMAINS: dict[str, DomainSpec] = {
    "mountain-car": DomainSpec(
        "bayesrl/MountainCar-v0",
        {},
        np.array([[-1.0], [1.0]]),
        mountain_car_starts,
        10,
        400,
        "push in the direction of motion (energy pumping)",
    ),
    "acrobot": DomainSpec(
        "bayesrl/Acrobot-v0",
        {"reward_mode": "handstand", "max_steps": 500},
        np.array([[-1.0], [0.0], [1.0]]),
        acrobot_starts,
        10,
        500,
        "hip torque against the upper link's velocity (energy pumping towards the handstand)",
    ),
    "cartpole": DomainSpec(
        "bayesrl/CartPole-v0",
        {"action_mode": "discrete", "reward_mode": "penalty", "max_steps": 1000},
        np.array([[-1.0], [0.0], [1.0]]),
        cartpole_starts,
        20,
        1000,
        "bang-bang on the sign of linear state feedback 1·x + 2·ẋ + 30·ω + 5·ω̇",
    ),
    "bicycle": DomainSpec(
        "bayesrl/Bicycle-v0",
        {"reward_mode": "lean", "max_steps": 30_000},
        np.array([[-1.0, 0.0], [1.0, 0.0], [0.0, -0.02], [0.0, 0.02], [0.0, 0.0]]),
        bicycle_starts,
        300,
        30_000,
        "turn the handlebars towards a set point proportional to the lean (steer into the fall)",
    ),
}


@dataclass(frozen=True)
class PreferenceDomain:
    """A built domain: simulator, the learner's policy class, P̂0, K, target and horizon."""

    name: str
    core: BatchedCore
    policy: SoftmaxPolicy
    action_table: FloatArray
    start_sampler: StartSampler
    K: int
    horizon: int
    target: Controller
    kernel: StateActionKernel = state_action_distance

    @property
    def bank_spec(self) -> BankSpec:
        return BankSpec(self.core, self.policy, self.action_table, self.K, self.kernel)


def make_domain(name: str, K: int = 0, horizon: int = 0) -> PreferenceDomain:
    """The chapter-6 domain ``name`` (``DOMAINS``); ``K``/``horizon`` 0 keep the defaults.

    >>> domain = make_domain("mountain-car")
    >>> domain.K, domain.policy.dim, domain.horizon
    (10, 16, 400)
    """
    if name not in DOMAINS:
        raise ValueError(f"unknown domain {name!r}; expected one of {', '.join(DOMAINS)}")
    spec = DOMAINS[name]
    k = spec.K if K == 0 else check_positive_int("K", K)
    h = spec.horizon if horizon == 0 else check_positive_int("horizon", horizon)
    core = make_core(spec.env_id, **spec.kwargs)
    policy = policy_for(core)
    assert isinstance(policy, SoftmaxPolicy)
    controller = reference_controller(core)
    return PreferenceDomain(
        name=name,
        core=core,
        policy=policy,
        action_table=spec.action_table,
        start_sampler=spec.start_sampler,
        K=k,
        horizon=h,
        target=lambda obs, _rng: controller(obs),
    )


# --- the automated expert (sec. 6.4.1) -----------------------------------------------------


@dataclass(frozen=True)
class AutomatedExpert:
    """An expert that knows a target controller and answers by the response model.

    d(ξ, θ*) is the mean trajectory distance f(ξ, ξ*) over ``n_sims`` K-step trajectories ξ*
    of the target from the query's start state; the answer is y = 1 (ξ_i preferred) with
    probability Φ((d(ξ_j) − d(ξ_i))/σ_r), sec. 6.2.1.
    """

    domain: PreferenceDomain
    sigma_r: float = SIGMA_R
    n_sims: int = 8

    def __post_init__(self) -> None:
        check_positive("sigma_r", self.sigma_r)
        check_positive_int("n_sims", self.n_sims)

    def dissimilarity(
        self, query: TrajectoryPreferenceQuery, rng: np.random.Generator
    ) -> tuple[float, float]:
        """(d(ξ_i, θ*), d(ξ_j, θ*)) from ``n_sims`` target trajectories."""
        starts = np.repeat(query.start[None], self.n_sims, axis=0)
        traj = controller_from(self.domain.core, self.domain.target, starts, query.K, rng)
        obs, act = kernel_arrays(traj, self.domain.action_table)
        d_i = trajectory_distance(query.obs_i, query.act_i, obs, act, self.domain.kernel)
        d_j = trajectory_distance(query.obs_j, query.act_j, obs, act, self.domain.kernel)
        return float(d_i.mean()), float(d_j.mean())

    def preference_probability(
        self, query: TrajectoryPreferenceQuery, rng: np.random.Generator
    ) -> float:
        """P(y = 1) = Φ(f*/σ_r) with f* = d(ξ_j) − d(ξ_i)."""
        d_i, d_j = self.dissimilarity(query, rng)
        return float(response_probability(d_j - d_i, self.sigma_r))

    def answer(self, query: TrajectoryPreferenceQuery, rng: np.random.Generator) -> int:
        """A stochastic response: 1 if ξ_i is preferred."""
        return int(rng.random() < self.preference_probability(query, rng))


# --- query selection (sec. 6.3) ------------------------------------------------------------


def qbd_threshold(sigma_r: float, level: float = 0.95) -> float:
    """The QBD disagreement threshold t with Φ(t/σ_r) = ``level`` (sec. 6.3.1).

    >>> round(qbd_threshold(1.0), 4)
    1.6449
    """
    check_positive("sigma_r", sigma_r)
    if not 0.5 <= level < 1.0:
        raise ValueError(f"level must lie in [0.5, 1), got {level!r}")
    return float(sigma_r * stats.norm.ppf(level))


def expected_belief_change(
    p_post: FloatArray,
    p_prior: FloatArray,
    log_lik_prior: FloatArray,
    post_weights: FloatArray | None = None,
    prior_weights: FloatArray | None = None,
) -> FloatArray:
    """The EBC heuristic H of C candidate queries (sec. 6.3.2).

    H = Σ_y P(y | D) V_y with the predictive P(y | D) = E_{θ~P(θ|D)} P(y | θ) and the
    likelihood-weighted variational distance

        V_y = ∫ P(θ|D) |1 − P(y|θ) · P(D)/P(D ∪ {y})| dθ ≈ Σ_{s∈S} w_s |1 − r_y P(y | θ_s)|,

    where r_y = P(D)/P(D ∪ {y}) = Σ_{p∈S0} w⁰_p L_p / Σ_{p∈S0} w⁰_p L_p P(y | θ_p) is estimated
    from prior draws S0 with L_p = P(D | θ_p), as the thesis prescribes (no extra posterior
    sampling). The thesis writes the sums unnormalised; we average (the Monte-Carlo estimate
    of the integral). V is ∫|p − q| (in [0, 2]), without the factor ½ of the total variation.

    Args:
        p_post: ``S x C`` P(y = 1 | query c, θ_s) over the posterior sample S.
        p_prior: ``S0 x C`` the same over prior draws S0.
        log_lik_prior: ``S0`` log P(D | θ_p) of the prior draws.
        post_weights, prior_weights: optional normalised weights of S and S0 (default
            uniform); with a grid of θ, the exact posterior and prior weights make the
            estimate exact (what the tests check).

    Returns:
        ``C`` expected belief changes.
    """
    p_post, p_prior = np.atleast_2d(p_post), np.atleast_2d(p_prior)
    s, s0 = len(p_post), len(p_prior)
    w = np.full(s, 1.0 / s) if post_weights is None else np.asarray(post_weights)
    w0 = np.full(s0, 1.0 / s0) if prior_weights is None else np.asarray(prior_weights)
    if p_post.shape[1] != p_prior.shape[1] or len(w) != s or len(w0) != s0:
        raise ValueError(
            f"shapes disagree: p_post {p_post.shape}, p_prior {p_prior.shape}, "
            f"weights {len(w)} and {len(w0)}, log_lik_prior {np.shape(log_lik_prior)}"
        )
    # Normalised prior-draw weights ∝ w⁰ L; r_y = 1 / Σ w̃ P(y | θ_p), computed stably.
    log_v = np.log(w0) + np.asarray(log_lik_prior)
    tilde = np.exp(log_v - special.logsumexp(log_v))
    h = np.zeros(p_post.shape[1])
    for post_y, prior_y in ((p_post, p_prior), (1.0 - p_post, 1.0 - p_prior)):
        ratio = 1.0 / np.maximum(tilde @ prior_y, 1e-300)
        v_y = w @ np.abs(1.0 - ratio * post_y)
        h += (w @ post_y) * v_y
    return h


@dataclass(frozen=True)
class QuerySettings:
    """Settings of query selection, the expert and the posterior (sec. 6.3, 6.4.1)."""

    sigma_r: float = SIGMA_R
    """σ_r, the expert's response noise (thesis: σ_r² = 1)."""
    prior_mu: float = PRIOR_MU
    """μ of the prior N(μ, σ² I) (thesis: 0)."""
    prior_sigma: float = PRIOR_SIGMA
    """σ of the prior N(μ, σ² I) (thesis: σ² = 2)."""
    n_candidates: int = 20
    """EBC: candidate queries scored per selection."""
    qbd_tries: int = 20
    """QBD: start states/policy pairs tried before falling back to the most disagreeing."""
    disagreement_sims: int = 4
    """QBD: trajectories per policy estimating the disagreement g."""
    ebc_posterior: int = 64
    """EBC: posterior draws S over which V and P(y | D) are averaged."""
    ebc_prior: int = 128
    """EBC: prior draws S0 estimating the ratio of normalising constants."""
    ebc_sims: int = 2
    """EBC: trajectories per policy and candidate estimating d(ξ, θ)."""
    expert_sims: int = 8
    """Target-policy trajectories the expert averages d(ξ, θ*) over."""
    sampler: SamplerSettings = field(default_factory=SamplerSettings)
    """The posterior sampler."""

    def validate(self) -> None:
        for name in ("sigma_r", "prior_sigma"):
            check_positive(name, getattr(self, name))
        if not math.isfinite(self.prior_mu):
            raise ValueError(f"prior_mu must be finite, got {self.prior_mu!r}")
        for name in (
            "n_candidates",
            "qbd_tries",
            "disagreement_sims",
            "ebc_posterior",
            "ebc_prior",
            "ebc_sims",
            "expert_sims",
        ):
            check_positive_int(name, getattr(self, name))
        self.sampler.validate()


def _pair(samples: FloatArray, n: int, rng: np.random.Generator) -> tuple[FloatArray, FloatArray]:
    """``n`` pairs of distinct rows of ``samples``."""
    a = rng.integers(len(samples), size=n)
    b = (a + rng.integers(1, len(samples), size=n)) % len(samples)
    return samples[a], samples[b]


def _queries(
    domain: PreferenceDomain,
    starts: FloatArray,
    theta_i: FloatArray,
    theta_j: FloatArray,
    rng: np.random.Generator,
) -> list[TrajectoryPreferenceQuery]:
    """One TPQ per row: K-step trajectories of θ_i and θ_j from the row's start state."""
    c = len(starts)
    obs, act = _paired_rollouts(domain, starts, theta_i, theta_j, rng)
    return [
        TrajectoryPreferenceQuery(starts[r], obs[r], act[r], obs[c + r], act[c + r])
        for r in range(c)
    ]


def _paired_rollouts(
    domain: PreferenceDomain,
    starts: FloatArray,
    theta_i: FloatArray,
    theta_j: FloatArray,
    rng: np.random.Generator,
) -> tuple[FloatArray, FloatArray]:
    """K-step trajectories of θ_i then θ_j (one batch) from ``starts``, as kernel arrays:
    rows ``[:len(starts)]`` are θ_i's, rows ``[len(starts):]`` θ_j's."""
    traj = rollout_from(
        domain.core,
        domain.policy,
        np.concatenate([theta_i, theta_j]),
        np.concatenate([starts, starts]),
        domain.K,
        rng,
    )
    return kernel_arrays(traj, domain.action_table)


def random_query(
    domain: PreferenceDomain,
    posterior: PreferencePosterior,
    settings: QuerySettings,
    rng: np.random.Generator,
) -> tuple[TrajectoryPreferenceQuery, dict[str, float]]:
    """Random (sec. 6.4.1): s ~ P̂0 and two policies i.i.d. from the prior."""
    start = domain.start_sampler(1, rng)
    theta = posterior.prior_draws(2)
    return _queries(domain, start, theta[:1], theta[1:], rng)[0], {}


def disagreement(
    domain: PreferenceDomain,
    starts: FloatArray,
    theta_i: FloatArray,
    theta_j: FloatArray,
    n_sims: int,
    rng: np.random.Generator,
) -> FloatArray:
    """g = E f(ξ_i, ξ_j) for each (start, θ_i, θ_j) row from ``n_sims`` independent pairs."""
    c = len(starts)
    rows_i = np.repeat(theta_i, n_sims, axis=0)
    rows_j = np.repeat(theta_j, n_sims, axis=0)
    rows_s = np.repeat(starts, n_sims, axis=0)
    obs, act = _paired_rollouts(domain, rows_s, rows_i, rows_j, rng)
    m = c * n_sims
    f = trajectory_distance(obs[:m], act[:m], obs[m:], act[m:], domain.kernel)
    return f.reshape(c, n_sims).mean(axis=1)


def qbd_query(
    domain: PreferenceDomain,
    posterior: PreferencePosterior,
    settings: QuerySettings,
    rng: np.random.Generator,
) -> tuple[TrajectoryPreferenceQuery, dict[str, float]]:
    """Query by disagreement (sec. 6.3.1).

    The tries are drawn and scored in one batch and visited in order: the first whose g
    exceeds t is posed, as in the sequential procedure; otherwise the most disagreeing one.
    The query's trajectories are then fresh K-step runs of the chosen pair from its state.
    """
    n = settings.qbd_tries
    starts = domain.start_sampler(n, rng)
    theta_i, theta_j = _pair(posterior.samples, n, rng)
    g = disagreement(domain, starts, theta_i, theta_j, settings.disagreement_sims, rng)
    over = np.flatnonzero(g > qbd_threshold(settings.sigma_r))
    pick = int(over[0]) if over.size else int(np.argmax(g))
    query = _queries(
        domain, starts[pick : pick + 1], theta_i[pick : pick + 1], theta_j[pick : pick + 1], rng
    )[0]
    return query, {"disagreement": float(g[pick]), "tries": float(pick + 1 if over.size else n)}


def ebc_query(
    domain: PreferenceDomain,
    posterior: PreferencePosterior,
    settings: QuerySettings,
    rng: np.random.Generator,
) -> tuple[TrajectoryPreferenceQuery, dict[str, float]]:
    """Expected belief change (sec. 6.3.2): the best of ``n_candidates`` posterior-pair TPQs."""
    c = settings.n_candidates
    starts = domain.start_sampler(c, rng)
    theta_i, theta_j = _pair(posterior.samples, c, rng)
    candidates = _queries(domain, starts, theta_i, theta_j, rng)
    s = posterior.samples[rng.choice(len(posterior.samples), settings.ebc_posterior)]
    s0 = posterior.prior_draws(settings.ebc_prior)
    d_i, d_j = simulated_dissimilarity(
        domain.bank_spec, np.concatenate([s, s0]), candidates, settings.ebc_sims, rng
    )
    p = np.asarray(response_probability(d_j - d_i, settings.sigma_r))
    log_lik = posterior.log_likelihood(s0).sum(axis=1)
    h = expected_belief_change(p[: len(s)], p[len(s) :], log_lik)
    best = int(np.argmax(h))
    log_v = log_lik - special.logsumexp(log_lik)
    return candidates[best], {
        "ebc": float(h[best]),
        "ebc_prior_ess": float(1 / np.exp(special.logsumexp(2 * log_v))),
    }


SELECTORS = {"random": random_query, "qbd": qbd_query, "ebc": ebc_query}


# --- the learner loop ----------------------------------------------------------------------


@dataclass(frozen=True)
class PreferenceCheckpoint:
    """The learner after ``n_queries`` answered queries.

    Attributes:
        n_queries: queries answered so far.
        theta_map: the MAP policy (highest-energy posterior draw, sec. 6.4.1).
        theta_mean: the posterior-mean policy (None for ``pairwise-gp``).
        select_seconds, update_seconds: wall time of the last selection and update.
        diagnostics: the last posterior update's R-hat/ESS (None before the first).
        info: strategy-specific scalars of the last selection.
    """

    n_queries: int
    theta_map: FloatArray
    theta_mean: FloatArray | None
    select_seconds: float = 0.0
    update_seconds: float = 0.0
    diagnostics: UpdateDiagnostics | None = None
    info: dict[str, float] = field(default_factory=dict)


def preference_learning(
    domain: PreferenceDomain,
    strategy: Literal["random", "qbd", "ebc"],
    settings: QuerySettings,
    n_queries: int,
    rng: np.random.Generator,
    progress: bool = False,
) -> Iterator[PreferenceCheckpoint]:
    """Active policy learning from TPQs: select, ask the expert, update; repeat.

    Yields a checkpoint before the first query (the prior) and after each answer.
    """
    if strategy not in SELECTORS:
        raise ValueError(f"strategy must be one of {', '.join(SELECTORS)}, got {strategy!r}")
    settings.validate()
    n_queries = check_positive_int("n_queries", n_queries)
    select = SELECTORS[strategy]
    posterior = PreferencePosterior(
        domain.bank_spec,
        settings.prior_mu,
        settings.prior_sigma,
        settings.sigma_r,
        settings.sampler,
        rng,
    )
    expert = AutomatedExpert(domain, settings.sigma_r, settings.expert_sims)
    queries: list[TrajectoryPreferenceQuery] = []
    responses: list[int] = []
    yield PreferenceCheckpoint(0, posterior.map_theta, posterior.mean_theta)
    for n in tqdm(range(1, n_queries + 1), desc=strategy, leave=False, disable=not progress):
        t0 = time.perf_counter()
        query, info = select(domain, posterior, settings, rng)  # 1. choose the TPQ
        t1 = time.perf_counter()
        queries.append(query)
        responses.append(expert.answer(query, rng))  # 2. ask the expert
        diag = posterior.update(queries, np.asarray(responses))  # 3. refit P(θ* | D)
        yield PreferenceCheckpoint(
            n,
            posterior.map_theta,
            posterior.mean_theta,
            t1 - t0,
            time.perf_counter() - t1,
            diag,
            info,
        )


def pairwise_gp_learning(
    domain: PreferenceDomain,
    settings: QuerySettings,
    n_queries: int,
    rng: np.random.Generator,
    progress: bool = False,
) -> Iterator[PreferenceCheckpoint]:
    """The BoTorch peer: ``PairwiseGP`` utility over θ, next pair by analytic EUBO.

    Each query shows the expert K-step trajectories of two policies from a start state of
    P̂0 (as Random/QBD/EBC do); the answer is a comparison of the two θ. The GP (probit
    likelihood, Laplace approximation, inputs normalised to the prior's ±3σ box) is refitted
    by ``fit_gpytorch_mll`` on ``PairwiseLaplaceMarginalLogLikelihood``; the next pair is the
    best of ``n_candidates`` pairs (prior draws and the current best θ) under
    ``AnalyticExpectedUtilityOfBestOption``. The recommended policy is the compared θ of
    highest posterior-mean utility.
    """
    import torch
    from botorch.acquisition.preference import AnalyticExpectedUtilityOfBestOption
    from botorch.fit import fit_gpytorch_mll
    from botorch.models.pairwise_gp import PairwiseGP, PairwiseLaplaceMarginalLogLikelihood
    from botorch.models.transforms.input import Normalize
    from linear_operator.utils.warnings import NumericalWarning

    settings.validate()
    n_queries = check_positive_int("n_queries", n_queries)
    d = domain.policy.dim
    box = 3.0 * settings.prior_sigma
    bounds = torch.tensor([[settings.prior_mu - box] * d, [settings.prior_mu + box] * d])
    expert = AutomatedExpert(domain, settings.sigma_r, settings.expert_sims)

    def prior(n: int) -> FloatArray:
        return settings.prior_mu + settings.prior_sigma * rng.standard_normal((n, d))

    xs: list[FloatArray] = []
    comparisons: list[list[int]] = []
    best = prior(1)[0]
    yield PreferenceCheckpoint(0, best.copy(), None)
    pair = prior(2)
    for n in tqdm(range(1, n_queries + 1), desc="pairwise-gp", leave=False, disable=not progress):
        t0 = time.perf_counter()
        start = domain.start_sampler(1, rng)
        query = _queries(domain, start, pair[:1], pair[1:], rng)[0]
        y = expert.answer(query, rng)
        xs.extend(pair)
        i, j = len(xs) - 2, len(xs) - 1
        comparisons.append([i, j] if y == 1 else [j, i])
        train_x = torch.tensor(np.stack(xs), dtype=torch.float64)
        model = PairwiseGP(
            train_x,
            torch.tensor(comparisons, dtype=torch.long),
            input_transform=Normalize(d, bounds=bounds.double()),
        )
        # Near-singular Laplace Hessians get jitter: expected, silenced for this block only.
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NumericalWarning)
            fit_gpytorch_mll(PairwiseLaplaceMarginalLogLikelihood(model.likelihood, model))
            with torch.no_grad():
                utility = model.posterior(train_x).mean.squeeze(-1).numpy()  # type: ignore[attr-defined]
            best = xs[int(np.argmax(utility))]
            t1 = time.perf_counter()
            # Next pair: the incumbent against fresh prior draws, and random prior pairs.
            cand = prior(2 * settings.n_candidates).reshape(settings.n_candidates, 2, d)
            cand[: settings.n_candidates // 2, 0] = best
            acq = AnalyticExpectedUtilityOfBestOption(pref_model=model)
            with torch.no_grad():
                values = acq(torch.tensor(cand, dtype=torch.float64)).numpy()
        pair = cand[int(np.argmax(values))]
        yield PreferenceCheckpoint(
            n, np.array(best), None, time.perf_counter() - t1, t1 - t0, None, {}
        )


def evaluate_policy(
    domain: PreferenceDomain, theta: FloatArray, n_episodes: int, rng: np.random.Generator
) -> float:
    """Expected return of π_θ in the true task (evaluation only, sec. 6.4.1)."""
    controller = parametric_controller(domain.policy, theta, domain.core)
    return evaluate(domain.core, controller, n_episodes, rng, domain.horizon)


def target_return(domain: PreferenceDomain, n_episodes: int, rng: np.random.Generator) -> float:
    """Mean return of the expert's target controller from the task's own P0."""
    return evaluate(domain.core, domain.target, n_episodes, rng, domain.horizon)


def random_policy_return(
    domain: PreferenceDomain,
    n_policies: int,
    rng: np.random.Generator,
    prior_mu: float = PRIOR_MU,
    prior_sigma: float = PRIOR_SIGMA,
) -> float:
    """Mean return of policies drawn from the prior, one episode each."""
    thetas = prior_mu + prior_sigma * rng.standard_normal((n_policies, domain.policy.dim))
    return float(
        rollout(domain.core, domain.policy, thetas, 1, rng, domain.horizon).returns().mean()
    )


def policy_distance(
    policy: SoftmaxPolicy, thetas: FloatArray, reference: FloatArray, phi: FloatArray
) -> float:
    """Mean total-variation distance between π_θ and π_ref over states with features ``phi``.

    Averaged over the rows of ``thetas`` (a posterior sample) and the states: 0 when every
    draw acts like the reference everywhere, at most 1.
    """
    p = policy.probs(np.atleast_2d(thetas)[:, None], phi[None])[..., 0, :]
    p_ref = policy.probs(np.asarray(reference)[None], phi)[..., 0, :]
    return float(0.5 * np.abs(p - p_ref[None]).sum(axis=-1).mean())


__all__ = [
    "DOMAINS",
    "STRATEGIES",
    "AutomatedExpert",
    "PreferenceCheckpoint",
    "PreferenceDomain",
    "QuerySettings",
    "acrobot_starts",
    "bicycle_starts",
    "cartpole_starts",
    "disagreement",
    "ebc_query",
    "evaluate_policy",
    "expected_belief_change",
    "make_domain",
    "mountain_car_starts",
    "pairwise_gp_learning",
    "policy_distance",
    "preference_learning",
    "qbd_query",
    "qbd_threshold",
    "random_policy_return",
    "random_query",
    "target_return",
]
