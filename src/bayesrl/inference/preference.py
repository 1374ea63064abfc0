"""Posterior inference for the preference likelihood of thesis ch. 6 (sec. 6.2.2).

The likelihood of :mod:`bayesrl.models.preference` needs d(ξ, θ) = E_{ξ*~P(·|θ,s)} f(ξ, ξ*),
an expectation over the target policy's trajectories. The thesis estimates it by fresh
simulation inside its HMC gradient; fresh simulation makes the log-likelihood random, so a
Metropolis correction is not exact. We make it deterministic instead:

- **Trajectory bank.** For each answered query, N trajectories ξ*_n are simulated from its
  start state, one by each of N proposal policies θ_n, and d̂(ξ, θ) is the self-normalised
  importance-sampling estimate with the deterministic-mixture proposal
  q(ξ) = (1/N) Σ_m P(ξ | θ_m) (only policy terms: start state and transitions cancel).
  d̂ is smooth in θ, so PyMC's NUTS samples the posterior *of the bank likelihood* exactly.
- **Refresh.** Before each posterior update the whole bank is drawn anew: a fraction
  ``prior_fraction`` of the proposals from the prior (defensive importance sampling, so the
  bank covers where the prior is), the rest from the previous posterior sample. The bank
  thus follows the posterior as it concentrates (adaptive importance sampling).
- **Compiles.** For NUTS and Slice the model is built once per learner with ``pm.Data`` for
  the bank and the step (its compiled log-density and gradient) is reused, so a later update
  is ``pm.set_data`` plus sampling; the first compile takes 10–25 s. ``pm.sample_smc``
  compiles its own functions on every call (a few seconds, included in the timings below).

Sampler choice, measured (``benchmarks/bench_preference.py`` prints the comparison). The
bank likelihood is smooth, so NUTS (HMC, as the thesis) applies; we measured it against
PyMC's SMC and Slice on the same banks on mountain car (16 parameters), on a loaded 2-core
machine (wall times are relative):

- 5 queries, against the reference of :func:`reference_posterior` (20,000 prior draws, 8
  fresh simulations per draw and query, ESS 1467): NUTS 34.8 s, max|z| 0.30, R-hat 1.04,
  ESS 107; Slice 15.2 s, max|z| 0.48, R-hat 1.02, ESS 139; SMC 9.0 s, max|z| 0.24,
  R-hat 1.01, ESS 444.
- 20 queries: NUTS 37.2 s, R-hat 1.03, ESS 127; Slice 29.8 s, R-hat 1.06, ESS 62; SMC 7.9 s,
  R-hat 1.01, ESS 451 (SMC's mean within 0.24 NUTS sd of NUTS's).

(max|z|: largest |posterior mean − reference mean| in reference sd over the 16 coordinates;
the sd ratios were 0.90–1.15 for all three.) SMC (tempered importance sampling with
independent Metropolis–Hastings moves, ``pm.sample_smc``) was 4× faster than NUTS at equal or
better accuracy and is the default; on the acrobot's sharper posteriors NUTS needed 100–190
leapfrog steps per draw and still diverged (R-hat up to 2 in a NUTS run of ``fig6.1
--quick``). NUTS and Slice stay selectable (``SamplerSettings.sampler``); for them the
model is compiled once and every update only swaps the bank with ``pm.set_data``.

MAP and mean policies (sec. 6.4.1): the MAP policy is the posterior draw of highest energy
log P(D | θ) P(θ) under the current bank, as the thesis selects it; the posterior-mean policy
is also offered.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Literal

import arviz as az
import numpy as np
import pymc as pm
from numpy.typing import NDArray

from bayesrl.envs.core import BatchedCore, StepResult, check_positive_int
from bayesrl.models.preference import (
    PRIOR_MU,
    PRIOR_SIGMA,
    SIGMA_R,
    PreferenceBank,
    StateActionKernel,
    TrajectoryPreferenceQuery,
    action_vectors,
    bank_action_statistics,
    expected_dissimilarity,
    log_likelihood,
    preference_model,
    response_probability,
    state_action_distance,
    trajectory_distance,
)
from bayesrl.policies.learners import run_controller
from bayesrl.policies.parametric import SoftmaxPolicy, log_softmax
from bayesrl.policies.rollout import Trajectories, rollout

FloatArray = NDArray[np.float64]
Controller = Any  # ``controller(obs, rng) -> actions`` as in :mod:`bayesrl.policies.learners`


class FixedStartCore(BatchedCore):
    """A core whose ``reset`` returns given start states: roll-outs from chosen states.

    The roll-out engine draws start states from ``core.reset``; queries start from states of
    P̂0 (sec. 6.3), so this wrapper hands ``starts`` (``B x state_dim``, one per system) to
    it and delegates everything else to ``core``.
    """

    def __init__(self, core: BatchedCore, starts: FloatArray, max_steps: int) -> None:
        self.core = core
        self.starts = np.asarray(starts, dtype=np.float64)
        self.observation_space = core.observation_space
        self.action_space = core.action_space
        self.n_features = core.n_features
        self.max_steps = max_steps
        self.observation_names = core.observation_names  # type: ignore[misc]

    def reset(self, n: int, rng: np.random.Generator) -> FloatArray:
        if n != len(self.starts):
            raise ValueError(f"FixedStartCore holds {len(self.starts)} start states, asked {n}")
        return self.starts.copy()

    def step(self, state: FloatArray, action: NDArray[Any], rng: np.random.Generator) -> StepResult:
        return self.core.step(state, action, rng)

    def observe(self, state: FloatArray) -> FloatArray:
        return self.core.observe(state)

    def features(self, obs: FloatArray) -> FloatArray:
        return self.core.features(obs)

    def terminal(self, obs: FloatArray) -> NDArray[np.bool_]:
        return self.core.terminal(obs)

    def validate_action(self, action: Any, n: int) -> NDArray[Any]:
        return self.core.validate_action(action, n)


def pad_trajectories(traj: Trajectories, K: int) -> Trajectories:
    """``traj`` with its time axis padded to exactly K steps (episodes that all ended early).

    Padding repeats the final observation and adds masked, zero actions and log-probs, the
    engine's own filler convention.
    """
    t = traj.rewards.shape[1]
    if t == K:
        return traj
    extra = K - t
    obs = np.concatenate([traj.observations, np.repeat(traj.observations[:, -1:], extra, 1)], 1)
    act = np.concatenate(
        [
            traj.actions,
            np.zeros((len(traj.actions), extra, *traj.actions.shape[2:]), traj.actions.dtype),
        ],
        1,
    )
    zeros = np.zeros((traj.n_episodes, extra))
    return Trajectories(
        observations=obs,
        actions=act,
        rewards=np.concatenate([traj.rewards, zeros], 1),
        log_probs=np.concatenate([traj.log_probs, zeros], 1),
        mask=np.concatenate([traj.mask, zeros.astype(bool)], 1),
        terminated=traj.terminated,
        theta=traj.theta,
        theta_index=traj.theta_index,
    )


def rollout_from(
    core: BatchedCore,
    policy: SoftmaxPolicy,
    thetas: FloatArray,
    starts: FloatArray,
    K: int,
    rng: np.random.Generator,
) -> Trajectories:
    """One K-step trajectory of π_θb from start state b, for every row b, in one batch.

    The learner's strong simulator of sec. 6.1: ``thetas`` ``B x d`` and ``starts``
    ``B x state_dim``; the result has exactly K steps (padded where episodes ended).
    """
    K = check_positive_int("K", K)
    thetas = np.atleast_2d(thetas)
    if len(thetas) != len(starts):
        raise ValueError(f"need one start state per policy, got {len(thetas)} and {len(starts)}")
    traj = rollout(FixedStartCore(core, starts, K), policy, thetas, 1, rng, K)
    return pad_trajectories(traj, K)


def controller_from(
    core: BatchedCore,
    controller: Controller,
    starts: FloatArray,
    K: int,
    rng: np.random.Generator,
) -> Trajectories:
    """One K-step trajectory of a controller ``(obs, rng) -> actions`` from each start state."""
    K = check_positive_int("K", K)
    traj = run_controller(FixedStartCore(core, starts, K), controller, len(starts), rng, K)
    return pad_trajectories(traj, K)


def kernel_arrays(traj: Trajectories, action_table: FloatArray) -> tuple[FloatArray, FloatArray]:
    """The states ``B x (K+1) x obs_dim`` and action vectors ``B x K x act_dim`` of ``traj``."""
    return traj.observations, action_vectors(action_table, traj.actions, traj.mask)


def policy_log_density(
    policy: SoftmaxPolicy, thetas: FloatArray, phi: FloatArray, actions: NDArray[Any], mask: Any
) -> FloatArray:
    """Σ_t log π(a_t | s_t, θ_p) for P policies and trajectories ``... x K``: ``P x ...``.

    Chunked over P so the largest intermediate stays near 2**23 elements.
    """
    thetas = np.atleast_2d(thetas)
    per = int(np.prod(phi.shape[:-1])) * policy.n_actions * policy.n_features
    chunk = max(1, 2**23 // max(per, 1))
    out = []
    for lo in range(0, len(thetas), chunk):
        th = thetas[lo : lo + chunk].reshape((-1,) + (1,) * (phi.ndim - 1) + (policy.dim,))
        out.append((policy.log_prob(th, phi, actions) * mask).sum(axis=-1))
    return np.concatenate(out, axis=0)


@dataclass(frozen=True)
class BankSpec:
    """What a bank needs to know about the domain.

    Attributes:
        core: the batched simulator (the learner's strong simulator, sec. 6.1).
        policy: the learner's softmax policy class.
        action_table: ``n_actions x act_dim`` real vector of each discrete action.
        K: query trajectory length.
        kernel: the state-action kernel of f.
    """

    core: BatchedCore
    policy: SoftmaxPolicy
    action_table: FloatArray
    K: int
    kernel: StateActionKernel = state_action_distance


def build_bank(
    spec: BankSpec,
    queries: list[TrajectoryPreferenceQuery],
    y: NDArray[np.int64],
    proposals: FloatArray,
    rng: np.random.Generator,
) -> PreferenceBank:
    """Simulate the trajectory bank of ``queries`` under ``proposals`` (``N x d``).

    Every query gets N trajectories from its start state, trajectory n by proposal θ_n, and
    log q(ξ*) = log (1/N) Σ_m P(ξ* | θ_m) (policy terms), the deterministic mixture.
    """
    q, n = len(queries), len(proposals)
    if q == 0:
        raise ValueError("build_bank needs at least one answered query")
    starts = np.repeat(np.stack([qu.start for qu in queries]), n, axis=0)
    thetas = np.tile(proposals, (q, 1))
    traj = rollout_from(spec.core, spec.policy, thetas, starts, spec.K, rng)
    phi = spec.core.features(traj.observations[:, :-1]).reshape(q, n, spec.K, -1)
    actions = traj.actions.reshape(q, n, spec.K)
    mask = traj.mask.reshape(q, n, spec.K)
    log_mix = policy_log_density(spec.policy, proposals, phi, actions, mask)  # N_m x Q x N
    log_proposal = _logmeanexp(log_mix, axis=0)
    obs, act = kernel_arrays(traj, spec.action_table)
    obs = obs.reshape(q, n, *obs.shape[1:])
    act = act.reshape(q, n, *act.shape[1:])
    obs_i = np.stack([qu.obs_i for qu in queries])[:, None]
    act_i = np.stack([qu.act_i for qu in queries])[:, None]
    obs_j = np.stack([qu.obs_j for qu in queries])[:, None]
    act_j = np.stack([qu.act_j for qu in queries])[:, None]
    return PreferenceBank(
        phi=phi,
        actions=actions.astype(np.int64),
        mask=mask,
        log_proposal=log_proposal,
        dist_i=trajectory_distance(obs_i, act_i, obs, act, spec.kernel),
        dist_j=trajectory_distance(obs_j, act_j, obs, act, spec.kernel),
        y=np.asarray(y, dtype=np.int64),
        action_stats=bank_action_statistics(spec.policy, phi, actions, mask),
    )


@contextmanager
def _quiet_pymc() -> Iterator[None]:
    """Silence PyMC's per-call INFO/WARNING lines (one update per query would flood logs).

    The convergence facts they report are kept in :class:`UpdateDiagnostics` instead.
    """
    logger = logging.getLogger("pymc")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(level)


def _logmeanexp(x: FloatArray, axis: int) -> FloatArray:
    m = np.max(x, axis=axis, keepdims=True)
    return np.squeeze(m, axis) + np.log(np.mean(np.exp(x - m), axis=axis))


@dataclass(frozen=True)
class SamplerSettings:
    """How each posterior update samples (sec. 6.2.2)."""

    draws: int = 150
    """Posterior draws per chain kept per update."""
    tune: int = 100
    """Tuning (warm-up) iterations per chain per update."""
    chains: int = 2
    """Chains per update (run one after the other; R-hat needs at least 2)."""
    bank_size: int = 16
    """N, bank trajectories per query (one per proposal policy)."""
    prior_fraction: float = 0.25
    """Fraction of the bank's proposal policies drawn from the prior (defensive IS)."""
    sampler: Literal["nuts", "slice", "smc"] = "smc"
    """PyMC sampler: smc (default, measured fastest at equal accuracy), nuts or slice."""
    target_accept: float = 0.8
    """NUTS target acceptance rate."""
    max_treedepth: int = 7
    """NUTS tree-depth cap (at most 2**depth leapfrog steps per draw; PyMC's default is 10)."""

    def validate(self) -> None:
        for name in ("draws", "tune", "chains", "bank_size", "max_treedepth"):
            check_positive_int(name, getattr(self, name))
        if not 0.0 <= self.prior_fraction <= 1.0:
            raise ValueError(f"prior_fraction must lie in [0, 1], got {self.prior_fraction!r}")
        if self.sampler not in ("nuts", "slice", "smc"):
            raise ValueError(f"sampler must be one of nuts, slice, smc, got {self.sampler!r}")
        if not 0.0 < self.target_accept < 1.0:
            raise ValueError(f"target_accept must lie in (0, 1), got {self.target_accept!r}")


@dataclass(frozen=True)
class UpdateDiagnostics:
    """Convergence of one posterior update: R-hat, ESS, divergences, wall time."""

    n_queries: int
    r_hat_max: float
    ess_bulk_min: float
    ess_tail_min: float
    divergences: int
    seconds: float

    def as_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in self.__dict__.items()}


