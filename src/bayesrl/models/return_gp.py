"""The return GP of thesis chapter 5: η(θ) ~ GP(m(θ), k(θ, θ′)) over policy parameters.

Declared with BoTorch/GPyTorch so that BoTorch's acquisition functions and ``optimize_acqf``
work on it unchanged:

- :func:`squared_exponential_kernel` — eq. 5.3, exp(−½ρ‖θ − θ′‖²), GPyTorch's RBF kernel
  with lengthscale 1/√ρ (fixed, as in the thesis, or fitted per dimension);
- :class:`ARDLinearKernel` — Σ_i v_i θ_i θ′_i, the linear kernel with automatic relevance
  determination used for the 100-dimensional bicycle (sec. 5.3.6);
- :class:`BehaviourKernel` — the behaviour-based kernel of sec. 5.2.1,
  K(θ_i, θ_j) = exp(−α D(θ_i, θ_j)) with D the symmetrised root-KL divergence of the
  trajectory densities, estimated from the observed trajectories (sec. 5.2.2);
- :class:`PooledBehaviourKernel` — the same kernel with both KLs of D taken over one pooled
  sample of the observed states (ours): a proper, positive-definite kernel for any set of
  policies, observed or not;
- :class:`ModelBasedMean` — MBOA's mean β·m(θ), m(θ) the mean return of N roll-outs of π_θ
  in learned domain models (eq. 5.2), β by maximum likelihood (sec. 5.2.3);
- :func:`return_gp` — the ``SingleTaskGP`` that combines them (zero mean: BOA; model mean:
  MBOA; model mean with the BBK: "Combined", fig. 5.4).

Observed returns are standardised by BoTorch's ``Standardize`` outcome transform; kernels
are scaled by a fitted output scale. This module declares; :mod:`bayesrl.inference.return_gp`
fits.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from botorch.models import SingleTaskGP
from botorch.models.transforms.outcome import Standardize
from gpytorch import settings as gpytorch_settings
from gpytorch.constraints import Positive
from gpytorch.kernels import Kernel, RBFKernel, ScaleKernel
from gpytorch.means import Mean, ZeroMean
from gpytorch.priors import GammaPrior
from torch import Tensor
from torch.nn import Module

from bayesrl.models.divergence import (
    DEFAULT_EPS,
    KL_ESTIMATORS,
    behaviour_embedding,
    new_policy_divergence,
    observed_divergence,
    one_sided_divergences,
)
from bayesrl.models.policy import LinearGaussianPolicy, Policy
from bayesrl.models.trajectory_bank import TrajectoryBank


def squared_exponential_kernel(dim: int, rho: float | None = None) -> ScaleKernel:
    """Eq. 5.3, k(θ_i, θ_j) = exp(−½ ρ (θ_i − θ_j)ᵀ(θ_i − θ_j)), times a fitted output scale.

    GPyTorch's ``RBFKernel`` is exp(−½‖θ − θ′‖² / ℓ²), so ρ = 1/ℓ². With ``rho`` given the
    lengthscale is fixed at 1/√ρ, shared by all dimensions, as in the thesis ("a single
    scaling parameter ρ ... tuned for each experiment"); with ``rho=None`` there is one
    lengthscale per dimension (ARD), to be fitted with the other hyper-parameters.

    Args:
        dim: d, the number of policy parameters.
        rho: the thesis's ρ > 0, or None for fitted ARD lengthscales.
    """
    if rho is None:
        return ScaleKernel(RBFKernel(ard_num_dims=dim))
    if not rho > 0:
        raise ValueError(f"rho must be positive, got {rho!r}")
    base = RBFKernel()
    base.lengthscale = 1.0 / np.sqrt(rho)
    base.raw_lengthscale.requires_grad_(False)
    return ScaleKernel(base)


class ARDLinearKernel(Kernel):
    """k(θ, θ′) = Σ_i v_i θ_i θ′_i with one positive variance v_i per dimension.

    GPyTorch's ``LinearKernel`` has a single variance; the bicycle experiment (sec. 5.3.6)
    uses "a linear kernel function with automatic relevance determination", whose variances
    are fitted by maximum likelihood.

    Shapes: ``x1`` ``... x n x d``, ``x2`` ``... x m x d`` → ``... x n x m``.
    """

    has_lengthscale = False

    def __init__(self, dim: int, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.register_parameter("raw_variances", torch.nn.Parameter(torch.zeros(dim)))
        self.register_constraint("raw_variances", Positive())

    @property
    def variances(self) -> Tensor:
        return self.raw_variances_constraint.transform(self.raw_variances)

    def forward(self, x1: Tensor, x2: Tensor, diag: bool = False, **params: Any) -> Tensor:
        scaled = x1 * self.variances
        if diag:
            return (scaled * x2).sum(-1)
        return scaled @ x2.transpose(-1, -2)


class _AlphaKernel(Kernel):
    """exp(−α D) kernels: the width α, positive, a hyper-parameter fitted or fixed."""

    def _register_alpha(self, alpha: float, fit_alpha: bool) -> None:
        if not alpha > 0:
            raise ValueError(f"alpha must be positive, got {alpha!r}")
        self.register_parameter(
            "raw_alpha", torch.nn.Parameter(torch.zeros(1, dtype=torch.float64))
        )
        self.register_constraint("raw_alpha", Positive())
        self.alpha = alpha
        self.raw_alpha.requires_grad_(fit_alpha)

    @property
    def alpha(self) -> Tensor:
        return self.raw_alpha_constraint.transform(self.raw_alpha)

    @alpha.setter
    def alpha(self, value: float) -> None:
        self.initialize(
            raw_alpha=self.raw_alpha_constraint.inverse_transform(
                torch.tensor([float(value)], dtype=torch.float64)
            )
        )


class BehaviourKernel(_AlphaKernel):
    """The behaviour-based kernel (BBK), K(θ_i, θ_j) = exp(−α D(θ_i, θ_j)) (sec. 5.2.1).

    D = √KL(P(ξ|θ_i)‖P(ξ|θ_j)) + √KL(P(ξ|θ_j)‖P(ξ|θ_i)) compares policies by the
    trajectories they produce, not by their parameters. Between a new θ and an observed
    θ_j it is the importance-sampled estimate on θ_j's trajectories (sec. 5.2.2),
    differentiable in θ through the policy's log-probabilities, so ``optimize_acqf``'s
    gradient-based search works. A point is "observed" when it equals, exactly, one of the
    bank's parameter vectors.

    Between two observed policies (``gram_estimator``):

    - ``"importance"`` (default, ours): the same estimator as for a new θ, symmetrised,
      D̂(θ_i, θ_j) = ½[D̂_j(θ_i) + D̂_i(θ_j)] with D̂_j(θ) the importance-sampled estimate on
      ξ_j. Then k(θ, θ_j) is one function of θ, continuous at the observed θ_i.
    - ``"own"`` (the thesis's formula): each KL from its own policy's trajectories.
      With few episodes per policy this makes the kernel inconsistent: with one episode the
      self-normalised forward term on ξ_j is −(reverse term), so D̂_j(θ) = r(|log w|), on a
      smaller scale than the own-trajectory estimate. Every candidate then looks closer to
      the data than the data are to one another, and k*ᵀ(K + σ²I)⁻¹k* > 1 makes the
      predictive variance negative (docs/decisions.md).

    Positive-definiteness: D is not a metric of a Hilbert space, so exp(−αD̂) need not be
    positive semi-definite (the thesis notes D is "not a proper kernel"). The Gram matrix
    of the observed policies is therefore projected onto the PSD cone — eigenvalues clipped
    at ``psd_floor`` — before it enters the GP (while α is fitted its diagonal is raised
    instead, see :meth:`observed_gram`). Cross-covariances with new points use the raw
    estimates, which need not be consistent with that matrix: the estimated joint covariance
    of the data and a candidate can be indefinite, its predictive variance negative (clamped
    by GPyTorch) and its posterior mean k*ᵀ(K + τI)⁻¹y unbounded, which the acquisition
    optimiser then seeks out (docs/decisions.md has the measured fractions).

    Once the GP's noise is known (:func:`return_gp` attaches its likelihood when the
    training inputs are the bank's policies), each candidate's cross-covariance vector k*
    is therefore shrunk, k* ← k* · min(1, √((1 − f) / k*ᵀ(K + τI)⁻¹k*)), with τ the noise
    over the output scale and f = ``unexplained_floor``. This is the smallest uniform
    shrinkage that makes the joint covariance of the data and that candidate valid, with at
    least a fraction f of its prior variance left unexplained. It bounds the posterior mean
    by Cauchy–Schwarz, |k*ᵀ(K + τI)⁻¹y| ≤ √(yᵀ(K + τI)⁻¹y), and keeps the predictive variance
    at least f times the output scale. It is applied in eval mode only; in training mode
    no candidate is involved.

    Pairs of two distinct untried policies (a joint q > 1 batch) have no trajectories to
    estimate D from and raise an error: use q = 1 acquisition.

    Args:
        policy: the policy class whose log-probabilities define P(ξ|θ).
        bank: the observed policies' trajectories (grown by the BO loop).
        alpha: the width α (the thesis fixes α = 1 after mountain car); fixed unless
            ``fit_alpha``.
        psd_floor: smallest eigenvalue kept in the projected Gram matrix.
        fit_alpha: whether α is a trainable hyper-parameter.
        gram_estimator: ``"importance"`` or ``"own"``, see above.
        unexplained_floor: f of the candidates' shrinkage, see above.
        divergence: estimator of the KLs inside D̂: ``"rao-blackwell"`` (default, ours) or
            ``"log-ratio"`` (the thesis's importance-sampled log-ratios), see
            :func:`~bayesrl.models.divergence.new_policy_kl`. With one episode per policy
            the log-ratio estimate makes D̂(θ, θ_j) = r_ε(|log w_j(θ)|), a ridge of kinks
            through every evaluated θ_j, on which the maximiser of expected improvement
            sits and along which L-BFGS-B crawls; the per-state KLs are smooth there
            (docs/decisions.md).
    """

    has_lengthscale = False

    def __init__(
        self,
        policy: Policy,
        bank: TrajectoryBank,
        alpha: float = 1.0,
        psd_floor: float = 1e-6,
        fit_alpha: bool = False,
        gram_estimator: str = "importance",
        unexplained_floor: float = 0.01,
        divergence: str = "rao-blackwell",
        **kwargs: Any,
    ) -> None:
        super().__init__(**kwargs)
        if divergence not in KL_ESTIMATORS:
            raise ValueError(
                f"divergence must be one of {', '.join(KL_ESTIMATORS)}, got {divergence!r}"
            )
        self.divergence = divergence
        if gram_estimator not in ("importance", "own"):
            raise ValueError(
                f"gram_estimator must be 'importance' or 'own', got {gram_estimator!r}"
            )
        if not 0.0 < unexplained_floor < 1.0:
            raise ValueError(f"unexplained_floor must lie in (0, 1), got {unexplained_floor!r}")
        self.gram_estimator = gram_estimator
        self.unexplained_floor = float(unexplained_floor)
        # (likelihood, ScaleKernel or None); a plain attribute, not registered as submodules.
        self._noise_source: tuple[Any, Any] | None = None
        self._noisy_cache: tuple[tuple[int, float, float], Tensor] | None = None
        self.policy = policy
        self.bank = bank
        self.psd_floor = float(psd_floor)
        self._register_alpha(alpha, fit_alpha)
        self._observed_cache: tuple[int, Tensor] | None = None
        self._gram_cache: tuple[tuple[int, float, bool], Tensor] | None = None
        self._index_cache: tuple[int, dict[bytes, int]] | None = None

    def observed_distances(self) -> Tensor:
        """``n x n`` D̂ between the bank's policies by ``gram_estimator`` (cached until the
        bank grows)."""
        n = self.bank.n_policies
        if self._observed_cache is None or self._observed_cache[0] != n:
            if self.gram_estimator == "own":
                d = observed_divergence(self.policy, self.bank, estimator=self.divergence)
            else:
                # row i: θ_i against every ξ_j, extended incrementally as the bank grows
                one_sided = one_sided_divergences(self.policy, self.bank, estimator=self.divergence)
                d = 0.5 * (one_sided + one_sided.T)
                d = d.masked_fill(torch.eye(n, dtype=torch.bool), 0.0)
            self._observed_cache = (n, d)
        return self._observed_cache[1]

    def median_distance(self) -> float:
        """The median D̂ over pairs of distinct observed policies (NaN with fewer than two).

        The scale of D̂ grows with the horizon and the policy's determinism (KL sums over
        steps), so a fixed α that suits one domain can make exp(−αD̂) ≈ 0 between every pair
        in another; α = c / median D̂ (the median heuristic for kernel widths) puts the
        typical pair at exp(−c) whatever the scale.
        """
        n = self.bank.n_policies
        if n < 2:
            return math.nan
        pairs = self.observed_distances()[torch.triu_indices(n, n, offset=1).unbind()]
        return float(pairs.median())

    def observed_gram(self) -> Tensor:
        """exp(−α D̂) over the bank's policies, projected onto the PSD cone (fixed α), or with
        its diagonal raised until the smallest eigenvalue is ``psd_floor`` (α being fitted).

        Cached while the bank and α stay the same and α needs no gradient: fixed, or the
        model in eval mode with GPyTorch's ``detach_test_caches`` on (its default, under which
        the prediction caches are detached as well). The acquisition optimiser asks for the
        matrix at every evaluation, and the eigendecomposition dominates otherwise.
        """
        fitting = bool(self.raw_alpha.requires_grad)
        key = (self.bank.n_policies, float(self.alpha.detach()), fitting)
        constant = not fitting or (not self.training and gpytorch_settings.detach_test_caches.on())
        if constant and self._gram_cache is not None and self._gram_cache[0] == key:
            return self._gram_cache[1]
        gram = torch.exp(-self.alpha * self.observed_distances())
        if fitting:
            # The gradient of an eigendecomposition divides by eigenvalue gaps, which vanish
            # as the Gram matrix tends to I at large α: raise the diagonal instead.
            projected = raise_diagonal(gram, self.psd_floor)
        else:
            projected = project_psd(gram, self.psd_floor)
        if constant:
            projected = projected.detach()
            self._gram_cache = (key, projected)
        return projected

    def attach_noise(self, likelihood: Module, scale: ScaleKernel | None = None) -> None:
        """Use ``likelihood``'s noise (over ``scale``'s output scale) to shrink candidates'
        cross-covariances, see the class docstring. Only valid when the GP's training
        inputs are the bank's policies in bank order, as :func:`return_gp` checks."""
        self._noise_source = (likelihood, scale)

    def _cross_shrink(self, d: Tensor) -> Tensor | None:
        """``... x m`` factors for the candidate rows of ``d`` (``... x m x n_bank``), or None
        (training mode, or no noise attached)."""
        if self.training or self._noise_source is None:
            return None
        likelihood, scale = self._noise_source
        noise = float(likelihood.noise.detach().reshape(-1)[0])
        tau = noise / float(scale.outputscale.detach()) if scale is not None else noise
        alpha = self.alpha
        key = (self.bank.n_policies, float(alpha.detach()), tau)
        if self._noisy_cache is None or self._noisy_cache[0] != key:
            gram = self.observed_gram().detach()
            eye = torch.eye(gram.shape[-1], dtype=gram.dtype)
            self._noisy_cache = (key, torch.linalg.cholesky(gram + tau * eye))
        return cross_covariance_shrinkage(
            torch.exp(-alpha * d), self._noisy_cache[1], self.unexplained_floor
        )

    def _new_divergences(self, x: Tensor, observed: Tensor) -> Tensor:
        """``... x m x n_bank`` importance-sampled D̂ for the rows of ``x`` that are not observed.

        Only those rows are estimated (the rows of evaluated policies, e.g. the training
        inputs in GPyTorch's joint train-test covariance, use the data-based Gram matrix);
        the others are left at zero and masked by the caller.
        """
        flat = x.reshape(-1, x.shape[-1])
        rows = torch.nonzero(~observed.reshape(-1)).squeeze(-1)
        estimates = new_policy_divergence(
            self.policy, flat[rows], self.bank, estimator=self.divergence
        )
        out = torch.zeros(
            (flat.shape[0], self.bank.n_policies), dtype=estimates.dtype, device=x.device
        ).index_put((rows,), estimates)
        return out.reshape(*x.shape[:-1], self.bank.n_policies)

    def _match(self, x: Tensor) -> Tensor:
        """Index of the bank policy equal to each row of ``x`` (``... x n``), −1 if none.

        A hash of each row's bytes (+0.0 turns −0.0 into 0.0), looked up in a dict built once
        per bank size; an elementwise comparison with every bank row is much slower. GPyTorch
        asks for the training inputs followed by the test points: a leading block equal to
        the bank's (distinct) policies is matched in one comparison.
        """
        n = self.bank.n_policies
        if self._index_cache is None or self._index_cache[0] != n:
            rows = (self.bank.theta.detach().to(torch.float64) + 0.0).numpy()
            index = {row.tobytes(): i for i, row in reversed(list(enumerate(rows)))}
            self._index_cache = (n, index)
        index = self._index_cache[1]
        flat = x.detach().to(torch.float64).reshape(-1, x.shape[-1])
        lead = 0
        if (
            flat.shape[0] >= n
            and len(index) == n
            and torch.equal(flat[:n], self.bank.theta.to(flat))
        ):
            lead = n
        rest = (flat[lead:] + 0.0).cpu().numpy()
        found = list(range(lead)) + [index.get(row.tobytes(), -1) for row in rest]
        return torch.tensor(found, dtype=torch.int64, device=x.device).reshape(x.shape[:-1])

    def forward(self, x1: Tensor, x2: Tensor, diag: bool = False, **params: Any) -> Tensor:
        """k(θ, θ′) = exp(−α D̂(θ, θ′)) between the rows of ``x1`` and ``x2`` (eq. 5.7).

        Pairs of observed policies (rows equal to a bank policy) take the projected Gram
        matrix (:meth:`observed_gram`); a new and an observed policy the importance-sampled
        estimate, shrunk per candidate once the noise is attached
        (:func:`cross_covariance_shrinkage`); a new policy with itself 1.

        Args:
            x1: ``batch_shape x n1 x d`` policy parameters.
            x2: ``batch_shape x n2 x d`` policy parameters (the batch shapes broadcast).
            diag: return only the diagonal (``n1 == n2``).

        Returns:
            ``batch_shape x n1 x n2`` covariances, or ``batch_shape x n1`` with ``diag``.

        Raises:
            ValueError: for a pair of two different untried policies (no trajectories of
                either to estimate D from; use q = 1 acquisition).
        """
        same_inputs = x1 is x2
        batch = torch.broadcast_shapes(x1.shape[:-2], x2.shape[:-2])
        x1 = x1.expand(*batch, *x1.shape[-2:])
        x2 = x2.expand(*batch, *x2.shape[-2:])
        i1, i2 = self._match(x1), self._match(x2)
        obs1, obs2 = i1 >= 0, i2 >= 0
        n1, n2 = x1.shape[-2], x2.shape[-2]
        both = obs1[..., :, None] & obs2[..., None, :]
        gram = self.observed_gram()
        k = gram[i1.clamp_min(0)[..., :, None], i2.clamp_min(0)[..., None, :]]
        if not both.all():
            alpha = self.alpha
            # Only pairs of a new and an observed policy need an estimate (the test-test block
            # of a q = 1 posterior is new-new: 1 on its diagonal, and nothing else).
            new_observed = ~obs1[..., :, None] & obs2[..., None, :]
            observed_new = obs1[..., :, None] & ~obs2[..., None, :]
            d1 = self._new_divergences(x1, obs1) if new_observed.any() else None
            shrink1 = self._cross_shrink(d1) if d1 is not None else None
            if d1 is not None:
                d12 = torch.gather(d1, -1, i2.clamp_min(0)[..., None, :].expand(*batch, n1, n2))
                cross = torch.exp(-alpha * d12)
                if shrink1 is not None:
                    cross = cross * shrink1[..., :, None]
                k = torch.where(new_observed, cross, k)
            if observed_new.any():
                # GPyTorch asks for the joint (train + test) covariance with x1 and x2 the
                # same tensor: the divergences of its new rows are then already known.
                if same_inputs and d1 is not None:
                    d2, shrink2 = d1, shrink1
                else:
                    d2 = self._new_divergences(x2, obs2)
                    shrink2 = self._cross_shrink(d2)
                d21 = torch.gather(d2, -1, i1.clamp_min(0)[..., None, :].expand(*batch, n2, n1))
                cross = torch.exp(-alpha * d21.transpose(-1, -2))
                if shrink2 is not None:
                    cross = cross * shrink2[..., None, :]
                k = torch.where(observed_new, cross, k)
            new_new = ~obs1[..., :, None] & ~obs2[..., None, :]
            if new_new.any():
                same = (x1[..., :, None, :] == x2[..., None, :, :]).all(-1)
                if (new_new & ~same).any():
                    raise ValueError(
                        "the behaviour kernel between two different untried policies is "
                        "undefined (no trajectories of either); use q=1 acquisition"
                    )
                k = torch.where(new_new, torch.ones_like(k), k)
        # A candidate that lands exactly on an evaluated policy (L-BFGS-B often ends on the
        # box's corners, where earlier picks lie too) takes the data-based estimate, which
        # does not depend on θ; keep it in the autograd graph with a zero gradient, else a
        # batch of such candidates has no path to θ and BoTorch's gradient call fails.
        if x1.requires_grad:
            k = k + 0.0 * x1.sum(-1)[..., :, None]
        if x2.requires_grad:
            k = k + 0.0 * x2.sum(-1)[..., None, :]
        if diag:
            return k.diagonal(dim1=-2, dim2=-1)
        return k


