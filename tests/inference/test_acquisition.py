"""Expected improvement against the thesis's closed form; the three acquisition optimisers."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from botorch.acquisition import AcquisitionFunction, ExpectedImprovement
from scipy.stats import norm

from bayesrl.inference.acquisition import (
    AcquisitionSettings,
    maximize_acquisition,
    resolve_optimizer,
)
from bayesrl.models.return_gp import return_gp, squared_exponential_kernel


class NegativeDistance(AcquisitionFunction):
    """A known acquisition surface, −‖x − x0‖², maximised at x0 (``b x 1 x d`` → ``b``)."""

    def __init__(self, target: torch.Tensor) -> None:
        super().__init__(model=None)  # type: ignore[arg-type]
        self.target = target

    def forward(self, X: torch.Tensor) -> torch.Tensor:
        return -((X[..., 0, :] - self.target) ** 2).sum(-1)


def test_expected_improvement_matches_the_closed_form_of_sec_5_1_1() -> None:
    torch.manual_seed(0)
    x = torch.rand(6, 2, dtype=torch.float64) * 2 - 1
    y = torch.sin(3 * x[:, :1]) + x[:, 1:] ** 2
    model = return_gp(x, y, squared_exponential_kernel(2, rho=4.0))
    model.eval()
    eta_max = float(y.max())
    points = torch.tensor([[0.1, -0.3], [0.9, 0.9], [-0.5, 0.2]], dtype=torch.float64)
    ei = ExpectedImprovement(model, best_f=eta_max)(points[:, None, :]).detach().numpy()
    posterior = model.posterior(points)
    mu = posterior.mean.detach().numpy().ravel()
    sigma = posterior.variance.sqrt().detach().numpy().ravel()
    z = (mu - eta_max) / sigma
    expected = sigma * (z * norm.cdf(z) + norm.pdf(z))
    # rtol: the batched (b x 1 x d) and joint posteriors differ by solver round-off only.
    np.testing.assert_allclose(ei, expected, rtol=1e-5)
    assert (ei > 0).all()


@pytest.mark.parametrize("optimizer", ["lbfgs", "direct", "cma-es"])
def test_optimizers_find_a_known_maximiser_in_2d(optimizer: str) -> None:
    target = torch.tensor([0.3, -0.55], dtype=torch.float64)
    settings = AcquisitionSettings(optimizer=optimizer)
    theta, value = maximize_acquisition(
        NegativeDistance(target), 2, settings, np.random.default_rng(0)
    )
    np.testing.assert_allclose(theta, target.numpy(), atol=2e-3)
    assert value == pytest.approx(0.0, abs=1e-5)
    assert np.all(np.abs(theta) <= 1.0)


@pytest.mark.parametrize("dim", [1, 2, 15, 16, 100])
def test_auto_is_lbfgs_for_a_differentiable_model_else_cma_es_at_every_dimension(
    dim: int,
) -> None:
    """The rule of ``optimizer="auto"``: L-BFGS-B if the model is differentiable, else
    CMA-ES, whatever the dimension (no DIRECT below 15 dimensions); an explicit choice is
    kept as it is."""
    auto = AcquisitionSettings()
    assert resolve_optimizer(auto, dim, differentiable=True) == "lbfgs"
    assert resolve_optimizer(auto, dim, differentiable=False) == "cma-es"
    for explicit in ("lbfgs", "direct", "cma-es"):
        for differentiable in (True, False):
            chosen = resolve_optimizer(AcquisitionSettings(optimizer=explicit), dim, differentiable)
            assert chosen == explicit


@pytest.mark.parametrize("differentiable", [True, False])
def test_maximize_acquisition_runs_the_optimiser_auto_picks(
    differentiable: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``maximize_acquisition`` with "auto" runs only the optimiser of the rule: BoTorch's
    ``optimize_acqf`` for a differentiable model, pycma for the others."""
    import bayesrl.inference.acquisition as acquisition

    called: list[str] = []
    real_acqf, real_cma = acquisition.optimize_acqf, acquisition.cma.CMAEvolutionStrategy

    def spy_acqf(*args: object, **kwargs: object) -> object:
        called.append("lbfgs")
        return real_acqf(*args, **kwargs)

    def spy_cma(*args: object, **kwargs: object) -> object:
        called.append("cma-es")
        return real_cma(*args, **kwargs)

    monkeypatch.setattr(acquisition, "optimize_acqf", spy_acqf)
    monkeypatch.setattr(acquisition.cma, "CMAEvolutionStrategy", spy_cma)
    monkeypatch.setattr(acquisition, "direct", lambda *a, **k: called.append("direct"))
    target = torch.tensor([0.3, -0.55], dtype=torch.float64)
    theta, _ = maximize_acquisition(
        NegativeDistance(target),
        2,
        AcquisitionSettings(),
        np.random.default_rng(0),
        differentiable=differentiable,
    )
    assert called == ["lbfgs" if differentiable else "cma-es"]
    np.testing.assert_allclose(theta, target.numpy(), atol=2e-3)


def test_bad_acquisition_settings() -> None:
    with pytest.raises(ValueError, match="optimizer must be"):
        AcquisitionSettings(optimizer="adam")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="restarts must be a positive integer"):
        AcquisitionSettings(restarts=0)