@dataclass
class PreferencePosterior:
    """The posterior P(θ* | D) of sec. 6.2.2, refitted after every answered query.

    Holds the current posterior sample (prior draws before any query), its energies, and the
    compiled PyMC model that later updates reuse.

    Args:
        spec: domain, policy class and query length.
        prior_mu, prior_sigma, sigma_r: the model's constants (thesis: 0, √2, 1).
        settings: the sampler's settings.
        rng: randomness for banks, prior draws and the samplers' seeds.

    Attributes:
        samples: ``S x d`` the current posterior sample.
        energy: ``S`` log P(D | θ) P(θ) of each sample under the current bank.
        idata: the last update's ArviZ ``InferenceData`` (None before the first query).
        bank: the bank of the last update.
        history: one :class:`UpdateDiagnostics` per update.
    """

    spec: BankSpec
    prior_mu: float = PRIOR_MU
    prior_sigma: float = PRIOR_SIGMA
    sigma_r: float = SIGMA_R
    settings: SamplerSettings = field(default_factory=SamplerSettings)
    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(0))
    samples: FloatArray = field(init=False)
    energy: FloatArray = field(init=False)
    idata: Any = field(init=False, default=None)
    bank: PreferenceBank | None = field(init=False, default=None)
    history: list[UpdateDiagnostics] = field(init=False, default_factory=list)

    def __post_init__(self) -> None:
        self.settings.validate()
        for name in ("prior_sigma", "sigma_r"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive finite number, got {value!r}")
        self.samples = self.prior_draws(self.settings.draws * self.settings.chains)
        self.energy = self.log_prior(self.samples)
        self._model: pm.Model | None = None
        self._step: Any = None

    @property
    def dim(self) -> int:
        return self.spec.policy.dim

    def prior_draws(self, n: int) -> FloatArray:
        """``n x d`` draws of θ ~ N(μ, σ² I)."""
        return self.prior_mu + self.prior_sigma * self.rng.standard_normal((n, self.dim))

    def log_prior(self, thetas: FloatArray) -> FloatArray:
        z = (np.atleast_2d(thetas) - self.prior_mu) / self.prior_sigma
        return -0.5 * np.sum(z * z, axis=-1) - self.dim * math.log(
            self.prior_sigma * math.sqrt(2 * math.pi)
        )

    def log_likelihood(self, thetas: FloatArray, bank: PreferenceBank | None = None) -> FloatArray:
        """``P x Q`` per-query bank log-likelihoods of ``thetas`` (numpy, chunked over P)."""
        bank = self.bank if bank is None else bank
        if bank is None:
            return np.zeros((len(np.atleast_2d(thetas)), 0))
        thetas = np.atleast_2d(thetas)
        per = (
            bank.phi.size
            // bank.phi.shape[-1]
            * self.spec.policy.n_actions
            * self.spec.policy.n_features
        )
        chunk = max(1, 2**23 // max(per, 1))
        parts = [
            log_likelihood(thetas[lo : lo + chunk], bank, self.spec.policy, self.sigma_r)
            for lo in range(0, len(thetas), chunk)
        ]
        return np.concatenate(parts, axis=0)

    def proposals(self) -> FloatArray:
        """The bank's N proposal policies: prior draws and draws of the current sample."""
        n = self.settings.bank_size
        n_prior = n if self.bank is None else round(self.settings.prior_fraction * n)
        k = n - n_prior
        picks = self.samples[self.rng.choice(len(self.samples), k, replace=len(self.samples) < k)]
        return np.concatenate([self.prior_draws(n_prior), picks], axis=0)

    def update(
        self, queries: list[TrajectoryPreferenceQuery], y: NDArray[np.int64]
    ) -> UpdateDiagnostics:
        """Refresh the bank from the current sample and resample the posterior given D."""
        start = time.perf_counter()
        bank = build_bank(self.spec, queries, y, self.proposals(), self.rng)
        seed = int(self.rng.integers(2**31))
        # Each chain starts at its own draw of the previous posterior: a chain started between
        # two modes of a multimodal posterior would otherwise inflate R-hat for nothing.
        starts = self.samples[self.rng.choice(len(self.samples), self.settings.chains)]
        initvals = [{"theta": start} for start in starts]
        if self.settings.sampler == "smc":
            model = preference_model(
                bank, self.spec.policy, self.prior_mu, self.prior_sigma, self.sigma_r
            )
            try:
                with model, _quiet_pymc():
                    idata = pm.sample_smc(
                        draws=self.settings.draws,
                        chains=self.settings.chains,
                        cores=1,
                        random_seed=seed,
                        progressbar=False,
                        compute_convergence_checks=False,
                    )
            except ValueError as err:  # NaN tempering weights: PyMC's message says nothing
                ll = self.log_likelihood(self.samples, bank).sum(axis=1)
                raise RuntimeError(
                    f"SMC failed after {len(queries)} queries ({err}): its tempering weights "
                    "are NaN, so the compiled log-likelihood returned NaN or inf for some "
                    f"particle; the numpy log-likelihood of the current sample spans "
                    f"[{np.nanmin(ll):.3g}, {np.nanmax(ll):.3g}] with "
                    f"{int((~np.isfinite(ll)).sum())} non-finite values"
                ) from err
        else:
            model = self._compiled(bank)
            with model, _quiet_pymc():
                idata = pm.sample(
                    draws=self.settings.draws,
                    tune=self.settings.tune,
                    chains=self.settings.chains,
                    cores=1,
                    step=self._step,
                    initvals=initvals,
                    random_seed=seed,
                    progressbar=False,
                    compute_convergence_checks=False,
                )
        theta = idata.posterior["theta"].values  # chains x draws x d
        self.samples = theta.reshape(-1, self.dim)
        self.bank, self.idata = bank, idata
        self.energy = self.log_prior(self.samples) + self.log_likelihood(self.samples).sum(axis=1)
        with _quiet_pymc():
            summary = az.summary(idata, var_names=["theta"], kind="diagnostics")
        divergences = (
            int(idata.sample_stats["diverging"].sum()) if "diverging" in idata.sample_stats else 0
        )
        diag = UpdateDiagnostics(
            n_queries=len(queries),
            r_hat_max=float(summary["r_hat"].max()),
            ess_bulk_min=float(summary["ess_bulk"].min()),
            ess_tail_min=float(summary["ess_tail"].min()),
            divergences=divergences,
            seconds=time.perf_counter() - start,
        )
        self.history.append(diag)
        return diag

    def _compiled(self, bank: PreferenceBank) -> pm.Model:
        """The model with ``bank`` set; built and its step compiled on first use only."""
        coords = {"query": np.arange(bank.n_queries), "bank": np.arange(bank.log_proposal.shape[1])}
        if self._model is None:
            self._model = preference_model(
                bank, self.spec.policy, self.prior_mu, self.prior_sigma, self.sigma_r
            )
            with self._model:
                if self.settings.sampler == "nuts":
                    self._step = pm.NUTS(
                        target_accept=self.settings.target_accept,
                        max_treedepth=self.settings.max_treedepth,
                    )
                else:
                    self._step = pm.Slice()
            return self._model
        with self._model:
            pm.set_data(
                {
                    "phi": bank.phi,
                    "action_stats": bank.action_stats,
                    "mask": bank.mask.astype(np.int8),
                    "log_proposal": bank.log_proposal,
                    "dist_i": bank.dist_i,
                    "dist_j": bank.dist_j,
                    "y": bank.y,
                },
                coords=coords,
            )
        return self._model

    @property
    def map_theta(self) -> FloatArray:
        """The MAP policy: the sample of highest energy log P(D | θ) P(θ) (sec. 6.4.1)."""
        return self.samples[int(np.argmax(self.energy))].copy()

    @property
    def mean_theta(self) -> FloatArray:
        """The posterior-mean policy parameters."""
        return self.samples.mean(axis=0)

    def predictive(self, d_i: FloatArray, d_j: FloatArray) -> FloatArray:
        """P(y = 1 | ξ_i, ξ_j, D) = mean over the sample of Φ((d_j − d_i)/σ_r) (sec. 6.3.2).

        ``d_i``, ``d_j``: ``S x C`` dissimilarities of C candidate queries under the sample.
        """
        return np.asarray(response_probability(d_j - d_i, self.sigma_r)).mean(axis=0)


def simulated_dissimilarity(
    spec: BankSpec,
    thetas: FloatArray,
    queries: list[TrajectoryPreferenceQuery],
    n_sims: int,
    rng: np.random.Generator,
) -> tuple[FloatArray, FloatArray]:
    """Monte-Carlo (d(ξ_i, θ_p), d(ξ_j, θ_p)) for every policy and query: two ``P x C``.

    ``n_sims`` fresh K-step trajectories of π_θp from each query's start state (the thesis's
    estimate, sec. 6.2.2); all P · C · n_sims trajectories run in one batch.
    """
    p, c = len(thetas), len(queries)
    n_sims = check_positive_int("n_sims", n_sims)
    starts = np.stack([q.start for q in queries])
    rows_theta = np.repeat(thetas, c * n_sims, axis=0)
    rows_start = np.tile(np.repeat(starts, n_sims, axis=0), (p, 1))
    traj = rollout_from(spec.core, spec.policy, rows_theta, rows_start, spec.K, rng)
    obs, act = kernel_arrays(traj, spec.action_table)
    obs = obs.reshape(p, c, n_sims, *obs.shape[1:])
    act = act.reshape(p, c, n_sims, *act.shape[1:])
    obs_i = np.stack([q.obs_i for q in queries])[None, :, None]
    act_i = np.stack([q.act_i for q in queries])[None, :, None]
    obs_j = np.stack([q.obs_j for q in queries])[None, :, None]
    act_j = np.stack([q.act_j for q in queries])[None, :, None]
    d_i = trajectory_distance(obs_i, act_i, obs, act, spec.kernel).mean(axis=-1)
    d_j = trajectory_distance(obs_j, act_j, obs, act, spec.kernel).mean(axis=-1)
    return d_i, d_j


@dataclass(frozen=True)
class WeightedSample:
    """Importance-weighted draws: ``thetas`` ``P x d`` and normalised ``weights`` ``P``."""

    thetas: FloatArray
    weights: FloatArray

    @property
    def mean(self) -> FloatArray:
        return self.weights @ self.thetas

    @property
    def sd(self) -> FloatArray:
        centred = self.thetas - self.mean
        return np.sqrt(self.weights @ (centred * centred))

    @property
    def ess(self) -> float:
        """Kish's effective sample size 1 / Σ w²."""
        return float(1.0 / np.sum(self.weights**2))


def reference_posterior(
    spec: BankSpec,
    queries: list[TrajectoryPreferenceQuery],
    y: NDArray[np.int64],
    n_prior: int,
    n_sims: int,
    rng: np.random.Generator,
    prior_mu: float = PRIOR_MU,
    prior_sigma: float = PRIOR_SIGMA,
    sigma_r: float = SIGMA_R,
) -> WeightedSample:
    """A sampler-free reference: importance sampling from the prior with fresh simulations.

    θ_p ~ N(μ, σ² I), p = 1 … n_prior; weight ∝ Π_q Φ((2y_q − 1)(d̂_j − d̂_i)/σ_r) with d̂ the
    Monte-Carlo estimate of :func:`simulated_dissimilarity` (``n_sims`` trajectories per
    policy and query, no bank). Consistent as n_prior, n_sims → ∞, so it checks the bank
    likelihood and the sampler together.
    """
    thetas = prior_mu + prior_sigma * rng.standard_normal((n_prior, spec.policy.dim))
    chunk = max(1, 4096 // max(len(queries) * n_sims, 1))
    d_i, d_j = [], []
    for lo in range(0, n_prior, chunk):
        a, b = simulated_dissimilarity(spec, thetas[lo : lo + chunk], queries, n_sims, rng)
        d_i.append(a)
        d_j.append(b)
    sign = 2.0 * np.asarray(y) - 1.0
    from scipy import special

    log_w = special.log_ndtr(sign * (np.concatenate(d_j) - np.concatenate(d_i)) / sigma_r).sum(1)
    weights = np.exp(log_softmax(log_w, np))
    return WeightedSample(thetas, weights)


def compare_with_reference(samples: FloatArray, reference: WeightedSample) -> dict[str, float]:
    """How far a posterior sample is from the reference, per coordinate of θ.

    Returns the largest |mean − reference mean| in reference standard deviations, the range
    of the ratio sd / reference sd, and the reference's effective sample size.
    """
    z = np.abs(samples.mean(axis=0) - reference.mean) / reference.sd
    ratio = samples.std(axis=0) / reference.sd
    return {
        "max_abs_mean_z": float(z.max()),
        "sd_ratio_min": float(ratio.min()),
        "sd_ratio_max": float(ratio.max()),
        "reference_ess": reference.ess,
    }


__all__ = [
    "BankSpec",
    "FixedStartCore",
    "PreferencePosterior",
    "SamplerSettings",
    "UpdateDiagnostics",
    "WeightedSample",
    "build_bank",
    "compare_with_reference",
    "controller_from",
    "expected_dissimilarity",
    "reference_posterior",
    "rollout_from",
    "simulated_dissimilarity",
]