class PooledBehaviourKernel(_AlphaKernel):
    """The behaviour kernel with both KLs of D over one pooled state sample (ours).

    K(θ, θ′) = exp(−α D_S(θ, θ′)), D_S = √KL_S(θ‖θ′) + √KL_S(θ′‖θ), where
    KL_S(θ‖θ′) = (1/N) Σ_{s∈S} KL(π_θ ‖ π_θ′)(s) sums the per-state KLs over the states S
    that the bank's N trajectories visited: the KL between the two trajectory densities
    (sec. 5.2.1) if both policies visited the states of the bank's trajectories. The thesis
    weights each KL by the trajectories of its own first policy, importance-sampled for a
    policy never run (sec. 5.2.2, :class:`BehaviourKernel`); the pooled sample is one
    fixed state distribution for every pair instead.

    What it adds: with one state sample for every pair, D_S = 2‖E(θ) − E(θ′)‖ for the
    embedding E of :func:`~bayesrl.models.divergence.behaviour_embedding` (exact for
    linear-Gaussian policies, the Hellinger form of the KL for softmax ones), a Euclidean
    distance, so K is an exponential (Matérn-1/2) kernel on E and positive definite for every
    set of policies, tried or not. No projection of the Gram matrix, no shrinkage of the
    candidates' cross-covariances and no importance weights are needed, the predictive
    variance is the GP's own, and q untried policies have a joint posterior (qLogNEI).

    The states: for a linear-Gaussian policy every real step of the bank, through the
    sufficient statistic Σ_s φ(s)φ(s)ᵀ (E(θ) = W L with L Lᵀ = Σ_s φφᵀ / 2σ²N, d numbers).
    For a softmax policy, whose E(θ) has |S| · A entries, at most ``max_states`` of them,
    drawn without replacement by a generator seeded from ``seed`` and the bank's size (so a
    run is reproducible) and the KL sum rescaled by |all| / |drawn|. The sample is drawn
    when the kernel is built; the BO loop builds one per refit, as the bank grows.

    Args:
        policy: the policy class whose action distributions define π_θ.
        bank: the observed policies' trajectories.
        alpha: the width α; fixed unless ``fit_alpha``.
        fit_alpha: whether α is a trainable hyper-parameter.
        max_states: the largest state sample of a softmax policy.
        seed: seed of the state sample.
        eps: ε of the smoothed root r_ε(x) = √(x + ε) − √ε inside D_S (as for
            :class:`BehaviourKernel`: the exponential kernel's derivative is unbounded
            where two policies coincide, and L-BFGS-B differentiates through it).
    """

    has_lengthscale = False

    def __init__(
        self,
        policy: Policy,
        bank: TrajectoryBank,
        alpha: float = 1.0,
        fit_alpha: bool = False,
        max_states: int = 1024,
        seed: int = 0,
        eps: float = DEFAULT_EPS,
        **kwargs: Any,
    ) -> None:
        super().__init__(**kwargs)
        if not (isinstance(max_states, int) and max_states > 0):
            raise ValueError(f"max_states must be a positive integer, got {max_states!r}")
        if not (math.isfinite(eps) and eps >= 0):
            raise ValueError(f"eps must be a non-negative finite number, got {eps!r}")
        if bank.n_policies == 0:
            raise ValueError("the pooled behaviour kernel needs a bank with at least one policy")
        self.policy = policy
        self.bank = bank
        self.eps = float(eps)
        states = bank.features[bank.mask]
        weight = 1.0
        self._factor: Tensor | None = None
        if isinstance(policy, LinearGaussianPolicy):
            values, vectors = torch.linalg.eigh(states.T @ states)
            scale = 2.0 * policy.noise_std**2 * bank.n_trajectories
            self._factor = vectors * torch.sqrt(values.clamp_min(0.0) / scale)
        elif states.shape[0] > max_states:
            generator = torch.Generator().manual_seed(int(seed) + bank.n_policies)
            keep = torch.randperm(states.shape[0], generator=generator)[:max_states]
            weight = states.shape[0] / max_states
            states = states[keep]
        #: The states S the KLs are summed over (all of them for a linear-Gaussian policy).
        self.states = states
        #: E(θ) of a softmax policy is multiplied by this, so that ‖ΔE‖² = KL_S: √(w / N).
        self.scale = math.sqrt(weight / bank.n_trajectories)
        self._register_alpha(alpha, fit_alpha)
        # The bank's embedding, centred on its mean (the centre of every distance), of the
        # policies it was built on (the bank may grow after the kernel is built).
        self._observed = bank.theta.clone()
        with torch.no_grad():
            observed = self.embed(self._observed)
        self._centre = observed.mean(dim=0)
        self._bank_embedding = observed - self._centre

    def embed(self, theta: Tensor) -> Tensor:
        """``... x d`` → ``... x e``, E(θ) with ‖E(θ) − E(θ′)‖² = KL_S(θ‖θ′)."""
        if self._factor is not None:
            weights = theta.reshape(*theta.shape[:-1], -1, self.policy.n_features)
            return (weights @ self._factor).reshape(*theta.shape[:-1], -1)
        return self.scale * behaviour_embedding(self.policy, theta, self.states)

    def _blocks(self, theta: Tensor) -> list[Tensor]:
        """E(θ) minus the bank's mean embedding, as row blocks: ``... x m x e`` — or, when the
        leading rows of ``theta`` are the bank's policies in bank order (the training inputs,
        which GPyTorch puts before the candidates of every batch), the cached ``n x e``
        matrix for them and the candidates' block. No gradient flows to rows served from
        the cache; they are the GP's data."""
        observed = self._observed
        n = observed.shape[0]
        lead = theta[..., :n, :]
        if theta.shape[-2] >= n and torch.equal(lead, observed.expand_as(lead)):
            rest = theta[..., n:, :]
            if rest.shape[-2] == 0:
                return [self._bank_embedding]
            return [self._bank_embedding, self.embed(rest) - self._centre]
        return [self.embed(theta) - self._centre]

    def distances(self, x1: Tensor, x2: Tensor, diag: bool = False) -> Tensor:
        """D_S = 2 r_ε(‖E(x1) − E(x2)‖²): ``... x n x m`` (or ``... x n`` with ``diag``).

        Computed block by block (:meth:`_blocks`), so that a batch of b candidates costs
        b embeddings, not b copies of the bank's."""
        batch = torch.broadcast_shapes(x1.shape[:-2], x2.shape[:-2])
        if diag:
            if x2 is x1 or torch.equal(x1, x2):
                squared = torch.zeros(*batch, x1.shape[-2], dtype=x1.dtype)
            else:
                e1 = torch.cat([b.expand(*batch, *b.shape[-2:]) for b in self._blocks(x1)], -2)
                e2 = torch.cat([b.expand(*batch, *b.shape[-2:]) for b in self._blocks(x2)], -2)
                squared = ((e1 - e2) ** 2).sum(-1)
        else:
            blocks1 = self._blocks(x1)
            blocks2 = blocks1 if x2 is x1 or torch.equal(x1, x2) else self._blocks(x2)
            rows = []
            for a in blocks1:
                row = []
                for b in blocks2:
                    block = (
                        (a**2).sum(-1)[..., :, None]
                        + (b**2).sum(-1)[..., None, :]
                        - 2.0 * a @ b.transpose(-1, -2)
                    )
                    row.append(block.expand(*batch, *block.shape[-2:]))
                rows.append(torch.cat(row, dim=-1))
            squared = torch.cat(rows, dim=-2)
        return 2.0 * (torch.sqrt(squared.clamp_min(0.0) + self.eps) - math.sqrt(self.eps))

    def median_distance(self) -> float:
        """The median D_S over pairs of the bank's distinct policies (NaN with fewer than
        two) when the kernel was built, for the median heuristic α = c / median (see
        :class:`BehaviourKernel`)."""
        n = self._observed.shape[0]
        if n < 2:
            return math.nan
        with torch.no_grad():
            d = self.distances(self._observed, self._observed)
        return float(d[torch.triu_indices(n, n, offset=1).unbind()].median())

    def forward(self, x1: Tensor, x2: Tensor, diag: bool = False, **params: Any) -> Tensor:
        return torch.exp(-self.alpha * self.distances(x1, x2, diag=diag))


