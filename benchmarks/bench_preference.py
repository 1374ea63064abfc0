"""Seconds per preference query (posterior update + selection) and the sampler comparison.

Part 1 — time per query on mountain car (K = 10, the thesis's domain of the biggest EBC win)
at n = 10, 50 and 100 answered queries. The data are n Random queries answered by the
automated expert (seed 0). One query of a strategy is its selection (``random_query``,
``qbd_query``, ``ebc_query`` with the default :class:`QuerySettings`: EBC scores 20
candidates over 64 posterior and 128 prior draws) plus the posterior update with the new
answer (the default :class:`SamplerSettings`: SMC, 2 chains × 150 particles, a 16-trajectory
bank per query; SMC compiles inside every update, which is timed). The update is the same
computation whatever chose the query, so it is timed once per n and added to each strategy's
selection time. One untimed update precedes the table (for NUTS it holds the one-off
compile); each selection is timed once after a warm-up call. Target: a QBD query under
10 s at n = 50.

Part 2 — the sampler choice of :mod:`bayesrl.inference.preference`: on mountain car with 5
Random queries, the posterior from the same bank by NUTS, Slice and SMC against the
sampler-free reference (importance sampling from 20,000 prior draws with 8 fresh
simulations per draw and query): wall time, the largest |mean − reference mean| in
reference sd, the range of sd / reference sd, R-hat and bulk ESS.

The last line is the QBD target cell.

Run: ``.venv/bin/python benchmarks/bench_preference.py``.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from bayesrl.inference.preference import PreferencePosterior, SamplerSettings
from bayesrl.inference.preference_reference import compare_with_reference, reference_posterior
from bayesrl.policies.preference.domains import make_domain
from bayesrl.policies.preference.expert import AutomatedExpert
from bayesrl.policies.preference.queries import QuerySettings, ebc_query, qbd_query, random_query

SIZES = (10, 50, 100)
STRATEGIES = {"random": random_query, "qbd": qbd_query, "ebc": ebc_query}
TARGET = 10.0


def answered(domain, posterior, n: int, rng: np.random.Generator) -> tuple[list, list]:
    expert = AutomatedExpert(domain)
    queries, ys = [], []
    for _ in range(n):
        q, _ = random_query(domain, posterior, QuerySettings(), rng)
        queries.append(q)
        ys.append(expert.answer(q, rng))
    return queries, ys


def time_per_query() -> float:
    domain = make_domain("mountain-car")
    settings = QuerySettings()
    rng = np.random.default_rng(0)
    posterior = PreferencePosterior(domain.bank_spec, settings=settings.sampler, rng=rng)
    queries, ys = answered(domain, posterior, max(SIZES) + 1, rng)
    start = time.perf_counter()
    posterior.update(queries[:2], np.array(ys[:2]))
    print(f"first update (untimed in the table): {time.perf_counter() - start:.1f} s")
    print(
        f"{'n':>5}{'update s':>10}{'R-hat':>7}{'ESS':>6}"
        + "".join(f"{s + ' s':>12}" for s in STRATEGIES)
    )
    qbd_at_50 = float("nan")
    for n in SIZES:
        posterior.update(queries[:n], np.array(ys[:n]))
        selects = {}
        for name, select in STRATEGIES.items():
            select(domain, posterior, settings, rng)  # warm-up
            t0 = time.perf_counter()
            select(domain, posterior, settings, rng)
            selects[name] = time.perf_counter() - t0
        t0 = time.perf_counter()
        diag = posterior.update(queries[: n + 1], np.array(ys[: n + 1]))
        update = time.perf_counter() - t0
        totals = {name: update + s for name, s in selects.items()}
        print(
            f"{n:>5}{update:>10.2f}{diag.r_hat_max:>7.2f}{diag.ess_bulk_min:>6.0f}"
            + "".join(f"{totals[s]:>12.2f}" for s in STRATEGIES)
            + "   (selection only: "
            + ", ".join(f"{s} {selects[s]:.3f}" for s in STRATEGIES)
            + f"; ebc/qbd selection x{selects['ebc'] / selects['qbd']:.0f})"
        )
        if n == 50:
            qbd_at_50 = totals["qbd"]
    return qbd_at_50


def sampler_comparison() -> None:
    domain = make_domain("mountain-car")
    rng = np.random.default_rng(1)
    probe = PreferencePosterior(domain.bank_spec, rng=rng)
    queries, ys = answered(domain, probe, 5, rng)
    t0 = time.perf_counter()
    reference = reference_posterior(
        domain.bank_spec, queries, np.array(ys), 20_000, 8, np.random.default_rng(2)
    )
    print(
        f"\nreference: IS from 20000 prior draws, ESS {reference.ess:.0f}, "
        f"{time.perf_counter() - t0:.1f} s"
    )
    print(f"{'sampler':<8}{'seconds':>9}{'max|z|':>8}{'sd ratio':>14}{'R-hat':>7}{'ESS':>6}")
    for sampler in ("nuts", "slice", "smc"):
        settings = replace(
            SamplerSettings(), sampler=sampler, draws=300 if sampler == "smc" else 150
        )
        posterior = PreferencePosterior(
            domain.bank_spec, settings=settings, rng=np.random.default_rng(3)
        )
        posterior.update(queries[:1], np.array(ys[:1]))  # compile (nuts, slice) outside timing
        posterior.update(queries, np.array(ys))
        diag = posterior.history[-1]
        cmp = compare_with_reference(posterior.samples, reference)
        print(
            f"{sampler:<8}{diag.seconds:>9.2f}{cmp['max_abs_mean_z']:>8.2f}"
            f"{cmp['sd_ratio_min']:>7.2f}-{cmp['sd_ratio_max']:<6.2f}{diag.r_hat_max:>7.2f}"
            f"{diag.ess_bulk_min:>6.0f}"
        )


def main() -> None:
    qbd_at_50 = time_per_query()
    sampler_comparison()
    verdict = "meets" if qbd_at_50 < TARGET else "MISSES"
    print(f"target: qbd query under {TARGET:.0f} s at 50 queries: {verdict}")
    print(f"bench_preference: qbd seconds per query at 50 = {qbd_at_50:.2f}")


if __name__ == "__main__":
    main()
