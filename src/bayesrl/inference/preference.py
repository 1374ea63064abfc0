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
- **Compiles.** The default sampler compiles nothing per update: nutpie's NUTS (Rust)
  calls the bank log-likelihood and gradient of
  :func:`~bayesrl.models.preference.bank_log_likelihood_and_gradient`, two numba loops
  compiled once per process (and cached on disk); its model is built once per learner and
  each update passes the new bank by ``with_data``. For PyMC's NUTS and Slice the PyMC model
  is built once per learner with ``pm.Data`` for the bank and the step (its compiled
  log-density and gradient) is reused, so a later update is ``pm.set_data`` plus sampling.
  ``pm.sample_smc`` compiles its own functions on every call.

Samplers (``SamplerSettings.sampler``): the bank likelihood is smooth, so NUTS (HMC, as the
thesis) applies. ``nutpie`` is the default: at 10–100 mountain-car queries, 2 chains x 500
draws mostly reach R-hat ≤ 1.01 and bulk ESS ≥ 400 (not every 10-query update: the misses are
in docs/decisions.md), at the highest ESS per second of the candidates that compile once,
against the sampler-free reference of
:mod:`bayesrl.inference.preference_reference` (docs/decisions.md;
``benchmarks/bench_preference.py`` prints the comparison). PyMC's ``nuts``, ``slice`` and
``smc`` sample the same model and stay selectable.

MAP and mean policies (sec. 6.4.1): the MAP policy is the posterior draw of highest energy
log P(D | θ) P(θ) under the current bank, as the thesis selects it; the posterior-mean policy
is also offered.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import arviz as az
import numpy as np
import pymc as pm
from numpy.typing import NDArray

from bayesrl.inference.preference_bank import BankSpec, build_bank
from bayesrl.inference.sampling import quiet_pymc
from bayesrl.models.preference import (
    PRIOR_MU,
    PRIOR_SIGMA,
    SIGMA_R,
    PackedBank,
    PreferenceBank,
    TrajectoryPreferenceQuery,
    bank_log_likelihood_and_gradient,
    log_likelihood,
    pack_bank,
    preference_model,
    response_probability,
)
from bayesrl.utils import FloatArray, check_positive_int


@dataclass(frozen=True)
class SamplerSettings:
    """How each posterior update samples (sec. 6.2.2)."""

    draws: int = 500
    """Posterior draws per chain kept per update (SMC: particles per chain)."""
    tune: int = 300
    """Tuning (warm-up) iterations per chain per update (unused by SMC)."""
    chains: int = 2
    """Chains per update (run one after the other; R-hat needs at least 2)."""
    bank_size: int = 16
    """N, bank trajectories per query (one per proposal policy)."""
    prior_fraction: float = 0.25
    """Fraction of the bank's proposal policies drawn from the prior (defensive IS)."""
    sampler: Literal["nutpie", "nuts", "slice", "smc"] = "nutpie"
    """nutpie (the default: nutpie's NUTS on the compiled bank gradient, see
    docs/decisions.md), or PyMC's nuts, slice or smc on the PyMC model."""
    target_accept: float = 0.8
    """NUTS target acceptance rate (nutpie and PyMC's NUTS)."""
    max_treedepth: int = 7
    """NUTS tree-depth cap, nutpie's and PyMC's (at most 2**depth leapfrog steps per draw;
    their default is 10)."""
    retry_r_hat: float = 1.05
    """An update whose largest R-hat exceeds this is sampled once more, from the same
    starts, with twice the tuning and draws, thinned back to ``draws`` (inf: never). Now and
    then 300 tuning steps do not adapt both chains (R-hat 1.41 at one of 24 mountain-car
    updates; 1.006 at twice the length); a posterior that is truly multimodal keeps its high
    R-hat, which the diagnostics report."""

    def validate(self) -> None:
        for name in ("draws", "tune", "chains", "bank_size", "max_treedepth"):
            check_positive_int(name, getattr(self, name))
        if not 0.0 <= self.prior_fraction <= 1.0:
            raise ValueError(f"prior_fraction must lie in [0, 1], got {self.prior_fraction!r}")
        if self.sampler not in ("nutpie", "nuts", "slice", "smc"):
            raise ValueError(
                f"sampler must be one of nutpie, nuts, slice, smc, got {self.sampler!r}"
            )
        if not 0.0 < self.target_accept < 1.0:
            raise ValueError(f"target_accept must lie in (0, 1), got {self.target_accept!r}")
        if not self.retry_r_hat >= 1.0:
            raise ValueError(f"retry_r_hat must be at least 1 (or inf), got {self.retry_r_hat!r}")


