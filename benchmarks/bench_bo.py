"""Wall time of one Bayesian-optimisation iteration (refit + acquisition) for SE, BBK and MBOA.

One iteration is assembled exactly as in :func:`bayesrl.policies.bo.bayesian_optimisation`
with the default :class:`~bayesrl.policies.bo.BOSettings` (ρ = 1, α by marginal likelihood,
N = 10 model roll-outs, "poor" model features, BOSettings' acquisition (log expected improvement, or
analytic EI if the default says "ei"; the "max acq" column is its value), optimiser "auto": L-BFGS-B
through BoTorch's ``optimize_acqf`` for SE and BBK, CMA-ES for MBOA): build the kernel (and
for MBOA refit the linear domain models and build the model-based mean), fit the return GP
with ``fit_return_gp``, and maximise the acquisition with ``maximize_acquisition``.
The timed span is that refit plus the acquisition optimisation; making the roll-outs and the
behaviour kernel's trajectory bank (which the BO loop grows incrementally) is not timed, nor
are the divergences among the first n − 1 policies, which the loop's bank keeps from its
previous iteration (``loop_bank``).

Data: n = 25, 100, 300 policies θ ~ U[−1, 1]^d (seed 0), each evaluated by ONE episode of at
most HORIZON = 100 steps (400, the task's cap, on mountain car; the MBOA model roll-outs use
the same horizon), on d = 12 (planar arm), d = 16 (mountain car) and d = 100 (bicycle). The
short horizon keeps data generation and the behaviour kernel (cost ∝ n·T per candidate)
quick; the header prints the spread of the generated returns. Within 100 steps no random
mountain-car policy reaches the goal and every return would be −100, a degenerate GP.

Timing: ``time.perf_counter``; each method first runs one untimed warm-up iteration; a
cell is timed once, and when that took under REPEAT_BELOW seconds twice more, reporting the
median. A cell whose time, extrapolated linearly in n from the previous n of its row,
would exceed CELL_BUDGET seconds is printed as "skipped (reason)", except the two target
cells, which are always measured.

The behaviour kernel runs at its defaults in the table (``BOSettings.bbk_states``, "pooled");
the target cell is also timed with the importance-sampled own-state kernel, the previous
default, with the thesis's "log-ratio" KL estimator, whose kinks at every evaluated policy
make L-BFGS-B crawl, and with "rao-blackwell" (docs/decisions.md). The "evals" column
counts acquisition calls (batches of starts).

Targets: BBK at n = 100, d = 16 within 3x the SE iteration on the same data (the ratio of
the last line: BBK and SE timed alternately, RATIO_REPEATS times each, median over median);
MBOA at n = 100, d = 100 under 10 s;
``optimize_acqf`` (L-BFGS-B) at least 5x faster than DIRECT (scipy) on the same SE model
(n = 100, d = 12) at an equal or better acquisition value. DIRECT is given 2000, 4000, 8000
and 16000 evaluations in turn; the speed-up is its time at the first budget whose value is
within 1e-4 of L-BFGS-B's (log EI; an EI ratio ≥ 0.9999), over L-BFGS-B's time. The last line
is the BBK / SE ratio at the default settings; the lines before it give the BBK cell with
L-BFGS-B capped at CAPPED_MAXITER iterations (time saved, acquisition value lost), the BBK
cell's acquisition value over OPTIMISER_SEEDS optimiser seeds (the default's spread), and the
load average.

Run: ``.venv/bin/python benchmarks/bench_bo.py``.
"""

from __future__ import annotations

import os
import statistics
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch
from botorch.acquisition import ExpectedImprovement, LogExpectedImprovement
from botorch.exceptions.warnings import NumericsWarning
from gpytorch.kernels import Kernel, ScaleKernel
from gpytorch.means import Mean

from bayesrl.envs import make_core
from bayesrl.envs.core import BatchedCore
from bayesrl.envs.rollout import Trajectories, rollout
from bayesrl.inference.acquisition import AcquisitionSettings, maximize_acquisition
from bayesrl.inference.linear_dynamics import fit_linear_dynamics, model_returns
from bayesrl.inference.return_gp import fit_return_gp
from bayesrl.models.divergence import one_sided_divergences
from bayesrl.models.policy import Policy, policy_for
from bayesrl.models.return_gp import (
    ModelBasedMean,
    return_gp,
    squared_exponential_kernel,
)
from bayesrl.models.trajectory_bank import TrajectoryBank
from bayesrl.policies.bo import BOSettings, behaviour_kernel_for