class NegativeRosenbrock(AcquisitionFunction):
    """−[(0.6 − x₀)² + 100 (x₁ − x₀²)²], maximised at (0.6, 0.36) along a curved valley that
    L-BFGS-B needs many iterations to follow."""

    def __init__(self) -> None:
        super().__init__(model=None)  # type: ignore[arg-type]

    def forward(self, X: torch.Tensor) -> torch.Tensor:
        x0, x1 = X[..., 0, 0], X[..., 0, 1]
        return -((0.6 - x0) ** 2 + 100.0 * (x1 - x0**2) ** 2)


def test_lbfgs_maxiter_caps_the_iterations() -> None:
    full = maximize_acquisition(
        NegativeRosenbrock(), 2, AcquisitionSettings(restarts=2), np.random.default_rng(0)
    )
    capped = maximize_acquisition(
        NegativeRosenbrock(),
        2,
        AcquisitionSettings(restarts=2, lbfgs_maxiter=2),
        np.random.default_rng(0),
    )
    np.testing.assert_allclose(full[0], [0.6, 0.36], atol=1e-3)
    assert capped[1] < full[1] - 1e-6
    with pytest.raises(ValueError, match="lbfgs_maxiter must be a positive integer or None"):
        AcquisitionSettings(lbfgs_maxiter=0)


class NarrowPeak(AcquisitionFunction):
    """A plateau at −200 with one peak of height 10 and radius ≈ 0.046 at ``target``: the
    shape of log EI far from the data, where the GP has reverted to its prior."""

    def __init__(self, target: torch.Tensor) -> None:
        super().__init__(model=None)  # type: ignore[arg-type]
        self.target = target

    def forward(self, X: torch.Tensor) -> torch.Tensor:
        squared = ((X[..., 0, :] - self.target) ** 2).sum(-1)
        return torch.clamp(10.0 - 1e5 * squared, min=-200.0)


def test_cma_es_starts_from_the_best_given_point_and_never_ends_below_it() -> None:
    """``cma_start="best"`` scores the caller's starts (BO's evaluated policies) with the
    Sobol points and starts there: the narrow peak at a given start is kept. From a random
    start (the default) CMA-ES stays on the plateau at this seed; and with no start
    given, the Sobol points (none within the peak's radius) leave it on the plateau too."""
    target = torch.tensor([0.8, -0.7, 0.65, -0.9], dtype=torch.float64)
    acq = NarrowPeak(target)
    starts = np.vstack([np.random.default_rng(1).uniform(-1, 1, size=(9, 4)), target.numpy()])
    best = AcquisitionSettings(optimizer="cma-es", cma_start="best")
    theta, value = maximize_acquisition(acq, 4, best, np.random.default_rng(0), starts=starts)
    assert value >= 10.0 - 1e-9
    assert float(acq(torch.as_tensor(theta)[None, None])) == pytest.approx(value)
    np.testing.assert_allclose(theta, target.numpy(), atol=0.01)
    random = AcquisitionSettings(optimizer="cma-es")  # the default
    _, value_random = maximize_acquisition(acq, 4, random, np.random.default_rng(0), starts=starts)
    assert value_random == -200.0
    _, value_unseeded = maximize_acquisition(acq, 4, best, np.random.default_rng(0))
    assert value_unseeded == -200.0
    with pytest.raises(ValueError, match=r"starts must be k x 4, got shape \(10, 3\)"):
        maximize_acquisition(acq, 4, random, np.random.default_rng(0), starts=starts[:, :3])
    with pytest.raises(ValueError, match="cma_start must be 'best', 'both' or 'random', got 'me"):
        AcquisitionSettings(cma_start="mean")  # type: ignore[arg-type]


def test_cma_es_from_both_starts_keeps_the_higher_of_the_two_searches() -> None:
    """``cma_start="both"`` runs the random-start search with the draws ``random`` makes, so
    it finds exactly what ``random`` finds, then the best-start search, and keeps the higher.
    On the narrow peak held by a given start, the best-start search wins (10 against the
    plateau's −200). On a smooth hill away from every given start, the random search's
    point is returned whenever it scores at least the best-start search's."""
    target = torch.tensor([0.8, -0.7, 0.65, -0.9], dtype=torch.float64)
    starts = np.vstack([np.random.default_rng(1).uniform(-1, 1, size=(9, 4)), target.numpy()])
    random = AcquisitionSettings(optimizer="cma-es")
    both = AcquisitionSettings(optimizer="cma-es", cma_start="both")
    peak = NarrowPeak(target)
    _, at_random = maximize_acquisition(peak, 4, random, np.random.default_rng(0), starts=starts)
    theta, at_both = maximize_acquisition(peak, 4, both, np.random.default_rng(0), starts=starts)
    assert at_random == -200.0
    assert at_both >= 10.0 - 1e-9
    np.testing.assert_allclose(theta, target.numpy(), atol=0.01)

    hill = NegativeDistance(torch.tensor([0.1, -0.2, 0.3, 0.0], dtype=torch.float64))
    best = AcquisitionSettings(optimizer="cma-es", cma_start="best")
    for seed in range(4):
        x_r, v_r = maximize_acquisition(hill, 4, random, np.random.default_rng(seed), starts=starts)
        x_b, v_b = maximize_acquisition(hill, 4, both, np.random.default_rng(seed), starts=starts)
        _, v_best = maximize_acquisition(hill, 4, best, np.random.default_rng(seed), starts=starts)
        assert v_b >= v_r > -1e-3  # both searches reach the hill's top
        if v_b == v_r:
            np.testing.assert_array_equal(x_b, x_r)  # the random search's own point
        assert float(hill(torch.as_tensor(x_b)[None, None])) == pytest.approx(v_b)
        assert v_best > -1e-3