@dataclass(frozen=True)
class UpdateDiagnostics:
    """Convergence of one posterior update: R-hat, ESS, divergences, wall time."""

    n_queries: int
    r_hat_max: float
    ess_bulk_min: float
    ess_tail_min: float
    divergences: int
    seconds: float
    attempts: int = 1
    """Sampler runs of the update: 2 when the first run's R-hat exceeded ``retry_r_hat``."""

    def as_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in self.__dict__.items()}


def _diagnostics(idata: Any) -> Any:
    """ArviZ's R-hat and ESS of θ, one row per component."""
    with quiet_pymc():
        return az.summary(idata, var_names=["theta"], kind="diagnostics", round_to="none")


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
        self._nutpie: Any = None
        self._slice_tuning: tuple[FloatArray, float] | None = None
        self._starts: FloatArray = self.samples[: self.settings.chains]

    @property
    def dim(self) -> int:
        return self.spec.policy.dim

    def state(self) -> dict[str, Any]:
        """Everything later updates and selections read, as numpy arrays, numbers and this
        package's dataclasses: the sample, its energies, the last bank, the history, the
        chains' starts and, for ``sampler="slice"``, the slice widths PyMC's ``Slice`` has
        tuned so far (it keeps them from one ``pm.sample`` to the next). Not saved: the last
        InferenceData, which no later update or selection reads (None after a
        :meth:`restore` until the next update), and the compiled models, caches rebuilt on
        use. The randomness is the caller's ``rng``, saved by whoever owns it."""
        slice_tuning = None
        if isinstance(self._step, pm.Slice):
            slice_tuning = (np.array(self._step.w, np.float64), float(self._step.n_tunes))
        return {
            "samples": self.samples,
            "energy": self.energy,
            "bank": self.bank,
            "history": list(self.history),
            "starts": self._starts,
            "slice_tuning": slice_tuning,
        }

    def restore(self, state: Mapping[str, Any]) -> None:
        """Set the posterior to a :meth:`state` of a posterior of the same spec and model."""
        samples = np.asarray(state["samples"], np.float64)
        if samples.ndim != 2 or samples.shape[1] != self.dim:
            raise ValueError(
                f"the saved sample has shape {samples.shape}, expected (S, {self.dim}) "
                "for this policy class"
            )
        energy = np.asarray(state["energy"], np.float64)
        if energy.shape != (len(samples),):
            raise ValueError(f"the saved energies have shape {energy.shape}, not ({len(samples)},)")
        self.samples, self.energy = samples, energy
        self.idata, self.bank = None, state["bank"]
        self.history = list(state["history"])
        self._starts = np.asarray(state["starts"], np.float64)
        self._model = self._step = None
        self._slice_tuning = state["slice_tuning"]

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
        idata = self._sample(bank, starts, seed, len(queries), 1)
        summary = _diagnostics(idata)
        attempts = 1
        if float(summary["r_hat"].max()) > self.settings.retry_r_hat:
            idata = self._sample(bank, starts, seed + 1, len(queries), 2)
            summary = _diagnostics(idata)
            attempts = 2
        theta = idata.posterior["theta"].values  # chains x draws x d
        self.samples = theta.reshape(-1, self.dim)
        self.bank, self.idata = bank, idata
        if self.settings.sampler == "nutpie":  # its log-density is the energy (prior normalised)
            self.energy = np.asarray(idata.sample_stats["logp"].values.reshape(-1), np.float64)
        else:
            self.energy = self.log_prior(self.samples) + self.log_likelihood(self.samples).sum(
                axis=1
            )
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
            attempts=attempts,
        )
        self.history.append(diag)
        return diag

    def _sample(
        self, bank: PreferenceBank, starts: FloatArray, seed: int, n_queries: int, scale: int
    ) -> Any:
        """One run of the chosen sampler at ``scale`` times the tuning and draws, thinned
        back to ``draws`` per chain."""
        draws, tune = self.settings.draws * scale, self.settings.tune * scale
        initvals = [{"theta": start} for start in starts]
        if self.settings.sampler == "nutpie":
            idata = self._sample_nutpie(bank, starts, seed, draws, tune)
        elif self.settings.sampler == "smc":
            model = preference_model(
                bank, self.spec.policy, self.prior_mu, self.prior_sigma, self.sigma_r
            )
            try:
                with model, quiet_pymc():
                    idata = pm.sample_smc(
                        draws=draws,
                        chains=self.settings.chains,
                        cores=1,
                        random_seed=seed,
                        progressbar=False,
                        compute_convergence_checks=False,
                    )
            except ValueError as err:  # NaN tempering weights: PyMC's message says nothing
                ll = self.log_likelihood(self.samples, bank).sum(axis=1)
                raise RuntimeError(
                    f"SMC failed after {n_queries} queries ({err}): its tempering weights "
                    "are NaN, so the compiled log-likelihood returned NaN or inf for some "
                    f"particle; the numpy log-likelihood of the current sample spans "
                    f"[{np.nanmin(ll):.3g}, {np.nanmax(ll):.3g}] with "
                    f"{int((~np.isfinite(ll)).sum())} non-finite values"
                ) from err
        else:
            model = self._compiled(bank)
            with model, quiet_pymc():
                idata = pm.sample(
                    draws=draws,
                    tune=tune,
                    chains=self.settings.chains,
                    cores=1,
                    step=self._step,
                    initvals=initvals,
                    random_seed=seed,
                    progressbar=False,
                    compute_convergence_checks=False,
                )
        if scale > 1:
            idata = idata.isel(draw=slice(scale - 1, None, scale))
        return idata

    def _sample_nutpie(
        self, bank: PreferenceBank, starts: FloatArray, seed: int, draws: int, tune: int
    ) -> Any:
        """nutpie's NUTS on log P(θ) + :func:`bank_log_likelihood_and_gradient` (sec. 6.2.2).

        What this adds over ``nutpie.compile_pymc_model``: the log-density and gradient are
        the compiled loops of :mod:`bayesrl.models.preference` (numba, compiled once per
        process and cached on disk), a few times cheaper per gradient than the PyTensor graph,
        with nothing to recompile when the bank changes: the model is built once per learner
        and every update passes the new bank by ``with_data``. Chains start at draws of the
        previous posterior; the mass matrix is nutpie's low-rank-modified adaptation (the
        posterior's correlated directions, e.g. a softmax's shift-invariant one, would
        otherwise cost many leapfrog steps). One core: cells are the unit of parallelism.
        """
        import nutpie
        from nutpie.compiled_pyfunc import from_pyfunc

        packed = pack_bank(bank, self.spec.policy, self.sigma_r)
        if self._nutpie is None:
            d, mu, sigma = self.dim, self.prior_mu, self.prior_sigma
            const = -d * math.log(sigma * math.sqrt(2 * math.pi))

            def make_logp() -> Any:
                def logp(x: FloatArray, bank: PackedBank) -> tuple[float, FloatArray]:
                    ll, grad = bank_log_likelihood_and_gradient(x, bank)
                    z = (x - mu) / sigma
                    return ll + const - 0.5 * float(z @ z), grad - z / sigma

                return logp

            def make_expand(seed1: int, seed2: int, chain: int) -> Any:
                def expand(x: FloatArray, bank: PackedBank) -> dict[str, FloatArray]:
                    return {"theta": np.array(x, dtype=np.float64)}

                return expand

            def initial_point(seed: int) -> FloatArray:
                return np.array(self._starts[int(seed) % len(self._starts)], dtype=np.float64)

            self._nutpie = from_pyfunc(
                d,
                make_logp,
                make_expand,
                [np.dtype("float64")],
                [(d,)],
                ["theta"],
                coords={"param": np.arange(d)},
                dims={"theta": ("param",)},
                shared_data={"bank": packed},
                make_initial_point_fn=initial_point,
            )
        self._starts = starts
        with quiet_pymc():
            return nutpie.sample(
                self._nutpie.with_data(bank=packed),
                draws=draws,
                tune=tune,
                chains=self.settings.chains,
                cores=1,
                seed=seed,
                progress_bar=False,
                low_rank_modified_mass_matrix=True,
                target_accept=self.settings.target_accept,
                maxdepth=self.settings.max_treedepth,
            )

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
                    if self._slice_tuning is not None:  # a restored posterior's widths
                        self._step.w, self._step.n_tunes = self._slice_tuning
                        self._slice_tuning = None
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


__all__ = [
    "PreferencePosterior",
    "SamplerSettings",
    "UpdateDiagnostics",
]
