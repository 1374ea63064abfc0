"""Seconds per QBD query against BoTorch's PairwiseGP + EUBO, and the sampler comparison.

Part 1 — mountain car (K = 10, 16 policy parameters). n Random queries (a start state of
P̂0 and two prior policies) answered by the automated expert (seed 0), n = 10, 50, 100. At
each n, side by side in this process:

- the default posterior update (:class:`SamplerSettings`: nutpie's NUTS, 2 chains x 500
  draws after 300 tuning iterations, a 16-trajectory bank per query): its R-hat (rank-
  normalised split R-hat, unrounded) and bulk ESS, the bars being 1.01 and 400;
- one QBD query: ``qbd_query`` with the default :class:`QuerySettings` plus the posterior
  update with its answer (n + 1 queries);
- one PairwiseGP query on the same answered queries: ``pairwise_gp_step`` (refit
  ``PairwiseGP`` on the n compared policy pairs, then analytic EUBO over ``n_candidates``
  pairs), the peer's whole query.

Both run on one core (torch single-threaded, as in every cell; nutpie's chains one after the
other). Every timing is printed beside ``os.getloadavg()``; each is taken after a warm-up call of
the same code (the one-off numba compile of the bank gradient happens in the first update).

Part 2 — the sampler choice of :mod:`bayesrl.inference.preference`, on mountain car with 10
Random queries and one bank for all samplers: the posterior of each candidate against the
sampler-free reference (importance sampling from 20,000 prior draws, 8 fresh simulations per
draw and query): seconds (after its one compile, printed apart), the largest |mean −
reference mean| in reference sd, the range of sd / reference sd, R-hat, bulk ESS and bulk
ESS per second. The candidates: nutpie on the compiled bank gradient (the default); nutpie
on PyMC's model (``compile_pymc_model`` once, the bank by ``with_data``); PyMC's NUTS with
its compiled step reused through ``pm.set_data``; PyMC's SMC (``pm.sample_smc``, which
compiles on every call). PyMC's JAX samplers (numpyro, blackjax) are not candidates:
``pymc.sampling.jax`` replaces shared variables by constants, so every update would be a
new JIT compile. PyMC's NUTS runs 250 draws after 200 tuning iterations (its ESS per second
is what is compared; at the default 500 + 300 it alone would take minutes). Part 3: the
default and SMC with 1000 particles again at 50 queries on one bank.

Part 4 — are the posteriors unimodal? Four chains of the default sampler on the acrobot (30
Random queries, banks of 16 and 64 trajectories per query) and cart-pole (20): R-hat, ESS and
each chain's mean bank log-likelihood. Part 5 — a candidate measured and not adopted:
nutpie on θ whitened by the previous posterior's mean and covariance, 100 tuning steps and a
diagonal mass matrix, against the default on the same banks. Part 6 — is the information
in the answers? No sampler: for n Random queries on mountain car and cart-pole, the exact
log-likelihood (8 fresh simulations per policy and query, sec. 6.2.2) of 1000 prior draws;
the returns of the five with the highest log posterior, against the prior's random policies
and the expert; on cart-pole also policies along the bang-bang target's gains at logit
contrast c (``tests/policies/test_preference.py`` builds the same), and cart-pole again with
an expert answering from the softmax at c = 8; and the median gap |d_j − d_i| the expert sees
over 200 Random queries, against σ_r. ``python
benchmarks/bench_preference.py information`` runs part 6 alone.

The last line is the target cell: the QBD/PairwiseGP seconds-per-query ratio at 50 (bar 3).

Run: ``.venv/bin/python benchmarks/bench_preference.py``.
"""

from __future__ import annotations

import os
import time
from dataclasses import replace
from typing import Any

import numpy as np

from bayesrl.inference.preference import PreferencePosterior, SamplerSettings
from bayesrl.inference.preference import _diagnostics as theta_diagnostics
from bayesrl.inference.preference_bank import build_bank
from bayesrl.inference.preference_reference import compare_with_reference, reference_posterior
from bayesrl.inference.sampling import quiet_pymc
from bayesrl.models.preference import preference_model
from bayesrl.policies.preference.domains import make_domain
from bayesrl.policies.preference.expert import AutomatedExpert
from bayesrl.policies.preference.learning import pairwise_gp_step
from bayesrl.policies.preference.queries import QuerySettings, paired_queries, qbd_query
from bayesrl.utils import FloatArray

