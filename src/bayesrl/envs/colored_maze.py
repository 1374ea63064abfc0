"""The coloured maze of thesis chapter 3 (sec. 3.6, fig. 3.3) and its MTRL task distribution.

## Description

A ``size × size`` grid whose cells are coloured uniformly at random with one of ``n_colors``
colours (micro-habitats). The agent starts in ``start`` and walks to the goal ``G``
(a food deposit); the episode ends when it reaches the goal. The transition function is known
to the agent; the reward is not: entering cell s′ pays r ~ N(w·q(s′), σ²) with σ known, where
q(s) holds 5·n bits, the one-hot colours of s and of its up, down, left and right neighbours
(an edge neighbour outside the grid gives an all-zero block: our convention). Rewards are
costs (negative): the objective is the least-cost path to the goal.

Domain 1 fixes the goal, and tasks differ in the colour weights w; domain 2 also draws the goal
cell per task. :class:`MTRLTaskDistribution` generates sequences of such tasks from a hidden
class structure (sec. 3.6): K classes (μ_c, Σ_c) drawn from a Normal-Inverse-Wishart, class
weights from a Dirichlet, then w_i ~ N(μ_c, Σ_c), and in domain 2 a goal cell from a class's
discretised Gaussian over (row, col).

## Action Space

``Discrete(4)``: 0 up (row − 1), 1 down (row + 1), 2 left (col − 1), 3 right (col + 1). A move
into the edge stays put.

## Observation Space

``Box(0, size − 1, (2,))``: the (row, col) of the agent, as floats.

## Rewards

w·q(s′) + σ·ε per step, ε ~ N(0, 1). :attr:`TabularMaze.expected_reward` is w·q(s) per cell.

## Starting State

``start``, default (0, 0).

## Arguments

``size`` (20), ``n_colors`` (8), ``weights`` (w, 5·n; default: every bit −0.2, so a step costs
about 1), ``goal`` (default the far corner), ``start`` ((0, 0)), ``sigma`` (0.1, our
assumption: the thesis says only "known variance"), ``layout_seed`` (0; the colour layout),
``max_steps`` (10 000: a time limit, not in the thesis, so that random walks end).

What this adds to Gymnasium: a tabular view (:class:`TabularMaze`, the transition table and
the per-cell feature matrix, like ``FrozenLake``'s ``P`` but as arrays for vectorised planning)
and the batched core shared by every environment of the library.
"""

from __future__ import annotations

import colorsys
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray
from scipy import stats
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from bayesrl.envs.core import Controller, CoreEnv, ScalarCore, StepResult, env_metadata
from bayesrl.envs.rendering import Canvas
from bayesrl.utils import (
    FloatArray,
    IntArray,
    check_nonnegative,
    check_positive,
    check_positive_int,
)

#: (d_row, d_col) of actions up, down, left, right.
MOVES: NDArray[np.int64] = np.array([[-1, 0], [1, 0], [0, -1], [0, 1]], dtype=np.int64)
#: The five cells whose colours make q(s): current, up, down, left, right.
NEIGHBOURHOOD: NDArray[np.int64] = np.array(
    [[0, 0], [-1, 0], [1, 0], [0, -1], [0, 1]], dtype=np.int64
)
NEIGHBOUR_NAMES = ("current", "up", "down", "left", "right")


