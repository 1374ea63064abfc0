"""Least-Squares Policy Iteration (Lagoudakis & Parr 2003) on radial basis functions.

LSPI is the thesis's model-free value-function baseline (sec. 5.3.1): it alternates LSTDQ,
a least-squares fixed point of the Bellman equation of a policy's action values in a linear
architecture Q(s, a) = w · φ(s, a), with greedy policy improvement, reusing one growing set
of transitions for every policy. Here φ(s, a) is a constant plus Gaussian radial basis
functions on a grid over the observation, one copy per discrete action (the thesis placed
the centres to match its CMAC's tiling; it does not give the grid, so the defaults below are
ours). Experience is gathered in batches by the current greedy policy with ε-random actions,
the first batch fully random; after each batch LSPI is run to convergence on all
transitions seen so far, warm-started at the previous weights.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg
from gymnasium import spaces
from numpy.typing import NDArray

from bayesrl.envs.core import BatchedCore, Controller
from bayesrl.envs.rollout import ActFn, Trajectories, simulate
from bayesrl.errors import MemoryBudgetError
from bayesrl.policies.learners import Checkpoint, PolicySearchProblem
from bayesrl.utils import (
    FloatArray,
    IntArray,
    check_memory,
    check_nonnegative,
    check_positive,
    check_positive_int,
)

#: RBF activations below this (beyond ≈ 11.7 σ from the centre) are set to exactly 0.
RBF_FLOOR = 1e-30
#: Observations per block of :meth:`RBFBasis.state_features` (bounds its n x centres x d
#: temporary; the rows are independent, so the blocks give the same numbers).
FEATURE_BLOCK = 2048
Ranges = tuple[tuple[float, float], ...]


@dataclass(frozen=True)
class LSPISettings:
    """Settings of :func:`lspi`."""

    rbf_grid: int | tuple[int, ...] = 3
    """RBF centres per observation dimension: one int for every dimension, or one per dimension.

    The centres are the Cartesian product, so there are Π_d n_d of them."""
    rbf_width: float = 1.0
    """σ of every Gaussian RBF exp(−‖z − c‖² / (2σ²)), in normalised units.

    Each observation range maps to [−1, 1], so σ = 1 is the spacing of a 3-point grid."""
    observation_ranges: Ranges | None = None
    """(low, high) per observation dimension spanning the centres; None: the typical box.

    ``None`` uses the domain's :meth:`~bayesrl.envs.core.BatchedCore.typical_box`."""
    gamma: float = 0.99
    """Discount of LSTDQ's Bellman equation, a learning parameter distinct from problem.gamma.

    ``problem.gamma`` is the discount of the return being maximised, often 1, for which the
    LSTDQ system of a policy that never terminates is singular. The default is ours, above
    L&P's (docs/decisions.md)."""
    regularisation: float = 1.0
    """Ridge λ added to the diagonal of the LSTDQ matrix A (L&P's initialisation A₀ = δI).

    It keeps A invertible for features no sample has touched and damps the weights of
    rarely visited ones; a much smaller λ lets policy iteration cycle (docs/decisions.md)."""
    max_iterations: int = 20
    """Cap on policy iterations per solve (LSPI may cycle between policies)."""
    tolerance: float = 1e-3
    """A solve stops when ‖w_new − w‖ ≤ tolerance · ‖w_new‖."""
    episodes_per_solve: int = 5
    """Episodes simulated together with one exploration policy before the next solve."""
    max_samples: int = 100_000
    """Transitions kept for LSTDQ: the most recent ones once more were collected (ours).

    A memory bound: on the bicycle each transition holds two 244-long feature vectors."""
    epsilon: float = 0.2
    """Probability of a uniformly random action in exploration after the first batch.

    The first batch is fully random; 1 gives fully random exploration throughout."""
    epsilon_decay: float = 1.0
    """Factor applied to ε after every solve beyond the first."""
    epsilon_min: float = 0.0
    """Floor of the decayed ε."""
    box_actions: tuple[float, ...] = (-1.0, 0.0, 1.0)
    """Action levels per component of a Box action space (cart-pole: force −5, 0, +5 N).

    A k-dimensional :class:`~gymnasium.spaces.Box` uses their Cartesian product."""

    def __post_init__(self) -> None:
        grid = (self.rbf_grid,) if isinstance(self.rbf_grid, int) else self.rbf_grid
        if not grid or not all(
            isinstance(n, int) and not isinstance(n, bool) and n > 0 for n in grid
        ):
            raise ValueError(
                f"rbf_grid must be a positive integer or a non-empty tuple of them, "
                f"got {self.rbf_grid!r}"
            )
        check_positive("rbf_width", self.rbf_width)
        if not 0.0 <= self.gamma <= 1.0:
            raise ValueError(f"gamma must lie in [0, 1], got {self.gamma!r}")
        check_nonnegative("regularisation", self.regularisation)
        check_positive_int("max_iterations", self.max_iterations)
        check_nonnegative("tolerance", self.tolerance)
        check_positive_int("episodes_per_solve", self.episodes_per_solve)
        check_positive_int("max_samples", self.max_samples)
        for name in ("epsilon", "epsilon_decay", "epsilon_min"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} must lie in [0, 1], got {value!r}")
        levels = np.asarray(self.box_actions, dtype=np.float64)
        if levels.ndim != 1 or levels.size == 0 or not np.all(np.isfinite(levels)):
            raise ValueError(
                f"box_actions must be a non-empty tuple of finite floats, got {self.box_actions!r}"
            )
        if self.observation_ranges is not None:
            _check_ranges(self.observation_ranges)

    def ranges_for(self, core: BatchedCore) -> Ranges:
        """The observation ranges used on ``core`` (see :attr:`observation_ranges`)."""
        if self.observation_ranges is not None:
            ranges = self.observation_ranges
        else:
            try:
                low, high = core.typical_box()
            except ValueError as err:
                raise ValueError(f"observation_ranges must be given: {err}") from None
            ranges = tuple(zip(low.tolist(), high.tolist(), strict=True))
        if len(ranges) != core.observation_space.shape[0]:
            raise ValueError(
                f"observation_ranges must have one (low, high) pair per observation dimension "
                f"({core.observation_space.shape[0]}), got {len(ranges)}"
            )
        return ranges


