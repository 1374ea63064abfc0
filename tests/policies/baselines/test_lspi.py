"""LSPI: exact LSTDQ on a tabular MDP, the RBF basis, settings, bookkeeping, and learning."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from bayesrl.envs import AcrobotCore, CartPoleCore, MountainCarCore, PlanarArmCore
from bayesrl.envs.rollout import evaluate, simulate
from bayesrl.models.policy import policy_for
from bayesrl.policies.baselines.lspi import LSPISettings as Settings
from bayesrl.policies.baselines.lspi import (
    RBFBasis,
    Transitions,
    action_table,
    greedy_actions,
    lspi,
    lstdq,
    policy_iteration,
)
from bayesrl.policies.learners import Checkpoint, PolicySearchProblem

# A 3-state chain with a goal off its right end. Action 1 moves right, action 0 left (state 0
# stays put); a move slips the other way with probability 1/4. Each step costs 1 and
# reaching the goal (terminal) pays 10. Outcomes: (s, a) -> [(probability, s' or None)].
GAMMA = 0.9
CHAIN: dict[tuple[int, int], list[tuple[float, int | None]]] = {
    (0, 0): [(0.75, 0), (0.25, 1)],
    (0, 1): [(0.75, 1), (0.25, 0)],
    (1, 0): [(0.75, 0), (0.25, 2)],
    (1, 1): [(0.75, 2), (0.25, 0)],
    (2, 0): [(0.75, 1), (0.25, None)],
    (2, 1): [(0.75, None), (0.25, 1)],
}


def chain_reward(next_state: int | None) -> float:
    return 10.0 if next_state is None else -1.0


def chain_samples() -> Transitions:
    """Four transitions per (s, a), split as the outcome probabilities: the empirical model is
    the true model, so tabular LSTDQ must return Q^π exactly."""
    rows = []
    for (s, a), outcomes in CHAIN.items():
        for p, s_next in outcomes:
            rows += [(s, a, s_next)] * round(4 * p)
    eye = np.eye(3)
    return Transitions(
        features=np.array([eye[s] for s, _, _ in rows]),
        actions=np.array([a for _, a, _ in rows]),
        rewards=np.array([chain_reward(s_next) for _, _, s_next in rows]),
        # Terminal rows carry junk features: LSTDQ must ignore them.
        next_features=np.array([np.full(3, 7.0) if n is None else eye[n] for _, _, n in rows]),
        terminal=np.array([n is None for _, _, n in rows]),
    )


def bellman_q(policy: np.ndarray) -> np.ndarray:
    """Q^π as a 3 x 2 table from (I − γ P^π) q = r̄ over the six (s, a) pairs."""
    P, r = np.zeros((6, 6)), np.zeros(6)
    for (s, a), outcomes in CHAIN.items():
        for p, s_next in outcomes:
            r[2 * s + a] += p * chain_reward(s_next)
            if s_next is not None:
                P[2 * s + a, 2 * s_next + policy[s_next]] += p
    return np.linalg.solve(np.eye(6) - GAMMA * P, r).reshape(3, 2)


def optimal_q() -> np.ndarray:
    """Q* by value iteration; 0.9^2000 leaves no error."""
    q = np.zeros((3, 2))
    for _ in range(2000):
        v = q.max(axis=1)
        q = np.array(
            [
                [
                    sum(
                        p * (chain_reward(n) + GAMMA * (0 if n is None else v[n]))
                        for p, n in CHAIN[s, a]
                    )
                    for a in range(2)
                ]
                for s in range(3)
            ]
        )
    return q


@pytest.mark.parametrize("policy", [(1, 0, 1), (0, 0, 0), (1, 1, 1)])
def test_tabular_lstdq_is_the_exact_q_of_the_policy(policy: tuple[int, int, int]) -> None:
    samples = chain_samples()
    pi = np.array(policy)
    next_states = samples.next_features.argmax(axis=1)
    w = lstdq(samples, pi[next_states], n_actions=2, gamma=GAMMA)
    # weights[a, s] = Q(s, a) with one-hot ψ.
    np.testing.assert_allclose(w.T, bellman_q(pi), rtol=1e-12, atol=1e-12)


def test_tabular_policy_iteration_reaches_q_star() -> None:
    samples = chain_samples()
    w, iterations = policy_iteration(
        samples, np.zeros((2, 3)), GAMMA, 0.0, max_iterations=20, tolerance=1e-12
    )
    q_star = optimal_q()
    # Starting from "always left" (the tie-break of zero weights), two improvements reach
    # "always right" and a third solve confirms it.
    assert np.array_equal(q_star.argmax(axis=1), [1, 1, 1])
    np.testing.assert_allclose(w.T, q_star, rtol=1e-9)
    assert iterations == 3


def test_ridge_shrinks_the_tabular_solution() -> None:
    samples = chain_samples()
    pi = np.array([1, 1, 1])
    next_actions = pi[samples.next_features.argmax(axis=1)]
    exact = lstdq(samples, next_actions, 2, GAMMA)
    ridge = lstdq(samples, next_actions, 2, GAMMA, regularisation=1.0)
    assert np.all(np.abs(ridge - exact) > 1e-3)


def test_rbf_features_by_hand() -> None:
    # Ranges map x in [0, 2] and y in [-1, 1] to z in [-1, 1]; centres (-1, 0, 1) x (-1, 1)
    # in C order: (-1,-1), (-1,1), (0,-1), (0,1), (1,-1), (1,1).
    basis = RBFBasis(((0.0, 2.0), (-1.0, 1.0)), (3, 2), 1.0)
    assert basis.n_rbf == 6
    e = np.exp
    at_centre = [1, e(-1), e(-1), e(-0.5), e(-0.5), e(-1), e(-1)]
    at_corner = [1, e(-4), e(-2), e(-2.5), e(-0.5), e(-2), 1]
    psi = basis.state_features(np.array([[1.0, 0.0], [2.0, 1.0]]))
    np.testing.assert_allclose(psi, [at_centre, at_corner], rtol=1e-14)
    # σ = 0.5 quadruples every exponent.
    narrow = RBFBasis(((0.0, 2.0), (-1.0, 1.0)), (3, 2), 0.5)
    np.testing.assert_allclose(
        narrow.state_features(np.array([1.0, 0.0])), [1, e(-4), e(-4), e(-2), e(-2), e(-4), e(-4)]
    )
    # Far from every centre only the constant survives, as exact zeros.
    far = basis.state_features(np.array([40.0, 0.0]))
    assert far[0] == 1.0 and np.all(far[1:] == 0.0)


def test_state_action_features_copy_psi_into_the_action_block() -> None:
    basis = RBFBasis(((0.0, 2.0), (-1.0, 1.0)), (3, 2), 1.0)
    obs = np.array([[1.0, 0.0], [2.0, 1.0], [0.5, -0.5], [1.5, 0.2]])
    actions = np.array([2, 0, 1, 2])
    phi = basis.features(obs, actions, n_actions=3)
    assert phi.shape == (4, (6 + 1) * 3)
    psi = basis.state_features(obs)
    for i, a in enumerate(actions):
        blocks = phi[i].reshape(3, 7)
        np.testing.assert_array_equal(blocks[a], psi[i])
        assert not np.any(np.delete(blocks, a, axis=0))


def test_greedy_actions_and_action_tables() -> None:
    w = np.array([[0.0, 1.0], [1.0, -1.0], [0.5, 0.0]])
    # Q rows: (2, -1, 0.5), (-2, 3, 0.5), (0.4, 0.6, 0.5) and a three-way tie at 0.5.
    psi = np.array([[1.0, 2.0], [1.0, -2.0], [1.0, 0.4], [1.0, 0.5]])
    assert greedy_actions(psi, w).tolist() == [0, 1, 1, 0]
    np.testing.assert_array_equal(action_table(CartPoleCore(), (-1.0, 0.0, 1.0)), [[-1], [0], [1]])
    np.testing.assert_array_equal(action_table(AcrobotCore(), (-1.0,)), [0, 1, 2])
    joint = action_table(PlanarArmCore(), (-1.0,))
    assert joint.shape == (8, 3) and len({tuple(r) for r in joint}) == 8
    PlanarArmCore().validate_action(joint, 8)


def test_truncated_episodes_bootstrap_and_failures_do_not() -> None:
    core = CartPoleCore()
    basis = RBFBasis(((-1.0, 1.0),) * 4, 3, 1.0)

    def push(rows: np.ndarray, obs: np.ndarray, rng: np.random.Generator) -> Any:
        return np.full(len(rows), 2), np.ones((len(rows), 1)), np.zeros(len(rows))

    rng = np.random.default_rng(3)
    truncated = Transitions.from_trajectories(simulate(core, push, 4, rng, horizon=5), basis)
    assert truncated.n == 20 and not truncated.terminal.any()
    failed = simulate(core, push, 4, rng)
    samples = Transitions.from_trajectories(failed, basis)
    assert failed.terminated.all() and samples.n == failed.lengths.sum()
    ends = np.cumsum(failed.lengths) - 1
    assert np.flatnonzero(samples.terminal).tolist() == ends.tolist()
    np.testing.assert_array_equal(
        samples.next_features[ends],
        basis.state_features(failed.observations[np.arange(4), failed.lengths]),
    )


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("rbf_grid", 0),
        ("rbf_grid", (3, 0)),
        ("rbf_grid", ()),
        ("rbf_width", 0.0),
        ("gamma", 1.5),
        ("regularisation", -1.0),
        ("max_iterations", 0),
        ("tolerance", -1e-3),
        ("episodes_per_solve", 0),
        ("epsilon", 1.5),
        ("epsilon_decay", -0.5),
        ("epsilon_min", 2.0),
        ("box_actions", ()),
        ("observation_ranges", ((1.0, 0.0),)),
    ],
)
def test_bad_settings_name_the_field(field: str, value: Any) -> None:
    with pytest.raises(ValueError, match=field):
        Settings(**{field: value})


@pytest.mark.parametrize(
    ("core", "settings", "field"),
    [
        (CartPoleCore(), Settings(rbf_grid=(3, 3)), "rbf_grid"),
        (CartPoleCore(), Settings(observation_ranges=((0.0, 1.0),)), "observation_ranges"),
        (CartPoleCore(), Settings(box_actions=(-2.0, 2.0)), "box_actions"),
        (PlanarArmCore(damping=1.0), Settings(), "observation_ranges"),
    ],
)
def test_settings_that_do_not_fit_the_core_fail_on_the_call(
    core: Any, settings: Settings, field: str
) -> None:
    problem = PolicySearchProblem(core, policy_for(core), episodes=3)
    with pytest.raises(ValueError, match=field):
        lspi(problem, settings, np.random.default_rng(0))


def test_bounded_observation_spaces_give_default_ranges() -> None:
    core = MountainCarCore()
    ranges = Settings().ranges_for(core)
    np.testing.assert_array_equal(
        ranges, np.stack([core.observation_space.low, core.observation_space.high], axis=1)
    )


def run(core: Any, episodes: int, seed: int, **settings: Any) -> list[Checkpoint]:
    problem = PolicySearchProblem(core, policy_for(core), episodes=episodes, horizon=200)
    return list(lspi(problem, Settings(**settings), np.random.default_rng(seed)))


def test_checkpoints_count_episodes_and_change_policy_only_at_solves() -> None:
    core = CartPoleCore()
    checkpoints = run(core, 7, seed=1, episodes_per_solve=3)
    assert [c.episodes for c in checkpoints] == list(range(1, 8))
    solves = [c.info["solves"] for c in checkpoints if c.info]
    assert solves == [0, 0, 1, 1, 1, 2, 3]
    samples = [c.info["samples"] for c in checkpoints if c.info]
    assert samples[:2] == [0, 0] and samples[2] > 0 and samples[5] > samples[2]
    assert samples[6] > samples[5]
    # Within a batch the controller is the previous solve's, unchanged.
    assert checkpoints[3].controller is checkpoints[4].controller is checkpoints[2].controller
    obs = np.random.default_rng(5).uniform(-0.05, 0.05, size=(6, 4))
    actions = checkpoints[-1].controller(obs, np.random.default_rng(0))
    core.validate_action(actions, 6)
    # Same seed, same run.
    again = run(core, 7, seed=1, episodes_per_solve=3)
    assert [c.info for c in again] == [c.info for c in checkpoints]
    np.testing.assert_array_equal(again[-1].controller(obs, np.random.default_rng(0)), actions)


def test_max_samples_keeps_the_most_recent_transitions() -> None:
    core = CartPoleCore()
    capped = run(core, 9, seed=1, episodes_per_solve=3, max_samples=40)
    assert [c.info["samples"] for c in capped if c.info][-1] == 40
    uncapped = run(core, 9, seed=1, episodes_per_solve=3)
    assert [c.info["samples"] for c in uncapped if c.info][-1] > 40
    rows = np.arange(12.0).reshape(6, 2)
    transitions = Transitions(rows, np.arange(6), np.arange(6.0), rows + 1, np.zeros(6, bool))
    tail = transitions.tail(2)
    np.testing.assert_array_equal(tail.features, rows[-2:])
    np.testing.assert_array_equal(tail.actions, [4, 5])


def test_lspi_balances_the_cart_pole() -> None:
    """Default settings at seed 9: the greedy policy first balances after 55 episodes and keeps
    balancing through 100; at 75 every test episode lasts the full 1000 steps."""
    core = CartPoleCore()
    problem = PolicySearchProblem(core, policy_for(core), episodes=75)
    checkpoints = list(lspi(problem, Settings(), np.random.default_rng(9)))
    assert checkpoints[-1].episodes == 75

    def act(rows: np.ndarray, obs: np.ndarray, rng: np.random.Generator) -> Any:
        a = checkpoints[-1].controller(obs, rng)
        return a, a, np.zeros(len(rows))

    traj = simulate(core, act, 10, np.random.default_rng(99))
    assert np.all(traj.lengths == 1000) and not traj.terminated.any()
    # 1000 steps of 1 − ω² − 0.1 x² plus the 1000 bonus: measured 1996.4.
    assert traj.returns().mean() > 1980.0
    # Before any solve (a constant push) and after the first (on 5 random episodes): measured
    # 12.4 and 12.3.
    early = [evaluate(core, c.controller, 10, np.random.default_rng(99)) for c in checkpoints[:5:4]]
    assert max(early) < 50.0


def test_lspi_swings_up_the_acrobot() -> None:
    """Seed 0, 10 episodes: measured −140.7; uniformly random torques never swing up (−500)."""
    core = AcrobotCore()
    problem = PolicySearchProblem(core, policy_for(core), episodes=10)
    last = list(lspi(problem, Settings(), np.random.default_rng(0)))[-1]
    assert evaluate(core, last.controller, 10, np.random.default_rng(99)) > -200.0
    random_torques = evaluate(
        core, lambda obs, rng: rng.integers(3, size=len(obs)), 10, np.random.default_rng(99)
    )
    assert random_torques < -450.0