def color_features(colors: NDArray[Any], n_colors: int) -> FloatArray:
    """The 5·n colour bits q(s) of every cell: ``size² x 5n``, row-major cells.

    Block d (current, up, down, left, right) of q(s) is the one-hot colour of that neighbour;
    a neighbour outside the grid gives an all-zero block.

    >>> q = color_features(np.array([[0, 1], [1, 0]]), n_colors=2)
    >>> q.shape
    (4, 10)
    >>> q[0].reshape(5, 2).tolist()  # cell (0, 0): itself colour 0, no up, down 1, no left, right 1
    [[1.0, 0.0], [0.0, 0.0], [0.0, 1.0], [0.0, 0.0], [0.0, 1.0]]
    """
    colors = np.asarray(colors)
    if colors.ndim != 2 or colors.shape[0] != colors.shape[1]:
        raise ValueError(f"colors must be a square 2-d array, got shape {colors.shape}")
    if colors.size and (colors.min() < 0 or colors.max() >= n_colors):
        raise ValueError(
            f"colors must lie in [0, {n_colors - 1}], got range [{colors.min()}, {colors.max()}]"
        )
    size = colors.shape[0]
    rows, cols = np.divmod(np.arange(size * size), size)
    q = np.zeros((size * size, 5, n_colors))
    for d, (dr, dc) in enumerate(NEIGHBOURHOOD):
        r, c = rows + dr, cols + dc
        inside = (r >= 0) & (r < size) & (c >= 0) & (c < size)
        q[np.flatnonzero(inside), d, colors[r[inside], c[inside]]] = 1.0
    return q.reshape(size * size, 5 * n_colors)


def transition_table(size: int) -> IntArray:
    """Deterministic next cell of every (cell, action): ``size² x 4``; edges stay put."""
    rows, cols = np.divmod(np.arange(size * size), size)
    r = np.clip(rows[:, None] + MOVES[None, :, 0], 0, size - 1)
    c = np.clip(cols[:, None] + MOVES[None, :, 1], 0, size - 1)
    return (r * size + c).astype(np.int64)


@dataclass(frozen=True)
class TabularMaze:
    """The tabular view of one coloured maze, for planning (value iteration, sec. 3.5).

    Attributes:
        size: grid side.
        n_colors: n.
        colors: ``size x size`` colour of each cell.
        features: ``size² x 5n`` q(s) per cell (:func:`color_features`).
        next_state: ``size² x 4`` deterministic transitions (:func:`transition_table`).
        start: start cell index (row-major).
        goal: goal cell index.
    """

    size: int
    n_colors: int
    colors: IntArray
    features: FloatArray
    next_state: IntArray
    start: int
    goal: int

    @classmethod
    def from_colors(cls, colors: NDArray[Any], n_colors: int, start: int, goal: int) -> TabularMaze:
        colors = np.asarray(colors, dtype=np.int64)
        size = colors.shape[0]
        for name, cell in (("start", start), ("goal", goal)):
            if not 0 <= cell < size * size:
                raise ValueError(
                    f"{name} must be a cell index in [0, {size * size - 1}], got {cell!r}"
                )
        return cls(
            size=size,
            n_colors=n_colors,
            colors=colors,
            features=color_features(colors, n_colors),
            next_state=transition_table(size),
            start=int(start),
            goal=int(goal),
        )

    @property
    def n_states(self) -> int:
        return self.size * self.size

    def expected_reward(self, weights: FloatArray) -> FloatArray:
        """w·q(s) for every cell: the mean reward of entering it, ``size²``."""
        return self.features @ np.asarray(weights, dtype=float)

    def cell(self, row: int, col: int) -> int:
        return int(row) * self.size + int(col)

    def coordinates(self, cell: int | IntArray) -> IntArray:
        """(row, col) of cell indices: ``... x 2``."""
        return np.stack(np.divmod(np.asarray(cell), self.size), axis=-1).astype(np.int64)


def random_colors(size: int, n_colors: int, rng: np.random.Generator) -> IntArray:
    """A layout with every cell coloured uniformly from n colours (sec. 3.6)."""
    return rng.integers(0, n_colors, size=(size, size)).astype(np.int64)


