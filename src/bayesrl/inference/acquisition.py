"""Maximising an acquisition function over the policy box [−1, 1]^d (thesis sec. 5.3.1).

Three optimisers behind one function, :func:`maximize_acquisition`:

- ``"lbfgs"`` — BoTorch's ``optimize_acqf`` (multi-start L-BFGS-B from ``raw_samples``
  quasi-random points), for models differentiable in θ (SE kernel, behaviour kernel);
- ``"direct"`` — ``scipy.optimize.direct`` (DIRECT, Jones et al. 1993), the thesis's choice
  for every domain but the bicycle; gradient-free, one point per evaluation;
- ``"cma-es"`` — pycma's CMA-ES (Hansen 2006), the thesis's choice for the 100-dimensional
  bicycle; gradient-free, whole generations evaluated as one batch. What we add: optionally
  (``cma_start="best"``) it starts at the best of ``raw_samples`` Sobol points and the
  caller's candidate starts (BO's evaluated policies), as BoTorch chooses L-BFGS-B's starts
  from raw samples, and never returns a point below that start; or (``"both"``) it runs
  once from a random start and once from that best start, and keeps the higher value.

:func:`maximize_batch_acquisition` does the same for a joint q-point acquisition (BoTorch's
``qLogNoisyExpectedImprovement``): L-BFGS-B over the q × d batch, or the gradient-free
optimisers over its flattening.

``"auto"`` picks L-BFGS-B when the model is differentiable, else CMA-ES. The thesis used
DIRECT up to 15 dimensions ("DIRECT is poorly suited for problems with more than 15
dimensions"), and ``"direct"`` remains available; but a non-differentiable model here is
MBOA's, whose every acquisition value runs N model roll-outs, and CMA-ES scores a whole
generation in one batched roll-out where DIRECT asks for one point at a time
(docs/decisions.md).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Literal

import cma
import numpy as np
import torch
from botorch.acquisition import AcquisitionFunction
from botorch.optim import optimize_acqf
from scipy.optimize import direct
from scipy.stats import qmc

from bayesrl.utils import check_positive_int

Optimizer = Literal["auto", "lbfgs", "direct", "cma-es"]


@dataclass(frozen=True)
class AcquisitionSettings:
    """How the acquisition function is maximised."""

    optimizer: Optimizer = "auto"
    """auto, lbfgs (BoTorch optimize_acqf), direct (scipy DIRECT) or cma-es (pycma)."""
    restarts: int = 8
    """L-BFGS-B starts kept from the raw samples (optimize_acqf's num_restarts)."""
    raw_samples: int = 256
    """Quasi-random points scored to choose the L-BFGS-B starts, and CMA-ES's start."""
    lbfgs_maxiter: int | None = None
    """L-BFGS-B iterations per batch of starts; None keeps BoTorch's default (2000).

    On the behaviour kernel's rugged log EI, L-BFGS-B can climb for the full 2000
    iterations; a cap saves time and gives up acquisition value (docs/decisions.md)."""
    direct_evaluations: int = 2000
    """DIRECT's budget of acquisition evaluations (maxfun), its stopping rule.

    SciPy's default volume tolerance would end DIRECT short of the maximum, so it is
    switched off (docs/decisions.md)."""
    cma_generations: int = 30
    """CMA-ES generations per acquisition maximisation."""
    cma_sigma0: float = 0.5
    """CMA-ES initial step size in units of the box."""
    cma_start: Literal["best", "both", "random"] = "random"
    """Where CMA-ES starts: random (the default), best or both (ours, opt-in).

    random: a uniform draw in [−0.5, 0.5]^d. best: the highest-scoring of ``raw_samples``
    scrambled Sobol points and the caller's ``starts`` (BO passes its evaluated policies),
    scored as one batch; the result is never below that point. both: one search from each,
    the random one first (with the draws ``random`` makes, so it returns what ``random``
    returns), and the higher value is kept: a two-start CMA-ES, never below either search,
    at the cost of both. On fig5.6's cart-pole, best takes MBOA's online curve to 1000 by
    episode 10 or 20 instead of 30 to 160 (6 paired runs); on fig5.4's mountain car it kept
    MBOA-hand's search beside the failed policies it had in one run, where the random
    start's choices scored higher, 8 more episodes failing. Which single start wins depends
    on the domain. In benchmarks/bench_cma_start.py both matched best on the cart-pole and
    beat random on that mountain car run (goal every episode from the 3rd), at 1.7-3.4x
    random's time. In paired full cells it solved the cart-pole as best does; on mountain
    car its kept policies returned −133.5 and −145.1 over 200 fresh episodes against
    random's −136.2 and −134.6 (MBOA-hand runs 0, 1), not better at the end, so the default
    stays (docs/decisions.md)."""

    def __post_init__(self) -> None:
        if self.optimizer not in ("auto", "lbfgs", "direct", "cma-es"):
            raise ValueError(
                f"optimizer must be auto, lbfgs, direct or cma-es, got {self.optimizer!r}"
            )
        for name in ("restarts", "raw_samples", "direct_evaluations", "cma_generations"):
            check_positive_int(name, getattr(self, name))
        if self.lbfgs_maxiter is not None:
            try:
                check_positive_int("lbfgs_maxiter", self.lbfgs_maxiter)
            except ValueError:
                raise ValueError(
                    f"lbfgs_maxiter must be a positive integer or None, got {self.lbfgs_maxiter!r}"
                ) from None
        if not self.cma_sigma0 > 0:
            raise ValueError(f"cma_sigma0 must be positive, got {self.cma_sigma0!r}")
        if self.cma_start not in ("best", "both", "random"):
            raise ValueError(
                f"cma_start must be 'best', 'both' or 'random', got {self.cma_start!r}"
            )


def resolve_optimizer(settings: AcquisitionSettings, dim: int, differentiable: bool) -> str:
    """The optimiser ``"auto"`` stands for, given the dimension and the model."""
    if settings.optimizer != "auto":
        return settings.optimizer
    return "lbfgs" if differentiable else "cma-es"


def maximize_acquisition(
    acq: AcquisitionFunction,
    dim: int,
    settings: AcquisitionSettings,
    rng: np.random.Generator,
    differentiable: bool = True,
    starts: np.ndarray | None = None,
) -> tuple[np.ndarray, float]:
    """argmax of ``acq`` over [−1, 1]^dim with q = 1; returns (θ, acquisition value).

    ``starts`` (``k x dim``, optional) are points CMA-ES also scores when it chooses its
    best start (``cma_start="best"`` or ``"both"``), such as the policies evaluated so far.
    All randomness (start points, CMA-ES) is drawn from ``rng``.
    """
    if starts is not None:
        starts = np.asarray(starts, dtype=np.float64)
        if starts.ndim != 2 or starts.shape[1] != dim:
            raise ValueError(f"starts must be k x {dim}, got shape {starts.shape}")
    with _expected_warnings_silenced():
        return _maximize(acq, dim, settings, rng, differentiable, starts)


@contextmanager
def _expected_warnings_silenced() -> Iterator[None]:
    """Silence the optimisers' expected warnings.

    Predictive variances a hair below zero — round-off at the data for any kernel, and the
    behaviour kernel's estimated cross-covariances (see BehaviourKernel) — are clamped by
    GPyTorch; L-BFGS-B then often stops "abnormally" on the kink and BoTorch retries from new
    starts. Both are expected and would flood every BO iteration.
    """
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Negative variance values detected")
        warnings.filterwarnings("ignore", message="Optimization failed")
        yield


def _lbfgs(
    acq: AcquisitionFunction,
    dim: int,
    q: int,
    settings: AcquisitionSettings,
    rng: np.random.Generator,
) -> tuple[np.ndarray, float]:
    """BoTorch's multi-start L-BFGS-B over ([−1, 1]^dim)^q, its torch draws seeded from
    ``rng`` under a forked generator: (``q x dim`` candidates, acquisition value)."""
    bounds = torch.tensor([[-1.0] * dim, [1.0] * dim], dtype=torch.float64)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(rng.integers(2**31 - 1)))
        options: dict[str, bool | float | int | str] = (
            {} if settings.lbfgs_maxiter is None else {"maxiter": settings.lbfgs_maxiter}
        )
        candidate, value = optimize_acqf(
            acq,
            bounds=bounds,
            q=q,
            num_restarts=settings.restarts,
            raw_samples=settings.raw_samples,
            options=options,
        )
    assert value is not None  # return_acq_values defaults to True
    return candidate.detach().numpy().reshape(q, dim), float(value)