def _check_ranges(ranges: Any) -> None:
    arr = np.asarray(ranges, dtype=np.float64)
    if (
        arr.ndim != 2
        or arr.shape[1] != 2
        or not np.all(np.isfinite(arr))
        or not np.all(arr[:, 0] < arr[:, 1])
    ):
        raise ValueError(
            f"observation_ranges must be finite (low, high) pairs with low < high, got {ranges!r}"
        )


class RBFBasis:
    """A constant plus Gaussian RBFs on a grid over the observation, copied per action.

    Each observation component is mapped to z_d = 2 (s_d − low_d) / (high_d − low_d) − 1, so
    its range becomes [−1, 1]; the centres c_j are the Cartesian product of ``grid[d]``
    equally spaced points on [−1, 1] per dimension (the midpoint 0 for one point). The state
    features are ψ(s) = (1, exp(−‖z − c_1‖² / (2σ²)), …, exp(−‖z − c_n‖² / (2σ²))), and
    φ(s, a) places ψ(s) in block a of |A| blocks and zeros elsewhere, as L&P's basis for
    the inverted pendulum.

    Args:
        ranges: ``obs_dim`` (low, high) pairs.
        grid: centres per dimension, one int for all or one per dimension.
        width: σ in the normalised units.
    """

    def __init__(self, ranges: Ranges, grid: int | tuple[int, ...], width: float) -> None:
        _check_ranges(ranges)
        bounds = np.asarray(ranges, dtype=np.float64)
        dim = len(bounds)
        counts = (grid,) * dim if isinstance(grid, int) else tuple(grid)
        if len(counts) != dim or any(n <= 0 for n in counts):
            raise ValueError(
                f"rbf_grid must be a positive int or {dim} positive ints, one per observation "
                f"dimension, got {grid!r}"
            )
        self.low = bounds[:, 0]
        self.high = bounds[:, 1]
        self.width = check_positive("rbf_width", width)
        axes = [np.linspace(-1.0, 1.0, n) if n > 1 else np.zeros(1) for n in counts]
        #: ``n_rbf x obs_dim`` centres in normalised units.
        self.centres: FloatArray = np.array(list(itertools.product(*axes)), dtype=np.float64)

    @property
    def n_rbf(self) -> int:
        """Number of RBFs (the constant excluded)."""
        return len(self.centres)

    @property
    def n_state_features(self) -> int:
        """Length of ψ(s): ``n_rbf + 1``."""
        return self.n_rbf + 1

    def state_features(self, obs: FloatArray) -> FloatArray:
        """ψ(s) for ``... x obs_dim`` observations: ``... x (n_rbf + 1)``, constant first."""
        z = 2.0 * (np.asarray(obs, dtype=np.float64) - self.low) / (self.high - self.low) - 1.0
        lead = z.shape[:-1]
        flat = z.reshape(-1, z.shape[-1])
        out = np.empty((len(flat), self.n_state_features))
        out[:, 0] = 1.0
        for start in range(0, len(flat), FEATURE_BLOCK):
            block = flat[start : start + FEATURE_BLOCK]
            sq = np.sum(np.square(block[:, None, :] - self.centres), axis=-1)
            rbf = np.exp(-sq / (2.0 * self.width**2))
            # Far-off centres would otherwise put subnormal floats into A, whose LU then runs
            # far slower (docs/decisions.md).
            rbf[rbf < RBF_FLOOR] = 0.0
            out[start : start + FEATURE_BLOCK, 1:] = rbf
        return out.reshape((*lead, self.n_state_features))

    def features(self, obs: FloatArray, actions: IntArray, n_actions: int) -> FloatArray:
        """φ(s, a) for ``n x obs_dim`` observations and ``n`` action indices.

        Returns:
            ``n x (n_rbf + 1) * n_actions``, ψ(s) in columns ``a * (n_rbf + 1)`` to
            ``(a + 1) * (n_rbf + 1) - 1``.
        """
        psi = self.state_features(obs)
        out = np.zeros((len(psi), n_actions, psi.shape[1]))
        out[np.arange(len(psi)), actions] = psi
        return out.reshape(len(psi), -1)


