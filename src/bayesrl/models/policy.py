"""The thesis's parametric policies, with one log-probability for numpy, torch and PyTensor.

Two families (thesis sec. 5.3.1, 6.4.1):

- :class:`SoftmaxPolicy`, the log-linear policy P(a | s, θ) ∝ exp(θ_a · φ(s)), optionally as
  several independent controllers sharing φ(s) (the planar arm's three joints);
- :class:`LinearGaussianPolicy`, a = θ · φ(s) + ε with ε ~ N(0, σ²) (cart-pole, ch. 5).

Each ``log_prob`` is written once against the array-API subset that numpy, torch (through
``array_api_compat``) and ``pytensor.tensor`` share, so roll-outs (numpy), BoTorch kernels
(torch autograd) and PyMC models (PyTensor graphs) evaluate the same expression. Parameters
are flat vectors ``... x d`` and broadcast against features ``... x n_features``: a batch of
P parameter vectors against a bank of N states is ``theta[:, None]`` with ``phi[None]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from types import ModuleType
from typing import Any

import array_api_compat
import numpy as np
from numpy.typing import NDArray

from bayesrl.envs.core import BatchedCore, Controller
from bayesrl.utils import FloatArray, check_positive_int


def array_namespace(*arrays: Any) -> Any:
    """The namespace of ``arrays``: ``pytensor.tensor`` for PyTensor variables, else the
    array-API namespace (``array_api_compat``) of numpy or torch arrays."""
    for a in arrays:
        if type(a).__module__.startswith("pytensor"):
            import pytensor.tensor as pt

            return pt
    return array_api_compat.array_namespace(*arrays)


def _is_pytensor(xp: ModuleType) -> bool:
    return xp.__name__.startswith("pytensor")


def one_hot(actions: Any, n: int, xp: Any, like: Any) -> Any:
    """``actions ... `` integers as ``... x n`` one-hot floats of the dtype of ``like``."""
    if _is_pytensor(xp):
        return xp.cast(xp.eq(actions[..., None], xp.arange(n)), like.dtype)
    return xp.astype(actions[..., None] == xp.arange(n), like.dtype)


def log_softmax(logits: Any, xp: Any) -> Any:
    """Numerically stable log-softmax over the last axis in namespace ``xp``."""
    shifted = logits - xp.max(logits, axis=-1, keepdims=True)
    return shifted - xp.log(xp.sum(xp.exp(shifted), axis=-1, keepdims=True))


def _check_last_dim(name: str, array: Any, expected: int, what: str) -> None:
    # PyTensor variables carry a static shape (None where unknown) in ``type.shape``.
    shape = tuple(getattr(getattr(array, "type", None), "shape", array.shape))
    if not shape or shape[-1] not in (expected, None):
        raise ValueError(f"{name} must have last dimension {expected} ({what}), got shape {shape}")


@dataclass(frozen=True)
class SoftmaxPolicy:
    """Log-linear (softmax) action selection, thesis eq. in sec. 5.3.1 and 6.4.1.

    P(a | s, θ) = exp(θ_a · φ(s)) / Σ_b exp(θ_b · φ(s)). With ``n_factors`` = K > 1 the action
    is a tuple of K independent choices, each with its own parameters and the shared φ(s),
    and the log-probability is the sum over the K controllers.

    The flat parameter vector has ``d = n_factors * n_actions * n_features`` entries, laid
    out as ``(factor, action, feature)`` in C order.

    Args:
        n_features: length of φ(s).
        n_actions: actions per controller.
        n_factors: number of independent controllers.

    >>> policy = SoftmaxPolicy(n_features=8, n_actions=2)
    >>> policy.dim
    16
    """

    n_features: int
    n_actions: int
    n_factors: int = 1

    def __post_init__(self) -> None:
        for name in ("n_features", "n_actions", "n_factors"):
            check_positive_int(name, getattr(self, name))
        if self.n_actions < 2:
            raise ValueError(f"n_actions must be at least 2, got {self.n_actions}")

    @property
    def dim(self) -> int:
        """Number of policy parameters d."""
        return self.n_factors * self.n_actions * self.n_features

    def unflatten(self, theta: Any) -> Any:
        """``... x d`` → ``... x n_factors x n_actions x n_features``."""
        _check_last_dim("theta", theta, self.dim, "policy parameters")
        shape = (*tuple(theta.shape[:-1]), self.n_factors, self.n_actions, self.n_features)
        return theta.reshape(shape)

    def log_probs(self, theta: Any, phi: Any) -> Any:
        """log P(· | s, θ) for every action: ``... x n_factors x n_actions``.

        Args:
            theta: ``... x d`` parameters (numpy, torch or PyTensor).
            phi: ``... x n_features`` features, broadcasting against ``theta``'s batch shape.
        """
        xp = array_namespace(theta, phi)
        _check_last_dim("phi", phi, self.n_features, "policy features")
        logits = xp.sum(self.unflatten(theta) * phi[..., None, None, :], axis=-1)
        return log_softmax(logits, xp)

    def log_prob(self, theta: Any, phi: Any, actions: Any) -> Any:
        """log P(a | s, θ), summed over controllers: shape = broadcast batch shape.

        Args:
            theta: ``... x d`` parameters.
            phi: ``... x n_features`` features.
            actions: integer actions, ``...`` (one controller) or ``... x n_factors``.
        """
        xp = array_namespace(theta, phi)
        table = self.log_probs(theta, phi)
        actions = self._factored(actions)
        return xp.sum(xp.sum(one_hot(actions, self.n_actions, xp, table) * table, axis=-1), axis=-1)

    def probs(self, theta: FloatArray, phi: FloatArray) -> FloatArray:
        """Action probabilities ``... x n_factors x n_actions`` (numpy)."""
        return np.exp(self.log_probs(np.asarray(theta), np.asarray(phi)))

    def grad_log_prob(
        self, theta: FloatArray, phi: FloatArray, actions: NDArray[Any]
    ) -> FloatArray:
        """∇_θ log P(a | s, θ) in closed form, ``... x d`` (numpy).

        For controller k: ∂/∂θ_{k,b} = (1[a_k = b] − P(b | s, θ_k)) φ(s).
        """
        theta, phi = np.asarray(theta, dtype=np.float64), np.asarray(phi, dtype=np.float64)
        p = self.probs(theta, phi)
        onehot = one_hot(self._factored(np.asarray(actions)), self.n_actions, np, p)
        grad = (onehot - p)[..., None] * phi[..., None, None, :]
        return grad.reshape((*grad.shape[:-3], self.dim))

    def sample(self, theta: FloatArray, phi: FloatArray, rng: np.random.Generator) -> NDArray[Any]:
        """Draw actions by inverse-CDF sampling; ``...`` or ``... x n_factors`` integers.

        Raises:
            ValueError: the probabilities are not finite (θ or φ(s) holds NaN or ±inf),
                where inverse-CDF sampling would silently return action 0.
        """
        p = self.probs(theta, phi)
        if not np.all(np.isfinite(p)):
            _raise_non_finite("SoftmaxPolicy.sample", theta, phi)
        u = rng.random(p.shape[:-1])[..., None]
        actions = np.minimum((np.cumsum(p, axis=-1) < u).sum(axis=-1), self.n_actions - 1)
        return actions[..., 0] if self.n_factors == 1 else actions

    def env_action(self, actions: NDArray[Any]) -> NDArray[Any]:
        """The action passed to the environment (the sampled indices themselves)."""
        return actions

    def _factored(self, actions: Any) -> Any:
        return actions[..., None] if self.n_factors == 1 else actions


@dataclass(frozen=True)
class LinearGaussianPolicy:
    """Linear-Gaussian control a = θ · φ(s) + ε, ε ~ N(0, σ² I) (thesis sec. 5.3.1).

    The flat parameter vector has ``d = action_dim * n_features`` entries, laid out as
    ``(action component, feature)``. The environment receives the sample clipped to
    [``low``, ``high``]; ``log_prob`` is the density of the unclipped sample, which is what
    policy-gradient and importance-sampling estimators need.

    Args:
        n_features: length of φ(s).
        action_dim: number of action components.
        noise_std: σ, the exploration noise ("a small noise parameter").
        low, high: bounds of the environment's action box.
    """

    n_features: int
    action_dim: int = 1
    noise_std: float = 0.1
    low: float = -math.inf
    high: float = math.inf

    def __post_init__(self) -> None:
        for name in ("n_features", "action_dim"):
            check_positive_int(name, getattr(self, name))
        if not (math.isfinite(self.noise_std) and self.noise_std > 0):
            raise ValueError(f"noise_std must be a positive finite number, got {self.noise_std!r}")
        if not self.low < self.high:
            raise ValueError(f"low must be below high, got low={self.low!r}, high={self.high!r}")

    @property
    def dim(self) -> int:
        """Number of policy parameters d."""
        return self.action_dim * self.n_features

    def mean(self, theta: Any, phi: Any) -> Any:
        """θ · φ(s), ``... x action_dim``."""
        xp = array_namespace(theta, phi)
        _check_last_dim("theta", theta, self.dim, "policy parameters")
        _check_last_dim("phi", phi, self.n_features, "policy features")
        weights = theta.reshape((*tuple(theta.shape[:-1]), self.action_dim, self.n_features))
        return xp.sum(weights * phi[..., None, :], axis=-1)

    def log_prob(self, theta: Any, phi: Any, actions: Any) -> Any:
        """log N(a; θ · φ(s), σ² I), summed over action components."""
        xp = array_namespace(theta, phi)
        z = (actions - self.mean(theta, phi)) / self.noise_std
        const = math.log(self.noise_std) + 0.5 * math.log(2.0 * math.pi)
        return xp.sum(-0.5 * z * z - const, axis=-1)

    def grad_log_prob(self, theta: FloatArray, phi: FloatArray, actions: FloatArray) -> FloatArray:
        """∇_θ log p(a | s, θ) = (a − θ·φ(s)) φ(s)ᵀ / σ², flattened to ``... x d`` (numpy)."""
        theta, phi = np.asarray(theta, dtype=np.float64), np.asarray(phi, dtype=np.float64)
        residual = (np.asarray(actions) - self.mean(theta, phi)) / self.noise_std**2
        grad = residual[..., None] * phi[..., None, :]
        return grad.reshape((*grad.shape[:-2], self.dim))

    def sample(self, theta: FloatArray, phi: FloatArray, rng: np.random.Generator) -> FloatArray:
        """a = θ · φ(s) + ε, ``... x action_dim`` (unclipped).

        Raises:
            ValueError: the mean θ · φ(s) is NaN (θ or φ(s) holds NaN, or inf times 0).
        """
        mu = self.mean(np.asarray(theta), np.asarray(phi))
        if np.any(np.isnan(mu)):
            _raise_non_finite("LinearGaussianPolicy.sample", theta, phi)
        return mu + self.noise_std * rng.standard_normal(mu.shape)

    def env_action(self, actions: FloatArray) -> FloatArray:
        """The sample clipped to the environment's action bounds."""
        return np.clip(actions, self.low, self.high)