def _maximize(
    acq: AcquisitionFunction,
    dim: int,
    settings: AcquisitionSettings,
    rng: np.random.Generator,
    differentiable: bool,
    starts: np.ndarray | None = None,
) -> tuple[np.ndarray, float]:
    method = resolve_optimizer(settings, dim, differentiable)

    def batch_value(x: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            tensor = torch.as_tensor(np.atleast_2d(x), dtype=torch.float64)[:, None, :]
            return acq(tensor).detach().numpy().astype(np.float64)

    if method == "lbfgs":
        candidate, value = _lbfgs(acq, dim, 1, settings, rng)
        return candidate.reshape(dim), value
    if method == "direct":
        result = direct(
            lambda x: -float(batch_value(x)[0]),
            [(-1.0, 1.0)] * dim,
            maxfun=settings.direct_evaluations,
            maxiter=settings.direct_evaluations,
            vol_tol=0.0,
        )
        return np.asarray(result.x, dtype=np.float64), -float(result.fun)
    if method == "cma-es":
        legs = {"random": ("random",), "best": ("best",), "both": ("random", "best")}
        found = [
            _cma_es(batch_value, dim, settings, rng, leg, starts)
            for leg in legs[settings.cma_start]
        ]
        return max(found, key=lambda result: result[1])  # ties: the first (random) search
    raise ValueError(f"unknown acquisition optimizer {method!r}")


def _cma_es(
    batch_value: Callable[[np.ndarray], np.ndarray],
    dim: int,
    settings: AcquisitionSettings,
    rng: np.random.Generator,
    start: str,
    starts: np.ndarray | None,
) -> tuple[np.ndarray, float]:
    """One CMA-ES search of [−1, 1]^dim for the maximum of ``batch_value``, from a uniform
    point of [−0.5, 0.5]^dim (``start="random"``) or from the best of the start pool
    (``"best"``, see :func:`_start_pool`), which the result is then never below."""
    best_x, best_v = np.zeros(dim), -np.inf
    if start == "best":
        pool = _start_pool(dim, settings.raw_samples, starts, rng)
        scores = batch_value(pool)
        best_x, best_v = pool[scores.argmax()].copy(), float(scores.max())
        mean = best_x
    else:
        mean = rng.uniform(-0.5, 0.5, size=dim)
    strategy = cma.CMAEvolutionStrategy(
        mean,
        settings.cma_sigma0,
        {"bounds": [-1.0, 1.0], "seed": int(rng.integers(1, 2**31 - 1)), "verbose": -9},
    )
    for _ in range(settings.cma_generations):
        population = np.asarray(strategy.ask())
        values = batch_value(population)
        strategy.tell(list(population), list(-values))
        if values.max() > best_v:
            best_x, best_v = population[values.argmax()].copy(), float(values.max())
    return best_x, best_v


def _start_pool(
    dim: int, raw_samples: int, starts: np.ndarray | None, rng: np.random.Generator
) -> np.ndarray:
    """``raw_samples`` scrambled Sobol points of [−1, 1]^dim (SciPy's QMC, seeded from
    ``rng``), followed by ``starts`` (``k x dim``, checked by the caller) clipped to the box."""
    sobol = qmc.Sobol(dim, scramble=True, seed=int(rng.integers(2**31 - 1)))
    with warnings.catch_warnings():  # a sample size that is not a power of 2 is fine here
        warnings.filterwarnings("ignore", message="The balance properties of Sobol")
        points = 2.0 * sobol.random(raw_samples) - 1.0
    if starts is None or len(starts) == 0:
        return points
    return np.vstack([points, np.clip(starts, -1.0, 1.0)])


def maximize_batch_acquisition(
    acq: AcquisitionFunction,
    dim: int,
    q: int,
    settings: AcquisitionSettings,
    rng: np.random.Generator,
    differentiable: bool = True,
) -> tuple[np.ndarray, float]:
    """argmax of a joint q-point ``acq`` over ([−1, 1]^dim)^q; returns (``q x dim``, value).

    L-BFGS-B optimises the q points jointly (``optimize_acqf`` with ``q``); DIRECT and
    CMA-ES search the flattened q·dim box, each point scored as one ``q x dim`` batch
    (CMA-ES's best start, under ``cma_start="best"`` or ``"both"``, is the best of
    ``raw_samples`` Sobol points of that box). All randomness is drawn from ``rng``.
    """
    check_positive_int("q", q)
    method = resolve_optimizer(settings, dim * q, differentiable)
    with _expected_warnings_silenced():
        if method == "lbfgs":
            return _lbfgs(acq, dim, q, settings, rng)

        class _Flat(AcquisitionFunction):
            """``acq`` of ``b x 1 x (q·dim)`` flattened batches (for DIRECT and CMA-ES)."""

            def __init__(self) -> None:
                super().__init__(model=acq.model)

            def forward(self, x: torch.Tensor) -> torch.Tensor:
                return acq(x.reshape(x.shape[0], q, dim))

        flat, best = _maximize(_Flat(), dim * q, settings, rng, differentiable)
        return flat.reshape(q, dim), best