def project_psd(gram: Tensor, floor: float) -> Tensor:
    """The symmetric matrix ``gram`` (``n x n``) with its eigenvalues clipped at ``floor``.

    The nearest (Frobenius) positive semi-definite matrix to ``gram``, lifted to have its
    smallest eigenvalue at least ``floor`` > 0 so that it can be factorised.
    """
    values, vectors = torch.linalg.eigh(gram)
    return (vectors * values.clamp_min(floor)) @ vectors.transpose(-1, -2)


def raise_diagonal(gram: Tensor, floor: float) -> Tensor:
    """``gram`` + s·I with s the (detached) amount lifting its smallest eigenvalue to ``floor``.

    The differentiable alternative to :func:`project_psd` while kernel hyper-parameters are
    fitted: only the smallest eigenvalue is computed, outside the autograd graph, so the
    gradient is that of ``gram`` itself.
    """
    lowest = torch.linalg.eigvalsh(gram.detach()).min()
    shift = (floor - lowest).clamp_min(0.0)
    return gram + shift * torch.eye(gram.shape[-1], dtype=gram.dtype)


def cross_covariance_shrinkage(cross: Tensor, chol: Tensor, floor: float) -> Tensor:
    """Per-candidate factors min(1, √((1 − f) / k*ᵀ(K + τI)⁻¹k*)) that make each joint
    covariance of the data and one candidate valid.

    Scaling a candidate's cross-covariances k* by its factor is the smallest uniform
    shrinkage that leaves at least the fraction f = ``floor`` of its (unit) prior variance
    unexplained by the data. It bounds the posterior mean by Cauchy–Schwarz,
    |k*ᵀ(K + τI)⁻¹y| ≤ √(yᵀ(K + τI)⁻¹y), and keeps the predictive variance at least f.

    Args:
        cross: ``... x m x n`` cross-covariances k* of m candidates with the n data points.
        chol: ``n x n`` lower Cholesky factor of K + τI (τ = noise / output scale).
        floor: f in (0, 1).

    Returns:
        ``... x m`` factors in (0, 1].
    """
    whitened = torch.linalg.solve_triangular(chol, cross.transpose(-1, -2), upper=False)
    explained = (whitened**2).sum(-2)
    cap = 1.0 - floor
    return torch.sqrt(cap / explained.clamp_min(cap))


