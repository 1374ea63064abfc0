"""OLPOMDP, the online policy-gradient baseline of the thesis (sec. 5.3.1).

Baxter, Bartlett & Weaver (2001), "Experiments with infinite-horizon, policy-gradient
estimation" (JAIR 15), Algorithm OLPOMDP: a stochastic-gradient ascent on the parameters θ
of a stochastic policy that updates θ after every step from an eligibility trace of
log-likelihood gradients. As in the thesis, it searches the same policy class as the BO
algorithms, ``problem.policy`` (softmax or linear-Gaussian on the thesis's features φ(s)),
in the same box [−1, 1]^d. :func:`team_olpomdp_episode` is the chapter-4 baseline: one
independent log-linear policy per unit of a battle team.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from bayesrl.envs.battle import N_ACTION_FEATURES, BattleCore
from bayesrl.envs.core import BatchedCore
from bayesrl.models.policy import Policy, parametric_controller
from bayesrl.policies.learners import Checkpoint, PolicySearchProblem
from bayesrl.utils import FloatArray, check_positive

#: Half-width of the thesis's policy search box [−1, 1]^d.
BOX = 1.0


@dataclass(frozen=True)
class OLPOMDPSettings:
    """Settings of :func:`olpomdp`. Defaults are ours (the thesis gives none)."""

    step_size: float = 1e-3
    """α, the step size of θ ← θ + α r_{t+1} z_{t+1}.

    Constant, as in Baxter et al.'s experiments."""
    trace_decay: float = 0.95
    """β ∈ [0, 1), the decay of the eligibility trace z ← β z + ∇_θ log π(a_t | s_t, θ).

    Larger β lowers the bias of the gradient estimate and raises its variance."""

    def __post_init__(self) -> None:
        check_positive("step_size", self.step_size)
        if not 0.0 <= self.trace_decay < 1.0:
            raise ValueError(f"trace_decay must lie in [0, 1), got {self.trace_decay!r}")


@dataclass(frozen=True)
class EpisodeResult:
    """The outcome of one OLPOMDP episode.

    Attributes:
        theta: ``d`` parameters after the episode's updates.
        ret: the episode's return Σ_t γ^t r_{t+1}.
        steps: number of steps taken.
    """

    theta: FloatArray
    ret: float
    steps: int


def olpomdp_episode(
    core: BatchedCore,
    policy: Policy,
    theta: FloatArray,
    settings: OLPOMDPSettings,
    rng: np.random.Generator,
    max_steps: int,
    gamma: float = 1.0,
) -> EpisodeResult:
    """Run one episode on one system of ``core``, updating θ after every step.

    From z_0 = 0 (the trace is reset at the start of every episode, so credit never flows
    into an episode from actions of the previous one), for t = 0, 1, …:

        a_t ~ π(· | s_t, θ_t),
        z_{t+1} = β z_t + ∇_θ log π(a_t | s_t, θ_t),
        θ_{t+1} = clip(θ_t + α γ^t r_{t+1} z_{t+1}, −1, 1),

    until s_{t+1} is terminal or ``max_steps`` steps were taken. The clip keeps θ in the
    thesis's search box (a projected gradient step). With γ = 1, every task of the thesis,
    this is Baxter et al.'s update verbatim; γ^t weights the rewards of a discounted
    episodic objective as that objective does.

    Args:
        core: the simulation core (a batch of one system is stepped).
        policy: the parametric policy on ``core.features``.
        theta: ``d`` parameters at the start of the episode (not modified).
        settings: α and β.
        rng: start state, actions and dynamics noise.
        max_steps: the episode's step limit.
        gamma: discount of the return being maximised.

    Returns:
        The parameters after the episode, its return and its length.
    """
    theta = np.array(theta, dtype=np.float64)
    alpha, beta = settings.step_size, settings.trace_decay
    trace = np.zeros_like(theta)
    state = core.reset(1, rng)
    ret, discount, steps = 0.0, 1.0, 0
    while steps < max_steps:
        steps += 1
        phi = core.features(core.observe(state))
        batch_theta = theta[None]
        action = policy.sample(batch_theta, phi, rng)
        trace = beta * trace + policy.grad_log_prob(batch_theta, phi, action)[0]
        result = core.step(state, policy.env_action(action), rng)
        state = result.state
        reward = float(result.reward[0])
        theta = np.clip(theta + (alpha * discount * reward) * trace, -BOX, BOX)
        ret += discount * reward
        discount *= gamma
        if result.terminated[0]:
            break
    return EpisodeResult(theta, ret, steps)