Policy = SoftmaxPolicy | LinearGaussianPolicy


def _raise_non_finite(where: str, theta: Any, phi: Any) -> None:
    theta, phi = np.asarray(theta, dtype=np.float64), np.asarray(phi, dtype=np.float64)
    bad_theta, bad_phi = int(np.sum(~np.isfinite(theta))), int(np.sum(~np.isfinite(phi)))
    culprit = (
        f"theta holds {bad_theta} non-finite value(s) of {theta.size}"
        if bad_theta
        else f"phi holds {bad_phi} non-finite value(s) of {phi.size}"
        if bad_phi
        else "the logits overflow"
    )
    raise ValueError(f"{where}: the action distribution is not finite: {culprit}")


def parametric_controller(policy: Policy, theta: FloatArray, core: BatchedCore) -> Controller:
    """The stochastic policy π_θ as a controller (actions sampled, as the policy defines)."""
    theta = np.array(theta, dtype=np.float64)

    def act(obs: FloatArray, rng: np.random.Generator) -> NDArray[Any]:
        phi = core.features(obs)
        return policy.env_action(
            policy.sample(np.broadcast_to(theta, (len(obs), theta.size)), phi, rng)
        )

    return act


def policy_for(core: Any, noise_std: float = 0.1) -> Policy:
    """The thesis's policy class for a batched core's action space (sec. 5.3.1, 6.4.1).

    ``Discrete(n)`` → softmax over n actions; ``MultiDiscrete([n] * k)`` → k independent
    softmax controllers; ``Box`` → linear-Gaussian with σ = ``noise_std``, clipped to the box.
    """
    from gymnasium import spaces

    space = core.action_space
    if isinstance(space, spaces.Discrete):
        return SoftmaxPolicy(n_features=core.n_features, n_actions=int(space.n))
    if isinstance(space, spaces.MultiDiscrete):
        nvec = np.unique(space.nvec)
        if nvec.size != 1:
            raise ValueError(f"factored softmax needs equal action counts, got nvec={space.nvec}")
        return SoftmaxPolicy(
            n_features=core.n_features, n_actions=int(nvec[0]), n_factors=int(space.shape[0])
        )
    if isinstance(space, spaces.Box):
        low, high = float(np.min(space.low)), float(np.max(space.high))
        return LinearGaussianPolicy(
            n_features=core.n_features,
            action_dim=int(np.prod(space.shape)),
            noise_std=noise_std,
            low=low,
            high=high,
        )
    raise ValueError(f"no thesis policy class for action space {space!r}")