@dataclass(frozen=True)
class Transitions:
    """n transitions (s, a, r, s′) in state-feature form, the samples LSTDQ consumes.

    Attributes:
        features: ``n x m`` state features ψ(s).
        actions: ``n`` action indices a in [0, n_actions).
        rewards: ``n`` rewards r.
        next_features: ``n x m`` state features ψ(s′).
        terminal: ``n`` booleans, true where s′ is terminal: such a transition does not
            bootstrap from s′. Truncation at the time limit is not terminal, so the last
            transition of a truncated episode bootstraps from Q(s′, π(s′)).
    """

    features: FloatArray
    actions: IntArray
    rewards: FloatArray
    next_features: FloatArray
    terminal: NDArray[np.bool_]

    def __post_init__(self) -> None:
        n, m = self.features.shape
        for name, shape in (
            ("actions", (n,)),
            ("rewards", (n,)),
            ("next_features", (n, m)),
            ("terminal", (n,)),
        ):
            if getattr(self, name).shape != shape:
                raise ValueError(f"{name} has shape {getattr(self, name).shape}, expected {shape}")

    @property
    def n(self) -> int:
        """Number of transitions."""
        return len(self.actions)

    @classmethod
    def from_trajectories(cls, traj: Trajectories, basis: RBFBasis) -> Transitions:
        """The real steps of ``traj`` (actions recorded as indices) as transitions."""
        b, t = np.nonzero(traj.mask)
        last = t == traj.lengths[b] - 1
        return cls(
            features=basis.state_features(traj.observations[b, t]),
            actions=traj.actions[b, t].astype(np.int64),
            rewards=traj.rewards[b, t],
            next_features=basis.state_features(traj.observations[b, t + 1]),
            terminal=last & traj.terminated[b],
        )

    def tail(self, n: int) -> Transitions:
        """The last ``n`` transitions."""
        return Transitions(
            *(
                getattr(self, f)[-n:]
                for f in ("features", "actions", "rewards", "next_features", "terminal")
            )
        )

    def concatenate(self, other: Transitions) -> Transitions:
        """These transitions followed by ``other``'s."""
        return Transitions(
            *(
                np.concatenate([getattr(self, f), getattr(other, f)])
                for f in ("features", "actions", "rewards", "next_features", "terminal")
            )
        )