HORIZON = 100
#: Mountain car runs to its 400-step cap: within 100 steps no random policy reaches the goal,
#: every return is −100, and the GP (and the BBK target cell) would be degenerate.
HORIZONS = {"bayesrl/MountainCar-v0": 400}
EPISODES_PER_POLICY = 1
SIZES = (25, 100, 300)
DOMAINS = {12: "bayesrl/PlanarArm-v0", 16: "bayesrl/MountainCar-v0", 100: "bayesrl/Bicycle-v0"}
METHODS = ("se", "bbk", "mboa")
TARGET_CELLS = {("bbk", 100, 16): 3.0, ("mboa", 100, 100): 10.0}
CELL_BUDGET = 45.0
REPEAT_BELOW = 2.0
DATA_SEED = 0
#: DIRECT's evaluation budgets, tried in turn until it reaches L-BFGS-B's acquisition value.
DIRECT_BUDGETS = (2000, 4000, 8000, 16000)
#: "Equal" acquisition values: within 1e-4 (log EI: an EI ratio ≥ 0.9999; EI: relative).
EQUAL_TOLERANCE = 1e-4
ITERATION_SEED = 1
#: L-BFGS-B iteration caps also measured on the BBK target cell (AcquisitionSettings.lbfgs_maxiter).
CAPPED_MAXITER = (200, 50)
#: Alternating BBK / SE timings of the target cell behind the ratio of the last line.
RATIO_REPEATS = 3
#: Optimiser seeds of the BBK target cell (spread of the acquisition value it reaches).
OPTIMISER_SEEDS = 5
SETTINGS = BOSettings()
ACQUISITION = LogExpectedImprovement if SETTINGS.acquisition == "logei" else ExpectedImprovement

#: One intra-op thread, as the experiment runner gives every cell: the tensors of one BO
#: iteration are small, and with two threads on a machine whose cores are busy the behaviour
#: kernel's backward pass was measured 100x slower (thread oversubscription).
torch.set_num_threads(1)

warnings.filterwarnings("ignore", category=NumericsWarning)  # if BOSettings asks for legacy EI


@dataclass(frozen=True)
class Data:
    """n evaluated policies of one domain, as the BO loop holds them after n evaluations."""

    core: BatchedCore
    horizon: int
    policy: Policy
    trajectories: Trajectories
    bank: TrajectoryBank
    train_x: torch.Tensor
    train_y: torch.Tensor


@dataclass(frozen=True)
class Timing:
    fit: float
    acquisition: float
    value: float
    evaluations: int = 0

    @property
    def total(self) -> float:
        return self.fit + self.acquisition


def make_data(env_id: str, n: int, seed: int = DATA_SEED, **core_kwargs: Any) -> Data:
    core = make_core(env_id, **core_kwargs)
    policy = policy_for(core)
    rng = np.random.default_rng(seed)
    thetas = rng.uniform(-1.0, 1.0, size=(n, policy.dim))
    horizon = HORIZONS.get(env_id, HORIZON)
    trajectories = rollout(core, policy, thetas, EPISODES_PER_POLICY, rng, horizon)
    values = trajectories.mean_returns()
    return Data(
        core=core,
        horizon=horizon,
        policy=policy,
        trajectories=trajectories,
        bank=TrajectoryBank.from_trajectories(trajectories, core.features),
        train_x=torch.as_tensor(thetas, dtype=torch.float64),
        train_y=torch.as_tensor(values, dtype=torch.float64)[:, None],
    )


def loop_bank(data: Data, settings: BOSettings) -> TrajectoryBank:
    """The bank as the BO loop holds it when it refits after its n-th evaluation.

    The loop appends each evaluated policy to one bank, which keeps the behaviour kernel's
    divergences between the policies it already held (``one_sided_divergences``): here the
    first n − 1 policies' divergences are estimated untimed, then the n-th policy is
    appended in place as ``TrajectoryBank.append`` does, so the timed refit estimates only
    the new row and column, as in the loop.
    """
    full = data.bank
    if full.n_policies < 2:
        return full
    bank = full.policies(0, full.n_policies - 1)
    one_sided_divergences(data.policy, bank, estimator=settings.bbk_divergence)
    for name in ("features", "actions", "mask", "owner", "theta", "log_likelihood"):
        setattr(bank, name, getattr(full, name))
    return bank


class _Counted(ACQUISITION):  # type: ignore[misc,valid-type]
    """The acquisition function, counting its calls (one per batch of L-BFGS-B starts)."""

    calls = 0

    def forward(self, X: torch.Tensor) -> torch.Tensor:
        self.calls += 1
        return super().forward(X)


