"""EBC's ratio of normalising constants: the thesis's prior-draw estimate against the predictive.

EBC (sec. 6.3.2) scores a candidate query by H = Σ_y P(y|D) V_y, where V_y needs the ratio
P(D)/P(D ∪ d). The thesis estimates it from prior draws weighted by their likelihood
P(D | θ_p) (``ebc_ratio="prior"``, 128 draws); it is also exactly the reciprocal of the
posterior predictive P(y | D), which EBC already estimates from its posterior sample
(``ebc_ratio="predictive"``; :func:`~bayesrl.policies.preference.queries.expected_belief_change`).

Mountain car (K = 10), n Random queries answered by the automated expert (seed 0), n = 2, 5,
10, 20, 40; at each n the default posterior update, then 20 candidate queries drawn as
``ebc_query`` draws them (start states of P̂0, posterior policy pairs). The reference H_ref:
the predictive form over all 1000 posterior draws with 8 simulations per draw and
candidate. Printed per n:

- the effective number of 128 prior draws under the likelihood weights (what the thesis's
  ratio rests on) and of 20,000 prior draws;
- H from 20,000 prior draws and all 1000 posterior draws, 2 simulations each (the
  thesis's estimate with 150× its prior draws): its rank
  correlation with H_ref (the two are one quantity while the prior draws' ESS is large);
- over 20 replicates at the defaults (64 posterior draws, 2 simulations; the prior form
  with 128 fresh prior draws): each form's mean Spearman correlation with H_ref and the mean
  rank under H_ref of the candidate it picks (1 = H_ref's best of 20; a random pick
  averages 10.5).

The last line is the target: the predictive form's mean pick rank at n = 40 against the
prior form's (bar: below).

Run: ``.venv/bin/python benchmarks/bench_ebc_ratio.py`` (about 2 minutes at load 3-4).
"""

from __future__ import annotations

import time

import numpy as np
from scipy import special, stats

from bayesrl.inference.preference import PreferencePosterior
from bayesrl.inference.preference_bank import simulated_dissimilarity
from bayesrl.inference.sampling import quiet_pymc
from bayesrl.models.preference import response_probability
from bayesrl.policies.preference.domains import make_domain
from bayesrl.policies.preference.queries import (
    QuerySettings,
    _pair,
    expected_belief_change,
    paired_queries,
)
from bench_preference import answered, load

SIZES = (2, 5, 10, 20, 40)
REPLICATES = 20
BIG_PRIOR = 20_000


def ess(log_w: np.ndarray) -> float:
    log_w = log_w - special.logsumexp(log_w)
    return float(1.0 / np.exp(special.logsumexp(2 * log_w)))


def main() -> None:
    domain = make_domain("mountain-car", K=10)
    settings = QuerySettings()
    rng = np.random.default_rng(0)
    queries, ys, _ = answered(domain, max(SIZES), rng)
    posterior = PreferencePosterior(domain.bank_spec, settings=settings.sampler, rng=rng)
    sigma_r = settings.sigma_r

    def probs(thetas: np.ndarray, candidates: list, sims: int) -> np.ndarray:
        d_i, d_j = simulated_dissimilarity(domain.bank_spec, thetas, candidates, sims, rng)
        return np.asarray(response_probability(d_j - d_i, sigma_r))

    print(
        f"{'n':>3}{'ESS128':>8}{'ESS20k':>8}{'rho20k':>8}"
        f"{'rho prior':>11}{'rho pred':>10}{'rank prior':>12}{'rank pred':>11}  load"
    )
    ranks: dict[str, float] = {}
    for n in SIZES:
        t0 = time.perf_counter()
        with quiet_pymc():
            posterior.update(queries[:n], ys[:n])
        c = settings.n_candidates
        starts = domain.start_sampler(c, rng)
        theta_i, theta_j = _pair(posterior.samples, c, rng)
        candidates = paired_queries(domain, starts, theta_i, theta_j, rng)
        h_ref = expected_belief_change(probs(posterior.samples, candidates, 8))
        order = np.argsort(np.argsort(-h_ref)) + 1  # rank 1 = the reference's best
        big = posterior.prior_draws(BIG_PRIOR)
        big_ll = posterior.log_likelihood(big).sum(axis=1)
        small_ess = np.mean([ess(big_ll[k : k + 128]) for k in range(0, BIG_PRIOR, 128)])
        h_big = expected_belief_change(
            probs(posterior.samples, candidates, 2), probs(big, candidates, 2), big_ll
        )
        rho = {"prior": [], "predictive": []}
        rank = {"prior": [], "predictive": []}
        for _ in range(REPLICATES):
            s = posterior.samples[rng.choice(len(posterior.samples), settings.ebc_posterior)]
            s0 = posterior.prior_draws(settings.ebc_prior)
            p = probs(np.concatenate([s, s0]), candidates, settings.ebc_sims)
            ll = posterior.log_likelihood(s0).sum(axis=1)
            for form, h in (
                ("prior", expected_belief_change(p[: len(s)], p[len(s) :], ll)),
                ("predictive", expected_belief_change(p[: len(s)])),
            ):
                rho[form].append(stats.spearmanr(h, h_ref).statistic)
                rank[form].append(order[int(np.argmax(h))])
        ranks = {form: float(np.mean(v)) for form, v in rank.items()}
        print(
            f"{n:>3}{small_ess:>8.1f}{ess(big_ll):>8.1f}"
            f"{stats.spearmanr(h_big, h_ref).statistic:>8.2f}"
            f"{np.mean(rho['prior']):>11.2f}{np.mean(rho['predictive']):>10.2f}"
            f"{ranks['prior']:>12.1f}{ranks['predictive']:>11.1f}  {load()}"
            f"  ({time.perf_counter() - t0:.0f} s)"
        )
    verdict = "meets" if ranks["predictive"] < ranks["prior"] else "MISSES"
    print(
        f"target: mean pick rank at n={SIZES[-1]}: predictive {ranks['predictive']:.1f} "
        f"against prior {ranks['prior']:.1f} of {settings.n_candidates} (bar: below) -> {verdict}"
    )


if __name__ == "__main__":
    main()