def greedy_actions(features: FloatArray, weights: FloatArray) -> IntArray:
    """argmax_a Q(s, a) = w_a · ψ(s), ties to the lowest index.

    Args:
        features: ``n x m`` state features ψ(s).
        weights: ``n_actions x m``, row a the block of w that multiplies ψ(s) in φ(s, a).

    Returns:
        ``n`` action indices.
    """
    return np.argmax(features @ weights.T, axis=1)


class _LSTDQSystem:
    """The policy-independent parts of LSTDQ on fixed transitions, shared by the iterations.

    With φ(s, a) block-sparse, Σ φ(s, a) φ(s, a)ᵀ is block-diagonal (block a = Σ over the
    transitions with action a of ψψᵀ) and b = Σ φ(s, a) r has block a = Σ ψ r; only the
    bootstrap term depends on the evaluated policy.
    """

    def __init__(
        self, samples: Transitions, n_actions: int, gamma: float, regularisation: float
    ) -> None:
        self.samples = samples
        self.n_actions = n_actions
        self.gamma = gamma
        m = samples.features.shape[1]
        self.m = m
        self.a0 = regularisation * np.eye(n_actions * m)
        self.b = np.zeros(n_actions * m)
        for a in range(n_actions):
            psi = samples.features[samples.actions == a]
            block = slice(a * m, (a + 1) * m)
            self.a0[block, block] += psi.T @ psi
            self.b[block] = psi.T @ samples.rewards[samples.actions == a]
        self.live = np.flatnonzero(~samples.terminal)

    def solve(self, next_actions: IntArray) -> FloatArray:
        """LSTDQ weights (``n_actions x m``) of the policy that takes ``next_actions`` in s′."""
        s, m, k = self.samples, self.m, self.n_actions
        A = self.a0.copy()
        pair = s.actions[self.live] * k + next_actions[self.live]
        for code in np.unique(pair):
            rows = self.live[pair == code]
            a, a_next = divmod(int(code), k)
            A[a * m : (a + 1) * m, a_next * m : (a_next + 1) * m] -= self.gamma * (
                s.features[rows].T @ s.next_features[rows]
            )
        return scipy.linalg.solve(A, self.b).reshape(k, m)


def lstdq(
    samples: Transitions,
    next_actions: IntArray,
    n_actions: int,
    gamma: float,
    regularisation: float = 0.0,
) -> FloatArray:
    """LSTDQ (Lagoudakis & Parr 2003, JMLR 4): the action values of one policy.

    Solves (A + λI) w = b with A = Σ φ(s, a) (φ(s, a) − γ φ(s′, π(s′)))ᵀ, b = Σ φ(s, a) r over
    the transitions, where φ(s′, π(s′)) = 0 when s′ is terminal.

    Args:
        samples: the transitions.
        next_actions: ``n`` action indices π(s′) of the evaluated policy in each s′.
        n_actions: number of discrete actions |A|.
        gamma: discount in [0, 1].
        regularisation: ridge λ ≥ 0.

    Returns:
        ``n_actions x m`` weights; Q^π(s, a) ≈ weights[a] · ψ(s).
    """
    return _LSTDQSystem(samples, n_actions, gamma, regularisation).solve(next_actions)


def policy_iteration(
    samples: Transitions,
    weights: FloatArray,
    gamma: float,
    regularisation: float,
    max_iterations: int,
    tolerance: float,
) -> tuple[FloatArray, int]:
    """LSPI's loop (Lagoudakis & Parr 2003): LSTDQ of the greedy policy until it settles.

    Args:
        samples: the transitions, reused by every iteration.
        weights: ``n_actions x m`` initial weights; their greedy policy is evaluated first.
        gamma: LSTDQ discount.
        regularisation: ridge λ.
        max_iterations: cap on LSTDQ solves.
        tolerance: stop when ‖w_new − w‖ ≤ tolerance · ‖w_new‖.

    Returns:
        The final weights and the number of LSTDQ solves made.
    """
    system = _LSTDQSystem(samples, len(weights), gamma, regularisation)
    iterations = 0
    while iterations < max_iterations:
        iterations += 1
        new = system.solve(greedy_actions(samples.next_features, weights))
        converged = np.linalg.norm(new - weights) <= tolerance * np.linalg.norm(new)
        weights = new
        if converged:
            break
    return weights, iterations


