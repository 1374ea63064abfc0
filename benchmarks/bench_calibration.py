"""Simulation-based calibration (Talts et al. 2018) of the mixture and preference posteriors.

Part 1 — the MDP class mixture of ch. 3 through ``MixtureFitter.fit`` at its defaults
(marginal NUTS, α integrated out, 2 chains x 300 draws after 200 tuning iterations,
truncation 10): each simulation draws α, sticks, class parameters and assignments from the
model's prior and ``--tasks`` task estimates in ``--dim`` dimensions (G0 =
``ClassPrior.from_niw(dim, 0, κ = 0.2, ψ = 1, ν = D + 3)``, α ~ Gamma(1, 1)), refits, and ranks
the label-invariant quantities: α, the number of occupied classes, the co-assignment of every
task pair, each task's class mean and log-variance.

Part 2 — the preference posterior of ch. 6 on mountain car (K = 10, 16 policy parameters)
at the default :class:`SamplerSettings` (nutpie NUTS, 2 chains x 500 draws after 300, a
16-trajectory bank per query): θ* from the prior N(0, 2I), ``--queries`` Random queries
(a start of P̂0 and two prior policies) answered by the automated expert with target π_θ*
(``--expert-sims`` target trajectories per answer), one posterior update on all of them (its
bank drawn from the prior) or, with ``--sequential``, an update after every answer as the
learner does. Ranks of every coordinate of θ.

Per quantity: the χ² (``--bins`` bins) and KS p-values of the rank uniformity test,
Bonferroni-corrected over the quantity's components, for the sampler as it is and for the
same draws shifted by one posterior sd (the negative control); the number of simulations,
wall time and load average. Rank histograms (pooled over components, with the 99% band of
the bin counts of independent uniform ranks) are saved under ``--out`` (one PNG per model),
with the truths and thinned draws (one ``.npz`` per model) for further analysis.

Run: ``.venv/bin/python benchmarks/bench_calibration.py`` (``--quick`` for a smoke run).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import time
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from scipy import stats

from bayesrl.inference.calibration import (
    Simulations,
    mixture_fitter,
    mixture_simulator,
    preference_fitter,
    preference_simulator,
    rank_bins,
    shifted,
    simulation_based_calibration,
    uniformity,
)
from bayesrl.inference.mdp_mixture import MixtureFitter
from bayesrl.inference.preference import SamplerSettings
from bayesrl.models.mdp_mixture import ClassPrior
from bayesrl.models.policy import parametric_controller
from bayesrl.models.preference import PRIOR_SIGMA, TrajectoryPreferenceQuery
from bayesrl.policies.preference.domains import make_domain
from bayesrl.policies.preference.expert import AutomatedExpert
from bayesrl.policies.preference.queries import paired_queries

CONTINUOUS = {"alpha", "task_mean", "task_log_var", "theta"}


def load() -> str:
    return "load " + "/".join(f"{x:.1f}" for x in os.getloadavg())


def progress(model: str) -> Any:
    start = time.perf_counter()

    def tick(done: int) -> None:
        if done % 10 == 0:
            print(
                f"  {model}: {done} done, {time.perf_counter() - start:.0f} s, {load()}", flush=True
            )

    return tick


def report(model: str, sims: Simulations, bins: int, out: Path) -> None:
    """Print the p-values of every quantity (sampler as is, and shifted by 1 sd); save PNG."""
    ranks = sims.ranks()
    names = list(ranks)
    bad = shifted(sims, [n for n in names if n in CONTINUOUS], 1.0).ranks()
    L = sims.n_draws
    print(
        f"{model}: {sims.n_sims} simulations, L = {L} draws, {bins} bins, "
        f"{sims.seconds:.0f} s wall, {load()}"
    )
    print(f"  {'quantity':<18}{'m':>4}{'chi2 p':>10}{'KS p':>10}   shifted 1 sd: chi2 p, KS p")
    for name in names:
        u = uniformity(ranks[name], L, bins)
        line = f"  {name:<18}{ranks[name].shape[1]:>4}{u.chi2_p_min:>10.3g}{u.ks_p_min:>10.3g}"
        if name in CONTINUOUS:
            s = uniformity(bad[name], L, bins)
            line += f"   {s.chi2_p_min:.3g}, {s.ks_p_min:.3g}"
        print(line)
    fig, axes = plt.subplots(len(names), 2, figsize=(8, 2.2 * len(names)), squeeze=False)
    group = rank_bins(L, bins)
    for row, name in enumerate(names):
        for col, (label, r) in enumerate((("as sampled", ranks), ("shifted by 1 sd", bad))):
            ax = axes[row, col]
            if col == 1 and name not in CONTINUOUS:
                ax.axis("off")
                continue
            counts = np.bincount(group[r[name].reshape(-1)], minlength=bins)
            n = r[name].size
            p = np.bincount(group, minlength=bins) / (L + 1)
            lo, hi = stats.binom.ppf(0.005, n, p), stats.binom.ppf(0.995, n, p)
            ax.fill_between(
                np.arange(bins + 1) - 0.5,
                np.append(lo, lo[-1]),
                np.append(hi, hi[-1]),
                step="post",
                color="0.85",
            )
            ax.bar(np.arange(bins), counts, width=0.9, color="C0" if col == 0 else "C3")
            ax.axhline(n * p.mean(), color="0.4", lw=0.8)
            ax.set_title(f"{name} ({label})", fontsize=9)
            ax.set_xticks([0, bins - 1], ["rank 0", f"rank {L}"])
    fig.suptitle(f"SBC rank histograms: {model} ({sims.n_sims} simulations)")
    fig.tight_layout()
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"sbc_{model}.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    arrays = {f"truth_{k}": v for k, v in sims.truths.items()}
    arrays.update({f"draws_{k}": v for k, v in sims.draws.items()})
    np.savez_compressed(out / f"sbc_{model}.npz", **arrays)
    print(f"  histograms: {path} (truths and thinned draws: {path.with_suffix('.npz')})")


def mixture(args: argparse.Namespace) -> Simulations:
    prior = ClassPrior.from_niw(args.dim, mean_loc=0.0, kappa=0.2, iw_scale=1.0, iw_dof=3.0)
    fitter = MixtureFitter(prior)
    if args.quick:
        fitter = MixtureFitter(prior, draws=60, tune=60)
    return simulation_based_calibration(
        mixture_simulator(prior, args.tasks, fitter.truncation),
        mixture_fitter(fitter),
        args.mixture_sims,
        args.draws,
        seed=args.seed,
        progress=progress("mixture"),
    )


def preference(args: argparse.Namespace) -> Simulations:
    domain = make_domain("mountain-car")
    dim = domain.policy.dim

    def make_query(rng: np.random.Generator) -> TrajectoryPreferenceQuery:
        theta = PRIOR_SIGMA * rng.standard_normal((2, dim))
        return paired_queries(domain, domain.start_sampler(1, rng), theta[:1], theta[1:], rng)[0]

    def answer(theta: Any, query: TrajectoryPreferenceQuery, rng: np.random.Generator) -> int:
        target = parametric_controller(domain.policy, theta, domain.core)
        expert = AutomatedExpert(
            dataclasses.replace(domain, target=target), n_sims=args.expert_sims
        )
        return expert.answer(query, rng)

    settings = SamplerSettings(draws=60, tune=60) if args.quick else SamplerSettings()
    return simulation_based_calibration(
        preference_simulator(dim, make_query, answer, args.queries),
        preference_fitter(domain.bank_spec, settings, sequential=args.sequential),
        args.preference_sims,
        args.draws,
        seed=args.seed,
        progress=progress("preference"),
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=Path("benchmarks/out/calibration"))
    parser.add_argument("--mixture-sims", type=int, default=100)
    parser.add_argument("--preference-sims", type=int, default=100)
    parser.add_argument("--draws", type=int, default=99, help="L, thinned draws per fit")
    parser.add_argument("--bins", type=int, default=10)
    parser.add_argument("--tasks", type=int, default=6)
    parser.add_argument("--dim", type=int, default=2)
    parser.add_argument("--queries", type=int, default=10)
    parser.add_argument("--expert-sims", type=int, default=64)
    parser.add_argument("--sequential", action="store_true")
    parser.add_argument("--only", choices=("mixture", "preference"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quick", action="store_true", help="smoke run: 4 sims, short chains")
    args = parser.parse_args()
    if args.quick:
        args.mixture_sims = args.preference_sims = 4
        args.draws, args.bins = 19, 5
    for name in ("pymc", "pytensor"):
        logging.getLogger(name).setLevel(logging.ERROR)
    start = time.perf_counter()
    print(f"bench_calibration: start, {load()}")
    if args.only in (None, "mixture"):
        print(f"mixture: {args.tasks} tasks, D = {args.dim}, MixtureFitter defaults")
        report("mixture", mixture(args), args.bins, args.out)
    if args.only in (None, "preference"):
        how = "an update per answer" if args.sequential else "one update"
        print(
            f"preference: mountain car, {args.queries} queries, expert {args.expert_sims} "
            f"sims, {how}, SamplerSettings defaults"
        )
        report("preference", preference(args), args.bins, args.out)
    print(f"bench_calibration: total {time.perf_counter() - start:.0f} s wall, {load()}")


if __name__ == "__main__":
    main()