class ModelBasedMean(Mean):
    """MBOA's mean β·m(θ) (sec. 5.2.3), in the GP's standardised output space.

    m(θ) = (1/N) Σ_j R̂(ξ_j), the mean return of N roll-outs of π_θ in the learned domain
    models (eq. 5.2), is supplied as ``model_returns``, a numpy function of a batch
    ``b x d`` of parameters (no gradient: it simulates sampled actions). With observed
    returns standardised as y_s = (y − μ)/σ, the mean is β (m(θ) − μ)/σ, so β = 1 trusts the
    simulator fully and β = 0 falls back to BOA's zero mean — the thesis's trade-off
    η = (1 − β) f + β g, with the GP's prior pulled towards the data mean rather than 0
    (unit-free). β is set by :func:`bayesrl.inference.return_gp.fit_model_based_beta`.

    Values at the training inputs are cached, since GPyTorch re-evaluates the mean there at
    every step of hyper-parameter fitting.
    """

    def __init__(
        self, model_returns: Callable[[np.ndarray], np.ndarray], beta: float = 1.0
    ) -> None:
        super().__init__()
        self.model_returns = model_returns
        self.beta = float(beta)
        self.shift = 0.0
        self.scale = 1.0
        self._cache: dict[bytes, float] = {}

    def simulated(self, x: Tensor) -> Tensor:
        """m(θ) in raw return units for ``... x d`` inputs, ``...`` (cached per θ)."""
        flat = x.detach().reshape(-1, x.shape[-1]).cpu().numpy().astype(np.float64)
        keys = [row.tobytes() for row in flat]
        missing = [i for i, key in enumerate(keys) if key not in self._cache]
        if missing:
            values = np.asarray(self.model_returns(flat[missing]), dtype=np.float64)
            for i, v in zip(missing, values, strict=True):
                self._cache[keys[i]] = float(v)
        out = torch.tensor([self._cache[k] for k in keys], dtype=x.dtype, device=x.device)
        return out.reshape(x.shape[:-1])

    def forward(self, x: Tensor) -> Tensor:
        return self.beta * (self.simulated(x) - self.shift) / self.scale


