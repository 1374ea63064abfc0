"""Query selection for active preference learning (thesis ch. 6, sec. 6.3, 6.4.1).

- ``random``: a start state from P̂0 and two policies drawn i.i.d. from the *prior*.
- ``qbd``, query by disagreement (sec. 6.3.1): start states from P̂0 and policy pairs from the
  posterior until the disagreement g = E f(ξ_i, ξ_j) (estimated from sampled K-step
  trajectories) exceeds t with Φ(t/σ_r) = 0.95; after ``qbd_tries`` draws the most
  disagreeing pair is used.
- ``ebc``, expected belief change (sec. 6.3.2): ``n_candidates`` candidate queries from
  posterior pairs; each scored by the expected variational distance between the current and
  the updated posterior (:func:`expected_belief_change`), the ratio of normalising constants
  computed exactly as the reciprocal of the posterior predictive (``ebc_ratio="predictive"``,
  the default) or estimated from prior draws (the thesis's, ``ebc_ratio="prior"``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from scipy import special, stats

from bayesrl.envs.rollout import rollout_from
from bayesrl.inference.preference import PreferencePosterior, SamplerSettings
from bayesrl.inference.preference_bank import kernel_arrays, simulated_dissimilarity
from bayesrl.models.preference import (
    PRIOR_MU,
    PRIOR_SIGMA,
    SIGMA_R,
    TrajectoryPreferenceQuery,
    response_probability,
    trajectory_distance,
)
from bayesrl.policies.preference.domains import PreferenceDomain
from bayesrl.utils import FloatArray, check_positive, check_positive_int

STRATEGIES = ("random", "qbd", "ebc")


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
    p_prior: FloatArray | None = None,
    log_lik_prior: FloatArray | None = None,
    post_weights: FloatArray | None = None,
    prior_weights: FloatArray | None = None,
) -> FloatArray:
    """The EBC heuristic H of C candidate queries (sec. 6.3.2).

    H = Σ_y P(y | D) V_y with the predictive P(y | D) = E_{θ~P(θ|D)} P(y | θ) and the
    likelihood-weighted variational distance

        V_y = ∫ P(θ|D) |1 − P(y|θ) · P(D)/P(D ∪ {y})| dθ ≈ Σ_{s∈S} w_s |1 − r_y P(y | θ_s)|.

    The ratio r_y = P(D)/P(D ∪ {y}) is estimated one of two ways:

    - with ``p_prior`` and ``log_lik_prior`` (the thesis's): from prior draws S0 with
      L_p = P(D | θ_p), r_y = Σ_{p∈S0} w⁰_p L_p / Σ_{p∈S0} w⁰_p L_p P(y | θ_p), "hence
      avoiding further posterior sampling". The draws' normalised weights ∝ L_p halve their
      effective number with about every answer (measured on mountain car: 128 → 66 → 32 →
      15 after three queries), so after a dozen queries r_y rests on one prior draw;
    - without them (what this adds): r_y = 1 / P(y | D), the same predictive the thesis
      estimates from the posterior sample S, since P(D ∪ {y}) / P(D) = ∫ P(y|θ) P(θ|D) dθ
      exactly. Then H = Σ_y Σ_s w_s |P(y|D) − P(y|θ_s)| = 2 Σ_s w_s |P(1|θ_s) − P(1|D)|,
      the posterior's mean absolute deviation of the response probability, and the estimate
      is consistent in S alone, at any number of answers.

    The thesis writes the sums unnormalised; we average (the Monte-Carlo estimate of the
    integral). V is ∫|p − q| (in [0, 2]), without the factor ½ of the total variation.

    Args:
        p_post: ``S x C`` P(y = 1 | query c, θ_s) over the posterior sample S.
        p_prior: ``S0 x C`` the same over prior draws S0 (None: the predictive ratio).
        log_lik_prior: ``S0`` log P(D | θ_p) of the prior draws (given with ``p_prior``).
        post_weights, prior_weights: optional normalised weights of S and S0 (default
            uniform); with a grid of θ, the exact posterior and prior weights make either
            estimate exact (what the tests check).

    Returns:
        ``C`` expected belief changes.
    """
    p_post = np.atleast_2d(p_post)
    s = len(p_post)
    w = np.full(s, 1.0 / s) if post_weights is None else np.asarray(post_weights)
    if len(w) != s:
        raise ValueError(f"shapes disagree: p_post {p_post.shape}, post_weights {len(w)}")
    if (p_prior is None) != (log_lik_prior is None):
        raise ValueError(
            "give p_prior and log_lik_prior together (the prior-draw ratio) or neither "
            "(the predictive ratio)"
        )
    if p_prior is None or log_lik_prior is None:  # H = 2 Σ_s w_s |P(1|θ_s) − P(1|D)|
        return 2.0 * (w @ np.abs(p_post - w @ p_post))
    p_prior = np.atleast_2d(p_prior)
    s0 = len(p_prior)
    w0 = np.full(s0, 1.0 / s0) if prior_weights is None else np.asarray(prior_weights)
    if p_post.shape[1] != p_prior.shape[1] or len(w0) != s0 or np.shape(log_lik_prior) != (s0,):
        raise ValueError(
            f"shapes disagree: p_post {p_post.shape}, p_prior {p_prior.shape}, "
            f"prior_weights {len(w0)}, log_lik_prior {np.shape(log_lik_prior)}"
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
    """EBC: prior draws S0 estimating the ratio of normalising constants (``ebc_ratio="prior"``)."""
    ebc_sims: int = 2
    """EBC: trajectories per policy and candidate estimating d(ξ, θ)."""
    ebc_ratio: Literal["prior", "predictive"] = "predictive"
    """EBC: P(D)/P(D ∪ d) as the reciprocal of the posterior predictive (the default: exact,
    see :func:`expected_belief_change`) or from ``ebc_prior`` prior draws (the thesis's)."""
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
        if self.ebc_ratio not in ("prior", "predictive"):
            raise ValueError(f"ebc_ratio must be 'prior' or 'predictive', got {self.ebc_ratio!r}")
        self.sampler.validate()


def _pair(samples: FloatArray, n: int, rng: np.random.Generator) -> tuple[FloatArray, FloatArray]:
    """``n`` pairs of distinct rows of ``samples``."""
    a = rng.integers(len(samples), size=n)
    b = (a + rng.integers(1, len(samples), size=n)) % len(samples)
    return samples[a], samples[b]


def paired_queries(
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
    return paired_queries(domain, start, theta[:1], theta[1:], rng)[0], {}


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
    query = paired_queries(
        domain, starts[pick : pick + 1], theta_i[pick : pick + 1], theta_j[pick : pick + 1], rng
    )[0]
    return query, {"disagreement": float(g[pick]), "tries": float(pick + 1 if over.size else n)}


def ebc_query(
    domain: PreferenceDomain,
    posterior: PreferencePosterior,
    settings: QuerySettings,
    rng: np.random.Generator,
) -> tuple[TrajectoryPreferenceQuery, dict[str, float]]:
    """Expected belief change (sec. 6.3.2): the best of ``n_candidates`` posterior-pair TPQs.

    With ``settings.ebc_ratio == "prior"`` the ratio of normalising constants comes from
    ``ebc_prior`` prior draws, whose effective number is reported as ``ebc_prior_ess``; with
    ``"predictive"`` no prior draw is simulated.
    """
    c = settings.n_candidates
    starts = domain.start_sampler(c, rng)
    theta_i, theta_j = _pair(posterior.samples, c, rng)
    candidates = paired_queries(domain, starts, theta_i, theta_j, rng)
    s = posterior.samples[rng.choice(len(posterior.samples), settings.ebc_posterior)]
    s0 = None if settings.ebc_ratio == "predictive" else posterior.prior_draws(settings.ebc_prior)
    thetas = s if s0 is None else np.concatenate([s, s0])
    d_i, d_j = simulated_dissimilarity(domain.bank_spec, thetas, candidates, settings.ebc_sims, rng)
    p = np.asarray(response_probability(d_j - d_i, settings.sigma_r))
    info: dict[str, float] = {}
    if s0 is None:
        h = expected_belief_change(p)
    else:
        log_lik = posterior.log_likelihood(s0).sum(axis=1)
        h = expected_belief_change(p[: len(s)], p[len(s) :], log_lik)
        log_v = log_lik - special.logsumexp(log_lik)
        info["ebc_prior_ess"] = float(1 / np.exp(special.logsumexp(2 * log_v)))
    best = int(np.argmax(h))
    return candidates[best], {"ebc": float(h[best]), **info}


SELECTORS = {"random": random_query, "qbd": qbd_query, "ebc": ebc_query}