SIZES = (10, 50, 100)
BAR_RATIO, BAR_R_HAT, BAR_ESS = 3.0, 1.01, 400.0


def load() -> str:
    return "load " + "/".join(f"{x:.1f}" for x in os.getloadavg())


def answered(domain: Any, n: int, rng: np.random.Generator) -> tuple[list, np.ndarray, Any]:
    """n Random queries (prior policy pairs), the expert's answers and the policy pairs."""
    expert = AutomatedExpert(domain)
    sigma = QuerySettings().prior_sigma
    pairs = sigma * rng.standard_normal((n, 2, domain.policy.dim))
    starts = domain.start_sampler(n, rng)
    queries = paired_queries(domain, starts, pairs[:, 0], pairs[:, 1], rng)
    ys = np.array([expert.answer(q, rng) for q in queries])
    return queries, ys, pairs


def comparisons(pairs: np.ndarray, ys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    xs = pairs.reshape(-1, pairs.shape[-1])
    rows = [[2 * q, 2 * q + 1] if y == 1 else [2 * q + 1, 2 * q] for q, y in enumerate(ys)]
    return xs, np.array(rows)


def time_per_query() -> tuple[float, list[tuple[int, float, float]]]:
    domain = make_domain("mountain-car")
    settings = QuerySettings()
    rng = np.random.default_rng(0)
    queries, ys, pairs = answered(domain, max(SIZES) + 1, rng)
    posterior = PreferencePosterior(domain.bank_spec, settings=settings.sampler, rng=rng)
    start = time.perf_counter()
    posterior.update(queries[:2], ys[:2])
    print(
        f"first update (numba compile of the bank gradient): "
        f"{time.perf_counter() - start:.1f} s ({load()})"
    )
    xs, comp = comparisons(pairs, ys)
    pairwise_gp_step(xs[:20], comp[:10], settings, rng)  # warm-up
    print(
        f"{'n':>4}{'R-hat':>8}{'ESS':>6}{'update s':>10}{'qbd s':>8}{'pgp s':>8}{'ratio':>7}  load"
    )
    ratio_at_50 = float("nan")
    quality = []
    for n in SIZES:
        diag = posterior.update(queries[:n], ys[:n])
        quality.append((n, diag.r_hat_max, diag.ess_bulk_min))
        qbd_query(domain, posterior, settings, rng)  # warm-up
        t0 = time.perf_counter()
        qbd_query(domain, posterior, settings, rng)
        select = time.perf_counter() - t0
        t0 = time.perf_counter()
        posterior.update(queries[: n + 1], ys[: n + 1])
        update = time.perf_counter() - t0
        t0 = time.perf_counter()
        pairwise_gp_step(xs[: 2 * n], comp[:n], settings, rng)
        pgp = time.perf_counter() - t0
        ratio = (select + update) / pgp
        print(
            f"{n:>4}{diag.r_hat_max:>8.4f}{diag.ess_bulk_min:>6.0f}{update:>10.2f}"
            f"{select + update:>8.2f}{pgp:>8.2f}{ratio:>7.2f}  {load()}"
            f"   (qbd selection {select:.3f} s; update at n+1: R-hat "
            f"{posterior.history[-1].r_hat_max:.4f}, ESS {posterior.history[-1].ess_bulk_min:.0f},"
            f" {posterior.history[-1].divergences} divergences)"
        )
        if n == 50:
            ratio_at_50 = ratio
    return ratio_at_50, quality


def _diagnostics(idata: Any) -> tuple[float, float]:
    """The largest R-hat and the smallest bulk ESS of θ, as the update reports them."""
    s = theta_diagnostics(idata)
    return float(s["r_hat"].max()), float(s["ess_bulk"].min())


def sampler_comparison() -> None:
    import nutpie
    import pymc as pm

    domain = make_domain("mountain-car")
    rng = np.random.default_rng(1)
    queries, ys, _ = answered(domain, 10, rng)
    t0 = time.perf_counter()
    reference = reference_posterior(
        domain.bank_spec, queries, ys, 20_000, 8, np.random.default_rng(2)
    )
    print(
        f"\nreference: IS from 20000 prior draws, ESS {reference.ess:.0f}, "
        f"{time.perf_counter() - t0:.1f} s ({load()})"
    )
    probe = PreferencePosterior(domain.bank_spec, rng=np.random.default_rng(3))
    bank = build_bank(domain.bank_spec, queries, ys, probe.proposals(), np.random.default_rng(4))
    starts = probe.samples[:2]
    rows = []

    def row(name: str, compile_s: float, seconds: float, samples: Any, idata: Any) -> None:
        cmp = compare_with_reference(samples, reference)
        r_hat, ess = _diagnostics(idata)
        rows.append((name, compile_s, seconds, cmp, r_hat, ess, load()))

    # 1. the default: nutpie on the compiled bank gradient (no compile but numba's, cached).
    posterior = PreferencePosterior(domain.bank_spec, rng=np.random.default_rng(5))
    posterior._sample_nutpie(bank, starts, 0)  # the one-off numba compile, outside timing
    t0 = time.perf_counter()
    idata = posterior._sample_nutpie(bank, starts, 1)
    seconds = time.perf_counter() - t0
    row("nutpie-bank", 0.0, seconds, idata.posterior["theta"].values.reshape(-1, 16), idata)

    defaults = SamplerSettings()
    model = preference_model(bank, domain.policy)
    # 2. nutpie on PyMC's model, compiled once (numba backend).
    t0 = time.perf_counter()
    with quiet_pymc():
        compiled = nutpie.compile_pymc_model(model, backend="numba")
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    idata = nutpie.sample(
        compiled.with_data(y=bank.y),
        draws=defaults.draws,
        tune=defaults.tune,
        chains=2,
        cores=1,
        seed=1,
        progress_bar=False,
        low_rank_modified_mass_matrix=True,
    )
    row(
        "nutpie-pymc",
        compile_s,
        time.perf_counter() - t0,
        idata.posterior["theta"].values.reshape(-1, 16),
        idata,
    )

    # 3. PyMC's NUTS, its compiled step reused (the step is compiled by a first update).
    nuts = PreferencePosterior(
        domain.bank_spec, settings=replace(defaults, sampler="nuts"), rng=np.random.default_rng(6)
    )
    t0 = time.perf_counter()
    nuts._compiled(bank)
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    with nuts._model, quiet_pymc():
        pm.set_data({"y": bank.y})
        idata = pm.sample(  # fewer draws than the others: its ESS/s is what is compared
            draws=250,
            tune=200,
            chains=2,
            cores=1,
            step=nuts._step,
            initvals=[{"theta": s} for s in starts],
            random_seed=1,
            progressbar=False,
            compute_convergence_checks=False,
        )
    row(
        "pymc-nuts",
        compile_s,
        time.perf_counter() - t0,
        idata.posterior["theta"].values.reshape(-1, 16),
        idata,
    )

    # 4. PyMC's SMC (compiles inside every call: its time includes the compile).
    for particles in (150, 1000):
        t0 = time.perf_counter()
        with model, quiet_pymc():
            idata = pm.sample_smc(
                draws=particles,
                chains=2,
                cores=1,
                random_seed=1,
                progressbar=False,
                compute_convergence_checks=False,
            )
        row(
            f"pymc-smc-{particles}",
            float("nan"),
            time.perf_counter() - t0,
            idata.posterior["theta"].values.reshape(-1, 16),
            idata,
        )

    print(
        f"{'sampler':<15}{'compile':>8}{'seconds':>9}{'max|z|':>8}{'sd ratio':>12}"
        f"{'R-hat':>8}{'ESS':>6}{'ESS/s':>8}  load"
    )
    for name, compile_s, seconds, cmp, r_hat, ess, ld in rows:
        print(
            f"{name:<15}{compile_s:>8.1f}{seconds:>9.2f}{cmp['max_abs_mean_z']:>8.2f}"
            f"{cmp['sd_ratio_min']:>6.2f}-{cmp['sd_ratio_max']:<5.2f}{r_hat:>8.4f}"
            f"{ess:>6.0f}{ess / seconds:>8.1f}  {ld}"
        )


def smc_against_default_at_50() -> None:
    """The two fastest candidates at 10 queries again at 50: no reference (its ESS is too
    small there), R-hat, bulk ESS and ESS/s on one bank."""
    import pymc as pm

    domain = make_domain("mountain-car")
    rng = np.random.default_rng(7)
    queries, ys, _ = answered(domain, 50, rng)
    probe = PreferencePosterior(domain.bank_spec, rng=np.random.default_rng(8))
    bank = build_bank(domain.bank_spec, queries, ys, probe.proposals(), np.random.default_rng(9))
    print(
        f"\nat 50 queries, one bank:\n{'sampler':<15}{'seconds':>9}{'R-hat':>8}{'ESS':>6}"
        f"{'ESS/s':>8}{'div':>5}  load"
    )
    posterior = PreferencePosterior(domain.bank_spec, rng=np.random.default_rng(10))
    t0 = time.perf_counter()
    idata = posterior._sample(bank, probe.samples[:2], 1, 50, 1)
    seconds = time.perf_counter() - t0
    r_hat, ess = _diagnostics(idata)
    div = int(idata.sample_stats["diverging"].sum())
    print(
        f"{'nutpie-bank':<15}{seconds:>9.2f}{r_hat:>8.4f}{ess:>6.0f}{ess / seconds:>8.1f}"
        f"{div:>5}  {load()}"
    )
    model = preference_model(bank, domain.policy)
    t0 = time.perf_counter()
    with model, quiet_pymc():
        idata = pm.sample_smc(
            draws=1000,
            chains=2,
            cores=1,
            random_seed=1,
            progressbar=False,
            compute_convergence_checks=False,
        )
    seconds = time.perf_counter() - t0
    r_hat, ess = _diagnostics(idata)
    print(
        f"{'pymc-smc-1000':<15}{seconds:>9.2f}{r_hat:>8.4f}{ess:>6.0f}{ess / seconds:>8.1f}"
        f"{'':>5}  {load()}"
    )


def _previous_posterior(
    domain: Any, n: int, settings: SamplerSettings, seed: int
) -> tuple[PreferencePosterior, Any, FloatArray]:
    """The default posterior after n Random queries, and a bank for n + 1 (as the next update
    would build it) with ``settings``'s bank size and draws of that posterior as starts."""
    rng = np.random.default_rng(seed)
    queries, ys, _ = answered(domain, n + 1, rng)
    posterior = PreferencePosterior(domain.bank_spec, rng=rng)
    posterior.update(queries[:2], ys[:2])
    posterior.update(queries[:n], ys[:n])
    posterior.settings = settings
    bank = build_bank(domain.bank_spec, queries, ys, posterior.proposals(), posterior.rng)
    starts = posterior.samples[posterior.rng.choice(len(posterior.samples), settings.chains)]
    return posterior, bank, starts


def modes() -> None:
    """Part 4: are the acrobot's and cart-pole's posteriors unimodal? Four chains of the
    default sampler (1000 draws each) from four draws of the previous posterior, on one bank
    of 16 or 64 trajectories per query: R-hat, bulk ESS, and each chain's mean bank
    log-likelihood log P(D | θ). Chains that agree in R-hat but not in log-likelihood sit in
    different modes."""
    print(
        f"\nmodes: 4 chains x 1000 draws of the default sampler, one bank\n"
        f"{'domain':<14}{'n':>4}{'bank':>6}{'seconds':>9}{'R-hat':>8}{'ESS':>6}{'div':>5}"
        f"  per-chain mean log P(D|θ)  load"
    )
    for name, n, bank_size in (("acrobot", 30, 16), ("acrobot", 30, 64), ("cartpole", 20, 16)):
        domain = make_domain(name)
        settings = replace(SamplerSettings(), chains=4, draws=1000, bank_size=bank_size)
        posterior, bank, starts = _previous_posterior(domain, n, settings, 0)
        t0 = time.perf_counter()
        idata = posterior._sample(bank, starts, 99, n + 1, 1)
        seconds = time.perf_counter() - t0
        r_hat, ess = _diagnostics(idata)
        div = int(idata.sample_stats["diverging"].sum())
        theta = idata.posterior["theta"].values
        per_chain = [posterior.log_likelihood(t[::10], bank).sum(axis=1).mean() for t in theta]
        print(
            f"{name:<14}{n + 1:>4}{bank_size:>6}{seconds:>9.1f}{r_hat:>8.3f}{ess:>6.0f}{div:>5}"
            f"  {' '.join(f'{v:6.2f}' for v in per_chain)}  {load()}"
        )


def whitened_candidate() -> None:
    """Part 5: a candidate that was measured and not adopted (docs/decisions.md): nutpie on
    θ = m + L x, m and L L' the previous posterior's sample mean and covariance, with a
    diagonal mass matrix and 100 tuning steps instead of 300, against the default, on the
    same bank and starts (two seeds each): seconds, gradient evaluations, R-hat, bulk ESS,
    ESS/s and divergences."""
    import nutpie
    from nutpie.compiled_pyfunc import from_pyfunc

    from bayesrl.models.preference import bank_log_likelihood_and_gradient, pack_bank

    def whitened(posterior: PreferencePosterior, bank: Any, starts: FloatArray, seed: int) -> Any:
        packed = pack_bank(bank, posterior.spec.policy, posterior.sigma_r)
        d, mu, sigma = posterior.dim, posterior.prior_mu, posterior.prior_sigma
        m = posterior.samples.mean(axis=0)
        chol = np.linalg.cholesky(np.cov(posterior.samples.T) + 1e-9 * np.eye(d))
        xs = np.linalg.solve(chol, (starts - m).T).T

        def make_logp() -> Any:
            def logp(x: FloatArray, bank: Any) -> tuple[float, FloatArray]:
                theta = m + chol @ x
                ll, grad = bank_log_likelihood_and_gradient(theta, bank)
                z = (theta - mu) / sigma
                return ll - 0.5 * float(z @ z), chol.T @ (grad - z / sigma)

            return logp

        def make_expand(seed1: int, seed2: int, chain: int) -> Any:
            return lambda x, bank: {"theta": m + chol @ x}

        model = from_pyfunc(
            d,
            make_logp,
            make_expand,
            [np.dtype("float64")],
            [(d,)],
            ["theta"],
            coords={"param": np.arange(d)},
            dims={"theta": ("param",)},
            shared_data={"bank": packed},
            make_initial_point_fn=lambda s: np.array(xs[int(s) % len(xs)]),
        )
        with quiet_pymc():
            return nutpie.sample(
                model,
                draws=500,
                tune=100,
                chains=2,
                cores=1,
                seed=seed,
                progress_bar=False,
                target_accept=0.8,
                maxdepth=7,
            )

    print(
        f"\nwhitened by the previous posterior (tune 100, diagonal mass matrix) against the "
        f"default\n{'domain':<14}{'n':>4} {'sampler':<10}{'seconds':>9}{'grads':>7}"
        f"{'R-hat':>8}{'ESS':>6}{'ESS/s':>8}{'div':>5}  load"
    )
    for name, n in (("mountain-car", 50), ("mountain-car", 100), ("acrobot", 30)):
        domain = make_domain(name)
        posterior, bank, starts = _previous_posterior(domain, n, SamplerSettings(), 0)
        for seed in (7, 8):
            for label in ("default", "whitened"):
                t0 = time.perf_counter()
                if label == "default":
                    idata = posterior._sample(bank, starts, seed, n + 1, 1)
                else:
                    idata = whitened(posterior, bank, starts, seed)
                seconds = time.perf_counter() - t0
                grads = int(
                    idata.sample_stats["n_steps"].sum() + idata.warmup_sample_stats["n_steps"].sum()
                )
                r_hat, ess = _diagnostics(idata)
                div = int(idata.sample_stats["diverging"].sum())
                print(
                    f"{name:<14}{n + 1:>4} {label:<10}{seconds:>9.2f}{grads:>7}{r_hat:>8.4f}"
                    f"{ess:>6.0f}{ess / seconds:>8.1f}{div:>5}  {load()}"
                )


def _along_target(domain: Any, contrast: float) -> FloatArray:
    """Cart-pole: the softmax policy along the reference gains at logit contrast ``contrast``
    (:func:`bayesrl.envs.cartpole.target_along_gains`, the ch. 6 expert's target at 8)."""
    from bayesrl.envs.cartpole import target_along_gains

    return target_along_gains(domain.core.feature_scale, contrast)


def _exact_log_lik(
    domain: Any,
    expert: AutomatedExpert,
    thetas: FloatArray,
    queries: list,
    ys: np.ndarray,
    rng: np.random.Generator,
) -> FloatArray:
    """log P(D | θ) of eq. 6.1 for each row of ``thetas``, d by 8 fresh simulations."""
    from scipy.special import log_ndtr

    from bayesrl.inference.preference_bank import simulated_dissimilarity

    d_i, d_j = simulated_dissimilarity(domain.bank_spec, thetas, queries, 8, rng)
    sign = np.where(ys == 1, 1.0, -1.0)
    return np.asarray(log_ndtr(sign * (d_j - d_i) / expert.sigma_r).sum(axis=1))


def information(
    draws: int = 1000,
    sizes: tuple[int, ...] = (20, 60, 100),
    cases: tuple[tuple[str, float | None], ...] = (
        ("mountain-car", None),
        ("cartpole", None),
        ("cartpole", 8.0),
    ),
) -> None:
    """Part 6: do the policies the exact posterior favours perform, without any sampler?

    ``cases`` are (domain, c): c None keeps the domain's expert; a number makes cart-pole's
    expert answer from the softmax policy along its target's gains at contrast c (a target
    inside the learner's policy class) instead of the bang-bang target.
    """
    from bayesrl.models.policy import parametric_controller
    from bayesrl.policies.preference.domains import (
        evaluate_policy,
        random_policy_return,
        target_return,
    )

    print("\n== part 6: the exact posterior's best prior draws (no sampler)")
    print(
        f"{'domain, expert':<22}{'n':>4}  {'log lik max, 99%':>17}  top 5 by log posterior: return"
    )
    sigma = QuerySettings().prior_sigma
    for name, contrast in cases:
        domain = make_domain(name)
        if contrast is not None:
            theta = _along_target(domain, contrast)
            target = parametric_controller(domain.policy, theta, domain.core)
            domain = replace(domain, target=target)
        label = f"{name}, {'target' if contrast is None else f'softmax c={contrast:.0f}'}"
        expert = AutomatedExpert(domain)
        rng = np.random.default_rng(0)
        thetas = sigma * rng.standard_normal((draws, domain.policy.dim))
        log_prior = -0.5 * (thetas**2).sum(axis=1) / sigma**2
        for n in sizes:
            queries, ys, _ = answered(domain, n, np.random.default_rng(1))
            ll = _exact_log_lik(domain, expert, thetas, queries, ys, rng)
            top = np.argsort(ll + log_prior)[::-1][:5]
            rets = [evaluate_policy(domain, thetas[i], 4, np.random.default_rng(2)) for i in top]
            print(
                f"{label:<22}{n:>4}  {ll.max():>8.1f} {np.quantile(ll, 0.99):>8.1f}  "
                + " ".join(f"{r:7.1f}" for r in rets)
                + f"  ({load()})"
            )
            if name != "cartpole":
                continue
            for c in (4.0, 8.0, 16.0):
                theta = _along_target(domain, c)
                lp = -0.5 * float(theta @ theta) / sigma**2
                ll_c = _exact_log_lik(domain, expert, theta[None], queries, ys, rng)[0]
                ret = evaluate_policy(domain, theta, 4, np.random.default_rng(2))
                print(
                    f"{'':<26}  along the target's gains, c = {c:>2.0f}: log lik {ll_c:7.1f}, "
                    f"log prior {lp:6.1f}, return {ret:6.1f}"
                )
        queries, _, _ = answered(domain, 200, np.random.default_rng(3))
        gaps = [abs(np.subtract(*expert.dissimilarity(q, rng))) for q in queries]
        print(
            f"  {label}: expert {target_return(domain, 8, rng):.1f}, the prior's random "
            f"policies {random_policy_return(domain, 8, rng):.1f}; median |d_j - d_i| of 200 "
            f"Random queries {np.median(gaps):.1f} (sigma_r {expert.sigma_r:g})"
        )


def main() -> None:
    import sys

    import torch

    if sys.argv[1:] == ["information"]:
        information()
        return

    torch.set_num_threads(1)  # as in every cell (docs/decisions.md); the sampler uses one core
    ratio_at_50, quality = time_per_query()
    sampler_comparison()
    smc_against_default_at_50()
    modes()
    whitened_candidate()
    information()
    ok = all(r <= BAR_R_HAT and e >= BAR_ESS for _, r, e in quality)
    print(
        "default posterior at 10/50/100 queries: "
        + ", ".join(f"n={n} R-hat {r:.4f} ESS {e:.0f}" for n, r, e in quality)
        + f": {'meets' if ok else 'MISSES'} R-hat <= {BAR_R_HAT} and ESS >= {BAR_ESS:.0f}"
    )
    verdict = "meets" if ratio_at_50 <= BAR_RATIO else "MISSES"
    print(f"target: qbd/pairwise-gp ratio <= {BAR_RATIO:.0f} at 50 queries: {verdict} ({load()})")
    print(f"bench_preference: qbd/pairwise-gp seconds per query ratio at 50 = {ratio_at_50:.2f}")


if __name__ == "__main__":
    main()