class ColoredMazeCore(ScalarCore):
    """A batch of agents in one coloured maze (one task: colours, w, goal).

    State and observation: ``batch x 2`` (row, col) floats. Policy features φ(s) are the 5·n
    colour bits q(s) (:func:`color_features`).
    """

    observation_names: ClassVar[tuple[str, ...]] = ("row", "col")

    name: ClassVar[str] = "maze"

    def __init__(
        self,
        size: int = 20,
        n_colors: int = 8,
        weights: Sequence[float] | FloatArray | None = None,
        goal: tuple[int, int] | None = None,
        start: tuple[int, int] = (0, 0),
        sigma: float = 0.1,
        layout_seed: int = 0,
        colors: NDArray[Any] | None = None,
        max_steps: int = 10_000,
    ) -> None:
        self.size = check_positive_int("size", size)
        if self.size < 2:
            raise ValueError(f"size must be at least 2, got {size!r}")
        self.n_colors = check_positive_int("n_colors", n_colors)
        self.sigma = check_nonnegative("sigma", sigma)
        self.max_steps = check_positive_int("max_steps", max_steps)
        dim = 5 * self.n_colors
        w = np.full(dim, -0.2) if weights is None else np.asarray(weights, dtype=float)
        if w.shape != (dim,) or not np.all(np.isfinite(w)):
            raise ValueError(
                f"weights must be {dim} finite numbers (5 * n_colors), got shape {w.shape}"
            )
        self.weights = w
        if colors is None:
            colors = random_colors(self.size, self.n_colors, np.random.default_rng(layout_seed))
        colors = np.asarray(colors)
        if colors.shape != (self.size, self.size):
            raise ValueError(
                f"colors must have shape ({self.size}, {self.size}), got {colors.shape}"
            )
        goal = (self.size - 1, self.size - 1) if goal is None else goal
        for name, (r, c) in (("start", start), ("goal", goal)):
            if not (0 <= r < self.size and 0 <= c < self.size):
                raise ValueError(
                    f"{name} must be a (row, col) inside the {self.size}x{self.size}"
                    f" grid, got {(r, c)!r}"
                )
        if tuple(start) == tuple(goal):
            raise ValueError(f"goal must differ from start, both are {tuple(goal)!r}")
        self.maze = TabularMaze.from_colors(
            colors,
            self.n_colors,
            start=start[0] * self.size + start[1],
            goal=goal[0] * self.size + goal[1],
        )
        self._mean_reward = self.maze.expected_reward(w)
        # The tables as Python lists for the single-system step.
        self._next_one: list[list[int]] = self.maze.next_state.tolist()
        self._mean_one: list[float] = self._mean_reward.tolist()
        self.n_features = dim
        self.observation_space = spaces.Box(0.0, float(self.size - 1), shape=(2,), dtype=np.float64)
        self.action_space = spaces.Discrete(4)

    def reset(self, n: int, rng: np.random.Generator) -> FloatArray:
        return np.tile(self.maze.coordinates(self.maze.start).astype(float), (n, 1))

    def _cells(self, obs: FloatArray) -> IntArray:
        rc = np.asarray(obs).astype(np.int64)
        return rc[..., 0] * self.size + rc[..., 1]

    def step(self, state: FloatArray, action: NDArray[Any], rng: np.random.Generator) -> StepResult:
        nxt = self.maze.next_state[self._cells(state), np.asarray(action, dtype=np.int64)]
        noise = rng.standard_normal(len(nxt)) if self.sigma > 0 else np.zeros(len(nxt))
        reward = self._mean_reward[nxt] + self.sigma * noise
        return StepResult(
            state=self.maze.coordinates(nxt).astype(float),
            reward=reward,
            terminated=nxt == self.maze.goal,
        )

    def observe(self, state: FloatArray) -> FloatArray:
        return np.asarray(state, dtype=float).copy()

    def features(self, obs: FloatArray) -> FloatArray:
        return self.maze.features[self._cells(obs)]

    def terminal(self, obs: FloatArray) -> NDArray[np.bool_]:
        return np.asarray(self._cells(obs) == self.maze.goal)

    def reference_controller(self) -> Controller:
        """:func:`shortest_path_controller`: the least-cost path under the true weights."""
        return shortest_path_controller(self)

    # -- one system: table look-ups on Python lists, the same draws as ``step`` -----------

    render_fps: ClassVar[int] = 10

    def reset_one(self, rng: np.random.Generator) -> tuple[float, float]:
        row, col = self.reset(1, rng)[0].tolist()
        return row, col

    def step_one(
        self, state: tuple[float, float], action: Any, rng: np.random.Generator
    ) -> tuple[tuple[float, float], float, bool]:
        size = self.size
        nxt = self._next_one[int(state[0]) * size + int(state[1])][action]
        noise = rng.standard_normal() if self.sigma > 0 else 0.0
        reward = self._mean_one[nxt] + self.sigma * noise
        row, col = divmod(nxt, size)
        return (float(row), float(col)), reward, nxt == self.maze.goal

    def palette(self) -> list[tuple[int, int, int]]:
        """One RGB colour per maze colour: hues evenly spaced around the colour wheel."""
        n = self.n_colors
        return [
            tuple(round(255 * c) for c in colorsys.hsv_to_rgb(i / n, 0.45, 0.95))  # type: ignore[misc]
            for i in range(n)
        ]

    def frame(self, state: FloatArray, path: FloatArray | None = None) -> NDArray[np.uint8]:
        """The coloured cells (:meth:`palette`), the start (black ring), the goal (dark red
        square), the agent's path (black line) and the agent (black disc)."""
        cell = max(6, min(32, 640 // self.size))
        side = cell * self.size
        # World units are cells: (col, −row) puts row 0 on top.
        canvas = Canvas(side, side, scale=cell, anchor=(0.0, 0.0))
        palette = self.palette()
        for (r, c), colour in np.ndenumerate(self.maze.colors):
            canvas.rect_px(c * cell, r * cell, cell, cell, palette[colour])

        def centre(row: float, col: float) -> tuple[float, float]:
            return col + 0.5, -(row + 0.5)

        start_r, start_c = divmod(self.maze.start, self.size)
        goal_r, goal_c = divmod(self.maze.goal, self.size)
        canvas.circle(centre(start_r, start_c), cell * 0.4, (0, 0, 0), filled=False)
        inset = max(1, cell // 6)
        canvas.rect_px(
            goal_c * cell + inset, goal_r * cell + inset, cell - 2 * inset, cell - 2 * inset,
            (140, 20, 20),
        )  # fmt: skip
        if path is not None and len(path) > 1:
            canvas.polyline([centre(r, c) for r, c in path[:, :2]], (0, 0, 0), max(1, cell // 8))
        canvas.circle(centre(float(state[0]), float(state[1])), cell * 0.3, (0, 0, 0))
        return canvas.to_array()


# ------------------------------------------------------------------ exact planning


def value_iteration(
    next_state: IntArray,
    reward: FloatArray,
    goal: int,
    gamma: float = 1.0,
    tol: float = 1e-9,
    max_iter: int = 100_000,
    values: FloatArray | None = None,
) -> FloatArray:
    """V(s) = max_a [R(s′) + γ V(s′)], s′ = next_state[s, a], V(goal) = 0 (terminal).

    Vectorised Bellman sweeps over the ``n_states x n_actions`` table until the largest change
    is below ``tol``. With γ = 1 every reward must be negative (else no fixed point exists).

    >>> nxt = np.array([[1, 0], [2, 0], [2, 1]])  # a 3-cell corridor, actions right/left
    >>> value_iteration(nxt, np.array([-1.0, -1.0, -1.0]), goal=2).tolist()
    [-2.0, -1.0, 0.0]
    """
    reward = np.asarray(reward, dtype=float)
    if gamma >= 1.0 and np.any(reward >= 0):
        raise ValueError("undiscounted value iteration needs negative rewards everywhere")
    v = np.zeros(len(reward)) if values is None else np.array(values, dtype=float)
    v[goal] = 0.0
    r_next = reward[next_state]
    for _ in range(max_iter):
        new = np.max(r_next + gamma * v[next_state], axis=1)
        new[goal] = 0.0
        if np.max(np.abs(new - v)) < tol:
            return new
        v = new
    raise RuntimeError(f"value iteration did not converge in {max_iter} sweeps")


def reverse_graph(next_state: IntArray) -> tuple[IntArray, IntArray]:
    """(rows, cols) of the edges s′ → s of the reversed transition graph (self-loops dropped)."""
    n, n_actions = next_state.shape
    src = np.repeat(np.arange(n), n_actions)
    dst = next_state.reshape(-1)
    keep = src != dst
    return dst[keep], src[keep]


def shortest_path_values(
    next_state: IntArray,
    cost: FloatArray,
    goal: int,
    edges: tuple[IntArray, IntArray] | None = None,
) -> FloatArray:
    """V(s) = −(least total cost of the cells entered on the way from s to ``goal``).

    Dijkstra from the goal over the reversed graph, edge s → s′ weighted by cost(s′) > 0: the
    fixed point of :func:`value_iteration` with γ = 1 and R = −cost.
    """
    cost = np.asarray(cost, dtype=float)
    if not np.all(cost > 0):
        bad = cost[~(cost > 0)][:3].tolist()
        raise ValueError(f"shortest paths need positive finite costs, got {bad}")
    rows, cols = reverse_graph(next_state) if edges is None else edges
    n = len(cost)
    # Edge s′ → s in the reversed graph carries the cost of entering s′ (its row).
    graph = csr_matrix((np.asarray(cost)[rows], (rows, cols)), shape=(n, n))
    return -np.asarray(dijkstra(graph, directed=True, indices=goal), dtype=float)


def shortest_path_controller(core: ColoredMazeCore) -> Controller:
    """The least-cost controller of a maze core (it knows the true w): obs → greedy actions.

    The coloured maze's reference controller.
    """
    maze = core.maze
    reward = np.minimum(maze.expected_reward(core.weights), -1e-3)
    values = shortest_path_values(maze.next_state, -reward, maze.goal)
    nxt = maze.next_state
    best = np.argmax(reward[nxt] + values[nxt], axis=1)

    def controller(obs: FloatArray, rng: np.random.Generator | None = None) -> IntArray:
        rc = np.asarray(obs).astype(np.int64)
        return np.asarray(best[rc[:, 0] * maze.size + rc[:, 1]], dtype=np.int64)

    return controller


def optimal_return(task: MazeTask) -> float:
    """The expected return of the least-cost path of the true task from its start."""
    values = shortest_path_values(
        task.maze.next_state, -task.maze.expected_reward(task.weights), task.maze.goal
    )
    return float(values[task.maze.start])


class ColoredMazeEnv(CoreEnv):
    """Coloured maze (ch. 3): reach the goal at least colour cost, r ~ N(w·q(s′), σ²).

    ``bayesrl/ColoredMaze-v0``; the module docstring has the full specification.
    ``render_mode`` is ``None``, ``"rgb_array"`` or ``"human"``.
    """

    metadata = env_metadata(ColoredMazeCore)

    def __init__(self, render_mode: str | None = None, **kwargs: Any) -> None:
        super().__init__(ColoredMazeCore(**kwargs), render_mode)


# ----------------------------------------------------------------------------- task generator


@dataclass(frozen=True)
class MazeTask:
    """One MDP of the MTRL sequence.

    Attributes:
        maze: the tabular view (colours, features, transitions, start, goal).
        weights: the true colour weights w (5·n).
        true_class: the generating class index (for evaluation only; agents never see it).
        sigma: the known reward noise σ.
    """

    maze: TabularMaze
    weights: FloatArray
    true_class: int
    sigma: float

    def core(self, max_steps: int = 10_000) -> ColoredMazeCore:
        """The batched core of this task."""
        m = self.maze
        return ColoredMazeCore(
            size=m.size,
            n_colors=m.n_colors,
            weights=self.weights,
            goal=tuple(m.coordinates(m.goal).tolist()),
            start=tuple(m.coordinates(m.start).tolist()),
            sigma=self.sigma,
            colors=m.colors,
            max_steps=max_steps,
        )


def discretised_goal_pmf(
    size: int, mean: FloatArray, var: FloatArray, exclude: int | None = None
) -> FloatArray:
    """A Gaussian over (row, col), diagonal variances ``var``, discretised to the cells.

    P(cell) ∝ N((row, col); mean, diag(var)) at the cell centres, ``exclude`` (the start)
    set to zero, normalised over the grid. Vectorised over leading axes of ``mean``/``var``
    (``... x 2`` → ``... x size²``).
    """
    mean = np.asarray(mean, dtype=float)
    var = np.asarray(var, dtype=float)
    rows, cols = np.divmod(np.arange(size * size), size)
    grid = np.stack([rows, cols], axis=-1).astype(float)
    d = grid - mean[..., None, :]
    logp = -0.5 * np.sum(d**2 / var[..., None, :], axis=-1)
    if exclude is not None:
        logp[..., exclude] = -np.inf
    logp = logp - logp.max(axis=-1, keepdims=True)
    p = np.exp(logp)
    return np.asarray(p / p.sum(axis=-1, keepdims=True))


@dataclass(frozen=True)
class TrueClass:
    """A generating class: w ~ N(mean, cov); in domain 2 the goal's Gaussian over (row, col)."""

    mean: FloatArray
    cov: FloatArray
    goal_mean: FloatArray | None = None
    goal_var: FloatArray | None = None


@dataclass
class MTRLTaskDistribution:
    """The MTRL generator of sec. 3.6: tasks from a hidden class structure.

    K classes are drawn once (at construction, from ``seed``): Σ_c ~ IW(ψ·I, ν),
    μ_c | Σ_c ~ N(μ₀·1, Σ_c / κ₀) (a Normal-Inverse-Wishart over (μ_c, Σ_c)), class weights
    from a symmetric Dirichlet(``weight_concentration``). In domain 2 each class also gets a
    goal Gaussian: its mean uniform in the grid, its per-axis variance
    ``goal_spread``² · Inv-Gamma(3, 2) (our assumption: the thesis says only that classes are
    "biased to have the goal location distributed around a fixed location").
    :meth:`sample_tasks` then draws tasks: a class c ~ Categorical(weights), w ~ N(μ_c, Σ_c),
    a fresh random colour layout, and in domain 2 a goal cell from the class's discretised
    Gaussian (never the start).

    Every class mean and every task's w is drawn so that w·q < 0 for all q (the maze's
    "costs are negative rewards"): a draw that can give w·q ≥ 0 in some cell (edge cells
    included) is redrawn (at most 1000 times), so the NIW and the class Gaussians are
    truncated to that set (our assumption).

    Args:
        domain: 1 (fixed goal) or 2 (the goal varies per task).
        size: grid side (20 or 30 in the thesis).
        n_colors: n (8).
        n_classes: K (4).
        mean_loc: μ₀, the NIW mean of every bit (−0.6: a step costs about 3 on average, and
            the class means spread the colours' costs from about 0 to 6 per step).
        kappa: κ₀ of the NIW (a small κ₀ spreads the class means).
        iw_scale: ψ of the IW scale matrix ψ·I.
        iw_dof: ν − D of the IW (ν = D + ``iw_dof``; must be > 1 so E[Σ] exists).
        sigma: σ of the reward noise.
        goal_spread: the typical per-axis standard deviation of a class's goal Gaussian (cells).
        seed: the class structure's seed.
    """

    domain: Literal[1, 2] = 1
    size: int = 20
    n_colors: int = 8
    n_classes: int = 4
    mean_loc: float = -0.6
    kappa: float = 0.08
    iw_scale: float = 0.02
    iw_dof: float = 3.0
    sigma: float = 0.1
    goal_spread: float = 1.5
    weight_concentration: float = 5.0
    seed: int = 0
    classes: list[TrueClass] = field(init=False)
    class_weights: FloatArray = field(init=False)

    def __post_init__(self) -> None:
        if self.domain not in (1, 2):
            raise ValueError(f"domain must be 1 or 2, got {self.domain!r}")
        check_positive_int("size", self.size)
        check_positive_int("n_colors", self.n_colors)
        check_positive_int("n_classes", self.n_classes)
        check_positive("kappa", self.kappa)
        check_positive("iw_scale", self.iw_scale)
        check_positive("goal_spread", self.goal_spread)
        check_positive("weight_concentration", self.weight_concentration)
        check_nonnegative("sigma", self.sigma)
        if not self.iw_dof > 1:
            raise ValueError(f"iw_dof must be > 1 (so that E[Σ] exists), got {self.iw_dof!r}")
        rng = np.random.default_rng(self.seed)
        dim = self.dim
        iw = stats.invwishart(df=dim + self.iw_dof, scale=self.iw_scale * np.eye(dim))
        self.classes = []
        for _ in range(self.n_classes):
            for _ in range(1000):
                cov = np.atleast_2d(iw.rvs(random_state=rng))
                mean = rng.multivariate_normal(np.full(dim, self.mean_loc), cov / self.kappa)
                if self._all_negative(mean):
                    break
            else:
                raise RuntimeError(
                    f"the NIW puts almost no mass on all-negative class means; lower mean_loc "
                    f"({self.mean_loc}) or raise kappa ({self.kappa})"
                )
            goal_mean = goal_var = None
            if self.domain == 2:
                goal_mean = rng.uniform(0, self.size - 1, size=2)
                goal_var = self.goal_spread**2 * stats.invgamma(3.0, scale=2.0).rvs(
                    size=2, random_state=rng
                )
            self.classes.append(TrueClass(mean, cov, goal_mean, goal_var))
        self.class_weights = rng.dirichlet(np.full(self.n_classes, self.weight_concentration))

    def _all_negative(self, w: FloatArray) -> bool:
        """w·q < 0 for every q, edge cells included.

        A neighbour block can be absent (all-zero) at an edge, so the bound is the current
        block's largest weight plus the positive parts of the four neighbour blocks' largest.
        """
        block_max = w.reshape(5, self.n_colors).max(axis=1)
        return bool(block_max[0] + np.sum(np.maximum(block_max[1:], 0.0)) < 0)

    @property
    def dim(self) -> int:
        """D = 5·n, the length of w."""
        return 5 * self.n_colors

    @property
    def start(self) -> int:
        return 0

    @property
    def fixed_goal(self) -> int:
        """Domain 1's goal: the corner opposite the start."""
        return self.size * self.size - 1

    def sample_weights(self, c: int, rng: np.random.Generator) -> FloatArray:
        """w ~ N(μ_c, Σ_c), redrawn until every expected reward w·q is negative."""
        cls = self.classes[c]
        for _ in range(1000):
            w = rng.multivariate_normal(cls.mean, cls.cov)
            if self._all_negative(w):
                return w
        raise RuntimeError(
            f"class {c} puts almost no mass on all-negative rewards; lower mean_loc "
            f"({self.mean_loc}) or iw_scale ({self.iw_scale})"
        )

    def sample_tasks(
        self, n: int, rng: np.random.Generator, classes: Sequence[int] | None = None
    ) -> list[MazeTask]:
        """``n`` tasks; ``classes`` restricts the class draw to those indices (renormalised).

        Restricting lets an experiment hold a class out of training and test on it alone
        (negative transfer).
        """
        allowed = np.arange(self.n_classes) if classes is None else np.asarray(classes)
        if allowed.size == 0 or allowed.min() < 0 or allowed.max() >= self.n_classes:
            raise ValueError(
                f"classes must be indices in [0, {self.n_classes - 1}], got {classes!r}"
            )
        p = self.class_weights[allowed] / self.class_weights[allowed].sum()
        tasks = []
        for _ in range(n):
            c = int(rng.choice(allowed, p=p))
            w = self.sample_weights(c, rng)
            colors = random_colors(self.size, self.n_colors, rng)
            goal = self.fixed_goal
            if self.domain == 2:
                cls = self.classes[c]
                assert cls.goal_mean is not None and cls.goal_var is not None
                pmf = discretised_goal_pmf(
                    self.size, cls.goal_mean, cls.goal_var, exclude=self.start
                )
                goal = int(rng.choice(self.size * self.size, p=pmf))
            maze = TabularMaze.from_colors(colors, self.n_colors, start=self.start, goal=goal)
            tasks.append(MazeTask(maze=maze, weights=w, true_class=c, sigma=self.sigma))
        return tasks