def olpomdp(
    problem: PolicySearchProblem, settings: OLPOMDPSettings, rng: np.random.Generator
) -> Iterator[Checkpoint]:
    """OLPOMDP (Baxter, Bartlett & Weaver 2001) on ``problem.policy``, one episode at a time.

    θ starts at 0, the centre of the search box (the uniformly random softmax policy, or the
    zero-mean linear-Gaussian one), and is updated online by :func:`olpomdp_episode` for
    ``problem.episodes`` episodes of up to ``problem.max_steps`` steps. The recommended policy
    after each episode is the stochastic policy π_θ at the current θ; the checkpoint's
    ``info`` holds the episode's return and length.

    Args:
        problem: the task and its policy class.
        settings: α and β.
        rng: every random draw.

    Yields:
        One :class:`~bayesrl.policies.learners.Checkpoint` per episode.
    """
    if problem.policy.n_features != problem.core.n_features:
        raise ValueError(
            f"policy.n_features must equal the core's {problem.core.n_features} features, "
            f"got {problem.policy.n_features}"
        )
    theta = np.zeros(problem.policy.dim)
    for episode in range(1, problem.episodes + 1):
        result = olpomdp_episode(
            problem.core, problem.policy, theta, settings, rng, problem.max_steps, problem.gamma
        )
        theta = result.theta
        controller = parametric_controller(problem.policy, theta, problem.core)
        yield Checkpoint(episode, controller, {"return": result.ret, "steps": float(result.steps)})


@dataclass(frozen=True)
class TeamEpisode:
    """One OLPOMDP episode of a team: parameters after it, its return, whether it was won."""

    theta: FloatArray
    ret: float
    won: bool
    epochs: int


def team_olpomdp_episode(
    core: BattleCore, theta: FloatArray, settings: OLPOMDPSettings, rng: np.random.Generator
) -> TeamEpisode:
    """OLPOMDP with an independent log-linear policy per unit (thesis sec. 4.5's baseline).

    Each friendly unit u keeps its own parameters θ_u and trace z_u over the action features
    g(s, a, A_{1..u−1}) of eq. 4.2. Every epoch the units choose in order,
    a_u ~ softmax(θ_u · g), then for every living unit

        z_u ← β z_u + g(a_u) − Σ_a π_u(a) g(a),    θ_u ← θ_u + α r z_u,

    with r the team's reward of the epoch (Baxter et al. 2001's update applied to each
    agent, as in their multi-agent experiments; no search box here). θ is not clipped.

    Args:
        core: the battle (a batch of one is played).
        theta: ``U x F`` parameters at the start of the episode (not modified).
        settings: α and β.
        rng: the battle's key and the action draws.
    """
    theta = np.array(theta, dtype=np.float64)
    n_units = core.n_friendly
    if theta.shape != (n_units, N_ACTION_FEATURES):
        raise ValueError(f"theta must be {(n_units, N_ACTION_FEATURES)}, got {theta.shape}")
    alpha, beta = settings.step_size, settings.trace_decay
    trace = np.zeros_like(theta)
    state = core.reset(1, rng)
    ret, epochs, terminated = 0.0, 0, False
    while epochs < core.max_epochs and not terminated:
        epochs += 1
        actions = np.zeros((1, n_units), dtype=np.int64)
        alive = core.alive(state)[0, :n_units]
        grads = np.zeros_like(theta)
        for u in range(n_units):
            g = core.action_features(state, u, actions[:, :u])[0].astype(np.float64)
            logits = np.where(core.action_mask(state, u)[0], g @ theta[u], -np.inf)
            p = np.exp(logits - logits.max())
            p /= p.sum()
            actions[0, u] = rng.choice(len(p), p=p)
            if alive[u]:
                grads[u] = g[actions[0, u]] - p @ g
        trace = beta * trace + grads
        result = core.step(state, actions, rng)
        state = result.state
        reward = float(result.reward[0])
        theta = theta + alpha * reward * trace
        ret += reward
        terminated = bool(result.terminated[0])
    return TeamEpisode(theta, ret, bool(core.won(state)[0]), epochs)