#: Gamma(concentration, rate) prior on the output scale of a ``ScaleKernel`` that has none:
#: BoTorch's classic default (``get_matern_kernel_with_gamma_prior``). Without it, maximum
#: likelihood can drive the output scale to ≈ 0 — every return explained by the mean and
#: i.i.d. noise — when a good model-based mean fits the returns (MBOA) or a fixed ρ is too
#: wide for the return surface (BOA, ρ = 1 on cart-pole); the posterior σ(θ) is then ≈ 0
#: everywhere and expected improvement stops exploring (docs/decisions.md).
OUTPUTSCALE_PRIOR = (2.0, 0.15)


def return_gp(
    train_X: Tensor,
    train_Y: Tensor,
    covar_module: Kernel,
    mean_module: Mean | None = None,
) -> SingleTaskGP:
    """The GP over policy returns: a ``SingleTaskGP`` with the given kernel and mean.

    Args:
        train_X: ``n x d`` evaluated policy parameters in [−1, 1]^d.
        train_Y: ``n x 1`` Monte-Carlo returns η̂(θ_i).
        covar_module: e.g. :func:`squared_exponential_kernel` or a
            ``ScaleKernel(BehaviourKernel(...))``.
        mean_module: ``None`` for BOA's zero mean, or a :class:`ModelBasedMean` (MBOA),
            whose standardisation constants are set here from the outcome transform.

    A ``ScaleKernel`` without an output-scale prior gets :data:`OUTPUTSCALE_PRIOR`.
    """
    if train_X.ndim != 2 or train_Y.shape != (train_X.shape[0], 1):
        raise ValueError(
            f"train_X must be n x d and train_Y n x 1, got {tuple(train_X.shape)} and "
            f"{tuple(train_Y.shape)}"
        )
    if isinstance(covar_module, ScaleKernel) and not any(
        name == "outputscale_prior" for name, *_ in covar_module.named_priors()
    ):
        covar_module.register_prior(
            "outputscale_prior",
            GammaPrior(*OUTPUTSCALE_PRIOR),
            lambda module: module.outputscale,
            lambda module, value: module._set_outputscale(value),
        )
    transform = Standardize(m=1)
    model = SingleTaskGP(
        train_X,
        train_Y,
        covar_module=covar_module,
        mean_module=mean_module if mean_module is not None else ZeroMean(),
        outcome_transform=transform,
    )
    base = covar_module.base_kernel if isinstance(covar_module, ScaleKernel) else covar_module
    if isinstance(base, BehaviourKernel) and torch.equal(
        train_X.to(base.bank.theta), base.bank.theta
    ):
        scale = covar_module if isinstance(covar_module, ScaleKernel) else None
        base.attach_noise(model.likelihood, scale)
    if isinstance(mean_module, ModelBasedMean):
        mean_module.shift = float(transform.means.squeeze())
        mean_module.scale = float(transform.stdvs.squeeze())
    return model