def bo_iteration(
    data: Data,
    method: str,
    acq_settings: AcquisitionSettings = SETTINGS.acq,
    seed: int = ITERATION_SEED,
    settings: BOSettings = SETTINGS,
) -> Timing:
    """One BO iteration as in ``bayesian_optimisation``: refit, then maximise EI (timed)."""
    rng = np.random.default_rng(seed)
    dim = data.policy.dim
    bank = loop_bank(data, settings) if method == "bbk" else data.bank
    start = time.perf_counter()
    kernel: Kernel
    mean: Mean | None = None
    if method == "bbk":
        kernel = ScaleKernel(behaviour_kernel_for(data.policy, bank, settings))
    else:
        kernel = squared_exponential_kernel(dim, SETTINGS.rho)
    if method == "mboa":
        dynamics = fit_linear_dynamics(
            [data.trajectories],
            data.core,
            SETTINGS.model_features,
            env_action=data.policy.env_action,
        )
        model_seed = int(rng.integers(2**31 - 1))

        def simulated(batch: np.ndarray) -> np.ndarray:
            return model_returns(
                dynamics,
                data.core,
                data.policy,
                batch,
                SETTINGS.rollouts,
                data.horizon,
                model_seed,
            )

        mean = ModelBasedMean(simulated)
    model = fit_return_gp(return_gp(data.train_x, data.train_y, kernel, mean))
    fitted = time.perf_counter()
    acq = _Counted(model, best_f=float(data.train_y.max()))
    _, value = maximize_acquisition(acq, dim, acq_settings, rng, differentiable=method != "mboa")
    return Timing(fitted - start, time.perf_counter() - fitted, value, acq.calls)


def reached(value: float, target: float) -> bool:
    """Whether ``value`` equals or beats ``target`` within :data:`EQUAL_TOLERANCE`."""
    if SETTINGS.acquisition == "logei":
        return value >= target - EQUAL_TOLERANCE
    return value >= target * (1 - EQUAL_TOLERANCE)


def timed(run: Callable[[], Timing]) -> Timing:
    """One timing, or the median (by total) of three when the first is quick."""
    first = run()
    if first.total >= REPEAT_BELOW:
        return first
    runs = sorted([first, run(), run()], key=lambda t: t.total)
    return runs[1]


