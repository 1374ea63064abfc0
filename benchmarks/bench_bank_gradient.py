"""Seconds per log-likelihood + gradient of the preference posterior, on real banks.

NUTS spends an update's whole time in :func:`bank_log_likelihood_and_gradient`
(thesis sec. 6.2.2; docs/decisions.md, "nutpie on a compiled bank gradient"). This times it
against the baseline of the same function in the same process: PyTensor's compiled
log-density and gradient of :func:`preference_model` (``model.compile_logp`` and
``compile_dlogp``, the graph PyMC's samplers would run), on banks of the chapter-6 domains
built as the learner builds them: n Random queries answered by the automated expert, a
16-trajectory bank per query from prior proposals (seed 0). Per domain and n: the
microseconds per call of each, their ratio (bar: the compiled loops ≥ 3× faster than the
graph), numpy's :func:`log_likelihood` (the value alone, no gradient) for scale, the bank
steps, the nanoseconds per bank step of the loops, and the largest
relative difference of the two gradients (a check that the comparison is of the same
function; the two log Φ differ by ~3e-9 relative).

Run: ``.venv/bin/python benchmarks/bench_bank_gradient.py`` (a few minutes, most of it the
graph's compile). Run it with nothing else heavy on the machine; every line prints the
load average.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from bayesrl.inference.preference import PreferencePosterior
from bayesrl.inference.preference_bank import build_bank
from bayesrl.inference.sampling import quiet_pymc
from bayesrl.models.preference import (
    bank_log_likelihood_and_gradient,
    log_likelihood,
    pack_bank,
    preference_model,
)
from bayesrl.policies.preference.domains import make_domain
from bench_preference import answered, load

CASES = (
    ("mountain-car", 50),
    ("mountain-car", 100),
    ("acrobot", 50),
    ("acrobot", 100),
    ("cartpole", 50),
)
BAR = 3.0


def per_call(fn: Callable[[], Any], seconds: float = 2.0) -> float:
    """Seconds per call of ``fn``: the best of three rounds of ~``seconds`` / 3 each."""
    fn()
    t0 = time.perf_counter()
    fn()
    once = max(time.perf_counter() - t0, 1e-7)
    reps = max(3, int(seconds / 3 / once))
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        for _ in range(reps):
            fn()
        best = min(best, (time.perf_counter() - t0) / reps)
    return best


def time_case(name: str, n: int) -> tuple[int, float, float, float, float]:
    """(bank steps, graph seconds, numpy seconds, loops seconds, largest relative gradient
    difference of loops and graph)."""
    domain = make_domain(name)
    rng = np.random.default_rng(0)
    queries, ys, _ = answered(domain, n, rng)
    probe = PreferencePosterior(domain.bank_spec, rng=np.random.default_rng(1))
    bank = build_bank(domain.bank_spec, queries, ys, probe.proposals(), rng)
    packed = pack_bank(bank, domain.policy)
    model = preference_model(bank, domain.policy)
    with quiet_pymc():
        logp = model.compile_logp()
        dlogp = model.compile_dlogp()
    theta = probe.samples[0]
    point = {"theta": theta}
    graph = per_call(lambda: (logp(point), dlogp(point)))
    numpy = per_call(lambda: log_likelihood(theta, bank, domain.policy))
    loops = per_call(lambda: bank_log_likelihood_and_gradient(theta, packed))
    prior_grad = -(theta - probe.prior_mu) / probe.prior_sigma**2
    ours = bank_log_likelihood_and_gradient(theta, packed)[1] + prior_grad
    ref = dlogp(point)
    diff = float(np.abs(ours - ref).max() / max(np.abs(ref).max(), 1e-300))
    return packed.phi.shape[0], graph, numpy, loops, diff


def main() -> None:
    print(
        f"{'domain':<14}{'n':>4}{'steps':>8}{'graph us':>10}{'numpy us':>10}{'loops us':>10}"
        f"{'ratio':>7}"
        f"{'ns/step':>9}{'grad diff':>11}  load"
    )
    ratios = []
    for name, n in CASES:
        steps, graph, numpy, loops, diff = time_case(name, n)
        ratio = graph / loops
        ratios.append(ratio)
        print(
            f"{name:<14}{n:>4}{steps:>8}{graph * 1e6:>10.0f}{numpy * 1e6:>10.0f}"
            f"{loops * 1e6:>10.0f}{ratio:>7.2f}"
            f"{loops / steps * 1e9:>9.1f}{diff:>11.1e}  {load()}",
            flush=True,
        )
    print(
        f"smallest ratio (graph / loops) {min(ratios):.2f} (bar {BAR:.0f}): "
        f"{'met' if min(ratios) >= BAR else 'not met'}"
    )


if __name__ == "__main__":
    main()