def action_table(core: BatchedCore, box_actions: tuple[float, ...]) -> NDArray[Any]:
    """The env actions behind LSPI's action indices: row i is the action of index i.

    ``Discrete(n, start)`` gives ``n`` integers; ``MultiDiscrete`` its joint actions
    (``n x k``, C order); a ``Box`` the Cartesian product of ``box_actions`` per component
    (``n x k`` floats).
    """
    space = core.action_space
    if isinstance(space, spaces.Discrete):
        return np.arange(int(space.n), dtype=np.int64) + int(space.start)
    if isinstance(space, spaces.MultiDiscrete):
        nvec = space.nvec.ravel().tolist()
        return np.array(list(itertools.product(*(range(n) for n in nvec))), dtype=np.int64)
    if isinstance(space, spaces.Box):
        levels = np.asarray(box_actions, dtype=np.float64)
        table = np.array(list(itertools.product(levels, repeat=space.shape[0])))
        if np.any((table < space.low) | (table > space.high)):
            raise ValueError(
                f"box_actions must lie in the action space [{space.low.tolist()}, "
                f"{space.high.tolist()}], got {box_actions!r}"
            )
        return table
    raise ValueError(f"LSPI needs a Discrete, MultiDiscrete or Box action space, got {space!r}")


def greedy_controller(basis: RBFBasis, weights: FloatArray, table: NDArray[Any]) -> Controller:
    """The deterministic policy greedy in Q(s, a) = weights[a] · ψ(s), as env actions."""
    weights = weights.copy()

    def act(obs: FloatArray, rng: np.random.Generator) -> NDArray[Any]:
        return table[greedy_actions(basis.state_features(obs), weights)]

    return act


def lspi_memory(
    settings: LSPISettings, core: BatchedCore, max_steps: int | None = None
) -> dict[str, float]:
    """Estimated bytes of LSPI's big arrays on ``core``, by name, before any is made.

    With m = Π n_d + 1 state features, k actions, B = ``episodes_per_solve`` · ``max_steps``
    transitions per batch and S = ``max_samples``: the LSTDQ matrix (k·m)² three times (the
    policy-independent part, its per-policy copy, the LU of the solve), the kept transitions'
    ψ(s) and ψ(s′) (S + B rows of m, twice during concatenation), the new batch's and the
    RBF temporary of one feature block.
    """
    grid = (settings.rbf_grid,) if isinstance(settings.rbf_grid, int) else settings.rbf_grid
    dim = core.observation_space.shape[0]
    counts = grid * dim if len(grid) == 1 else grid
    n_rbf = float(np.prod(np.asarray(counts, dtype=np.float64)))
    m = n_rbf + 1
    k = float(len(action_table(core, settings.box_actions)))
    batch = float(settings.episodes_per_solve * (max_steps or core.max_steps))
    kept = float(settings.max_samples)
    return {
        f"LSTDQ matrix ({int(k * m)} x {int(k * m)}, 3 copies)": 3 * (k * m) ** 2 * 8,
        f"kept transitions ({int(kept)} x 2 x {int(m)} features)": 2 * (kept + batch) * 2 * m * 8,
        f"RBF temporary ({FEATURE_BLOCK} x {int(n_rbf)} centres x {dim})": (
            FEATURE_BLOCK * n_rbf * dim * 8
        ),
    }


def lspi_memory_advice(core: BatchedCore) -> str:
    dim = core.observation_space.shape[0]
    return (
        f"lower lspi.rbf_grid (centres per dimension; {dim} observation dimensions here, so "
        "the centres number n^d), lspi.max_samples or lspi.episodes_per_solve"
    )