def main() -> None:
    print(
        f"bench_bo: one BO iteration (refit + EI maximisation), {EPISODES_PER_POLICY} episode "
        f"per policy, horizon {HORIZON} steps ({HORIZONS}), θ ~ U[-1, 1]^d (seed {DATA_SEED}); "
        f"acquisition '{SETTINGS.acquisition}', optimiser 'auto' (lbfgs for se/bbk, cma-es "
        f"for mboa), rho={SETTINGS.rho}, alpha={SETTINGS.alpha} ({SETTINGS.alpha_mode}), "
        f"{SETTINGS.rollouts} model roll-outs; torch threads {torch.get_num_threads()}; "
        f"bbk_states {SETTINGS.bbk_states}; load average "
        + ", ".join(f"{x:.2f}" for x in os.getloadavg())
    )
    data = {(d, n): make_data(env_id, n) for d, env_id in DOMAINS.items() for n in SIZES}
    for d, env_id in DOMAINS.items():
        y = data[(d, max(SIZES))].train_y.squeeze(-1).numpy()
        print(
            f"  d={d:<3} {env_id:<24} returns of the {len(y)} policies: min {y.min():.2f}, "
            f"max {y.max():.2f}, std {y.std():.2f}, {len(np.unique(y))} distinct"
        )
    for method in METHODS:  # untimed warm-up of every code path
        bo_iteration(data[(16, min(SIZES))], method)

    print(
        f"{'kernel':<7}{'d':>5}{'n':>6}{'fit s':>10}{'acq s':>10}{'total s':>10}{'max acq':>12}"
        f"{'evals':>7}"
    )
    results: dict[tuple[str, int, int], Timing] = {}
    for method in METHODS:
        for d in DOMAINS:
            previous: tuple[int, float] | None = None
            for n in SIZES:
                cell = (method, n, d)
                head = f"{method:<7}{d:>5}{n:>6}"
                predicted = None if previous is None else previous[1] * n / previous[0]
                if cell not in TARGET_CELLS and predicted is not None and predicted > CELL_BUDGET:
                    print(
                        f"{head}  skipped (predicted {predicted:.0f} s from n={previous[0]} "
                        f"> budget {CELL_BUDGET:.0f} s)"
                    )
                    previous = (n, predicted)
                    continue
                timing = timed(lambda data=data[(d, n)], method=method: bo_iteration(data, method))
                results[cell] = timing
                previous = (n, timing.total)
                print(
                    f"{head}{timing.fit:>10.2f}{timing.acquisition:>10.2f}"
                    f"{timing.total:>10.2f}{timing.value:>12.4g}{timing.evaluations:>7}"
                )

    # optimize_acqf (L-BFGS-B) against DIRECT on the same fitted SE model: DIRECT gets
    # doubling budgets until it reaches L-BFGS-B's value (time to an equal value).
    compare = data[(12, 100)]
    model = fit_return_gp(
        return_gp(compare.train_x, compare.train_y, squared_exponential_kernel(12, SETTINGS.rho))
    )
    acq = ACQUISITION(model, best_f=float(compare.train_y.max()))
    lbfgs = replace(SETTINGS.acq, optimizer="lbfgs")
    maximize_acquisition(acq, 12, lbfgs, np.random.default_rng(ITERATION_SEED))
    times, values = [], []
    for _ in range(3):
        start = time.perf_counter()
        _, value = maximize_acquisition(acq, 12, lbfgs, np.random.default_rng(ITERATION_SEED))
        times.append(time.perf_counter() - start)
        values.append(value)
    lbfgs_time, lbfgs_value = statistics.median(times), values[0]
    print(f"SE n=100 d=12 EI maximisation, lbfgs: {lbfgs_time:.3f} s, value {lbfgs_value:.6g}")
    equal_time = None
    for budget in DIRECT_BUDGETS:
        settings = replace(SETTINGS.acq, optimizer="direct", direct_evaluations=budget)
        start = time.perf_counter()
        _, value = maximize_acquisition(acq, 12, settings, np.random.default_rng(ITERATION_SEED))
        seconds = time.perf_counter() - start
        print(
            f"SE n=100 d=12 EI maximisation, direct {budget:>6} evaluations: {seconds:.3f} s, "
            f"value {value:.6g}"
        )
        if reached(value, lbfgs_value):
            equal_time = seconds
            break
    if equal_time is None:
        print(
            f"lbfgs vs direct: DIRECT did not reach L-BFGS-B's value within "
            f"{DIRECT_BUDGETS[-1]} evaluations; speed-up > {seconds / lbfgs_time:.1f} (target >= 5)"
        )
    else:
        print(
            f"lbfgs vs direct: speed-up at an equal value = {equal_time / lbfgs_time:.1f} "
            f"(target >= 5)"
        )
    # The BBK target cell with L-BFGS-B capped (BoTorch's default is 2000 iterations): the
    # time it saves and the acquisition value it gives up.
    bbk = results[("bbk", 100, 16)]
    for maxiter in CAPPED_MAXITER:
        capped = replace(SETTINGS.acq, lbfgs_maxiter=maxiter)
        timing = timed(lambda capped=capped: bo_iteration(data[(16, 100)], "bbk", capped))
        print(
            f"bbk n=100 d=16, lbfgs_maxiter={maxiter}: {timing.total:.2f} s, max acq "
            f"{timing.value:.4g} ({bbk.total / timing.total:.1f}x faster than the default's "
            f"{bbk.total:.2f} s at {bbk.value:.4g})"
        )
    for (method, n, d), target in TARGET_CELLS.items():
        if method != "bbk":
            seconds = results[(method, n, d)].total
            print(f"{method} n={n} d={d}: {seconds:.2f} s (target < {target:.0f} s)")
    target_data = data[(16, 100)]
    # The importance-sampled (own-state) kernel with either KL estimator, the previous
    # defaults, on the same cell (their log EI is another model's: compare times).
    for divergence in ("log-ratio", "rao-blackwell"):
        own = replace(SETTINGS, bbk_states="own", bbk_divergence=divergence)
        old = bo_iteration(target_data, "bbk", settings=own)
        print(
            f"bbk n=100 d=16, bbk_states=own bbk_divergence={divergence}: {old.total:.2f} s, "
            f"max acq {old.value:.4g}, {old.evaluations} evaluations"
        )
    values = [bo_iteration(target_data, "bbk", seed=s).value for s in range(OPTIMISER_SEEDS)]
    print(
        f"bbk n=100 d=16, bbk_states={SETTINGS.bbk_states} (default), max acq over "
        f"{OPTIMISER_SEEDS} optimiser seeds: " + ", ".join(f"{v:.4g}" for v in values)
    )
    bbk_times, se_times = [], []
    for _ in range(RATIO_REPEATS):  # alternating, so both see the same machine
        bbk_run = bo_iteration(target_data, "bbk")
        se_run = bo_iteration(target_data, "se")
        bbk_times.append(bbk_run.total)
        se_times.append(se_run.total)
    bbk_seconds, se_seconds = statistics.median(bbk_times), statistics.median(se_times)
    print(
        f"bbk n=100 d=16: {bbk_seconds:.2f} s (max acq {bbk_run.value:.4g}, "
        f"{bbk_run.evaluations} evaluations); se n=100 d=16: {se_seconds:.2f} s (max acq "
        f"{se_run.value:.4g}, {se_run.evaluations} evaluations); load average "
        + ", ".join(f"{x:.2f}" for x in os.getloadavg())
    )
    print(f"bench_bo: bbk/se seconds ratio at n=100 d=16 = {bbk_seconds / se_seconds:.2f}")


if __name__ == "__main__":
    main()
