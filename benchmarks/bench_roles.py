"""Speed of the ch. 4 role prior: battle simulation and one BPS iteration.

1. Battle steps per second on map 1: ``evaluate`` of the expert over a batch of 200 battles,
   against the same 200 battles played one at a time (the baseline of the ratio, measured in
   the same run). A step is one decision epoch of one battle (50 game cycles).
2. One BPS iteration (alg. 6 lines 5–9: build the PyMC model of eq. 4.6, sample it with the
   compound step at the experiment's defaults — 100 tune + 100 draws, tree depth 4 — and
   select by eq. 4.11) on map 1 with 40 and 400 stored battles, played by 4 behaviour
   policies (θ = 0 and 0.3, 0.6, 1 × the expert's). The split is printed: model build and
   compilation, sampling, and the cost of one compiled logp + gradient evaluation (the unit
   NUTS pays per leapfrog step). Target: one iteration at 40 battles under 30 s on 2 cores.
3. The save of a BPS cell (``CellState.save`` of ``BayesianPolicySearch.state()``, what a
   roles cell writes after every inference) on map 4 with 100 and 400 stored battles of
   θ = 0: bytes and seconds to save and load, gzip-compressed (the default) against the
   plain pickle (the baseline, saved in the same run). Target: a 400-battle save under 5 MB.

Timings share the machine with whatever else runs; every line prints the load average.
The last line is the iteration time at 40 battles.

Run: ``.venv/bin/python benchmarks/bench_roles.py``.
"""

from __future__ import annotations

import os
import pickle
import tempfile
import time
from pathlib import Path

import numpy as np
import pymc as pm
import pytensor

from bayesrl.envs.battle import BattleCore, evaluate, expert_theta, play
from bayesrl.inference.role_prior import RoleExperience, fit_role_posterior, select_policy
from bayesrl.models.role_prior import build_role_prior
from bayesrl.policies.bps import BPSSettings


def load() -> str:
    one, five, fifteen = os.getloadavg()
    return f"load {one:.2f} {five:.2f} {fifteen:.2f}"


def simulation_speed(n: int = 200) -> None:
    core = BattleCore(1)
    theta = expert_theta(core)
    start = time.perf_counter()
    batched = evaluate(core, theta, n, np.random.default_rng(0))
    t_batch = time.perf_counter() - start
    start = time.perf_counter()
    single = [evaluate(core, theta, 1, np.random.default_rng(i)) for i in range(n)]
    t_single = time.perf_counter() - start
    steps_batch = int(batched.lengths.sum())
    steps_single = int(sum(int(s.lengths.sum()) for s in single))
    rate_b, rate_s = steps_batch / t_batch, steps_single / t_single
    print(
        f"battle map 1, {n} battles: batched {rate_b:,.0f} steps/s ({t_batch:.2f} s), "
        f"one at a time {rate_s:,.0f} steps/s ({t_single:.2f} s), ratio {rate_b / rate_s:.1f} "
        f"[{load()}]"
    )


def stored(core: BattleCore, n: int, rng: np.random.Generator) -> RoleExperience:
    expert = expert_theta(core)
    experience = RoleExperience(core.unit_features(), core.return_bounds())
    for scale in (0.0, 0.3, 0.6, 1.0):
        theta = scale * expert
        experience.add(play(core, theta, n // 4, rng), theta)
    return experience


def iteration_time(n: int, settings: BPSSettings) -> float:
    core = BattleCore(1)
    experience = stored(core, n, np.random.default_rng(n))
    data = experience.data()
    start = time.perf_counter()
    model = build_role_prior(data, max_roles=core.n_friendly, sigma=settings.sigma)
    logp = model.logp()
    theta = model.rvs_to_values[model["theta"]]
    logp_dlogp = model.compile_fn([logp, pytensor.grad(logp, theta)], point_fn=True)
    compiled = time.perf_counter() - start
    point = model.initial_point()
    point["assignment"] = np.arange(core.n_friendly)
    logp_dlogp(point)
    reps = 50
    start = time.perf_counter()
    for _ in range(reps):
        logp_dlogp(point)
    per_eval = (time.perf_counter() - start) / reps
    start = time.perf_counter()
    model = build_role_prior(data, max_roles=core.n_friendly, sigma=settings.sigma)
    idata = fit_role_posterior(
        model,
        draws=settings.draws,
        tune=settings.tune,
        seed=1,
        initvals={"assignment": np.arange(core.n_friendly)},
        max_treedepth=settings.max_treedepth,
    )
    policy = select_policy(idata)
    total = time.perf_counter() - start
    steps = int(idata.sample_stats["n_steps"].sum()) if "n_steps" in idata.sample_stats else 0
    print(
        f"BPS iteration map 1, {n} stored battles ({len(data.actions)} decisions): "
        f"{total:.1f} s (first compile of logp+grad alone {compiled:.1f} s; "
        f"logp+grad {per_eval * 1e3:.2f} ms x {steps} leapfrog steps = "
        f"{per_eval * steps:.1f} s), selected log U {policy.log_expected_return:.2f} [{load()}]"
    )
    return total


def save_size(battles: tuple[int, ...] = (100, 400)) -> None:
    from bayesrl.experiments.base import CellState
    from bayesrl.policies.bps import BayesianPolicySearch

    search = BayesianPolicySearch(BattleCore(4), seed=0)
    with tempfile.TemporaryDirectory() as tmp:
        plain, saved = Path(tmp) / "plain.pkl", Path(tmp) / "cell.pkl"
        for n in battles:
            search.act(n - search.experience.n_episodes)
            t0 = time.perf_counter()
            plain.write_bytes(pickle.dumps(search.state(), protocol=pickle.HIGHEST_PROTOCOL))
            plain_seconds = time.perf_counter() - t0
            t0 = time.perf_counter()
            CellState(saved, {"battles": n}).save(search.state())
            save_seconds = time.perf_counter() - t0
            t0 = time.perf_counter()
            loaded = CellState(saved, {"battles": n}).load()
            load_seconds = time.perf_counter() - t0
            assert loaded is not None and loaded["experience"].n_episodes == n
            size, baseline = saved.stat().st_size, plain.stat().st_size
            print(
                f"BPS save map 4, {n} battles: {size / 1e6:.2f} MB in {save_seconds:.2f} s, "
                f"loaded in {load_seconds:.2f} s; plain pickle {baseline / 1e6:.2f} MB in "
                f"{plain_seconds:.2f} s: {baseline / size:.1f}x smaller [{load()}]"
            )


def main() -> None:
    print(f"bench_roles [{load()}], pymc {pm.__version__}")
    save_size()
    simulation_speed()
    settings = BPSSettings()
    iteration_time(400, settings)
    seconds = iteration_time(40, settings)
    print(f"bench_roles: iteration seconds at 40 episodes = {seconds:.1f}")


if __name__ == "__main__":
    main()