def lspi(
    problem: PolicySearchProblem, settings: LSPISettings, rng: np.random.Generator
) -> Iterator[Checkpoint]:
    """Least-Squares Policy Iteration (Lagoudakis & Parr 2003, JMLR 4:1107–1149).

    Episodes are simulated ``settings.episodes_per_solve`` at a time on ``problem.core``
    (up to ``problem.max_steps`` steps) by the ε-greedy policy of the current weights, the
    first batch fully random. After each batch, :func:`policy_iteration` runs on all
    transitions so far from the previous weights (zero at first). The checkpoint after each
    episode recommends the greedy policy of the latest weights, so within a batch it is the
    policy of the previous solve, the one that only used earlier episodes; before the first
    solve the zero weights make it the constant action of index 0.

    Settings and the problem are checked when :func:`lspi` is called (a ``ValueError``
    naming the field), not on the first checkpoint; so is the memory estimate
    :func:`lspi_memory` against :func:`~bayesrl.utils.memory_budget`
    (:class:`~bayesrl.errors.MemoryBudgetError` naming the settings to lower).

    Checkpoint ``info``: ``samples`` (transitions used by the latest solve),
    ``policy_iterations`` (its LSTDQ solves) and ``solves`` (solves so far).
    """
    core = problem.core
    ranges = settings.ranges_for(core)
    check_memory(
        f"lspi on {type(core).__name__}",
        lspi_memory(settings, core, problem.max_steps),
        lspi_memory_advice(core),
        MemoryBudgetError,
    )
    basis = RBFBasis(ranges, settings.rbf_grid, settings.rbf_width)
    table = action_table(core, settings.box_actions)
    return _lspi_loop(problem, settings, basis, table, rng)


def _lspi_loop(
    problem: PolicySearchProblem,
    settings: LSPISettings,
    basis: RBFBasis,
    table: NDArray[Any],
    rng: np.random.Generator,
) -> Iterator[Checkpoint]:
    n_actions = len(table)
    weights = np.zeros((n_actions, basis.n_state_features))
    controller = greedy_controller(basis, weights, table)
    samples: Transitions | None = None
    epsilon, iterations, solves, episodes = 1.0, 0, 0, 0
    while (batch := min(settings.episodes_per_solve, problem.episodes - episodes)) > 0:
        traj = simulate(
            problem.core,
            _explorer(basis, weights, table, epsilon),
            batch,
            rng,
            problem.max_steps,
        )
        for _ in range(batch - 1):
            episodes += 1
            yield Checkpoint(episodes, controller, _info(samples, iterations, solves))
        new = Transitions.from_trajectories(traj, basis)
        samples = new if samples is None else samples.concatenate(new)
        if samples.n > settings.max_samples:
            samples = samples.tail(settings.max_samples)
        weights, iterations = policy_iteration(
            samples,
            weights,
            settings.gamma,
            settings.regularisation,
            settings.max_iterations,
            settings.tolerance,
        )
        epsilon = max(settings.epsilon_min, settings.epsilon * settings.epsilon_decay**solves)
        solves += 1
        controller = greedy_controller(basis, weights, table)
        episodes += 1
        yield Checkpoint(episodes, controller, _info(samples, iterations, solves))


def _info(samples: Transitions | None, iterations: int, solves: int) -> dict[str, float]:
    return {
        "samples": float(0 if samples is None else samples.n),
        "policy_iterations": float(iterations),
        "solves": float(solves),
    }


def _explorer(basis: RBFBasis, weights: FloatArray, table: NDArray[Any], epsilon: float) -> ActFn:
    """``simulate``'s act function: ε-greedy in the weights, recording action indices."""
    n_actions = len(table)

    def act(
        rows: IntArray, obs: FloatArray, rng: np.random.Generator
    ) -> tuple[IntArray, NDArray[Any], FloatArray]:
        idx = greedy_actions(basis.state_features(obs), weights)
        explore = rng.random(len(rows)) < epsilon
        idx = np.where(explore, rng.integers(n_actions, size=len(rows)), idx)
        # The trajectories stay internal and their log-probabilities are never read.
        return idx, table[idx], np.zeros(len(rows))

    return act
