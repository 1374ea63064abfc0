"""DYNA-Q: the batched planning update by hand, Q-CMAC without planning, mountain car sped up."""

from __future__ import annotations

import re
from typing import Any

import numpy as np
import pytest

from bayesrl.envs import CartPoleCore, MountainCarCore, make_core
from bayesrl.envs.rollout import evaluate
from bayesrl.models.policy import policy_for
from bayesrl.policies.baselines.dyna_q import DynaQSettings, dyna_q, planning_update
from bayesrl.policies.baselines.q_cmac import (
    GreedyController,
    QCMACSettings,
    TileQFunction,
    q_cmac,
)
from bayesrl.policies.learners import Checkpoint, PolicySearchProblem
from bayesrl.policies.tile_coding import TileCoder
from tests.conftest import SINGLE_AGENT_ENV_IDS


def _weights(checkpoint: Checkpoint) -> np.ndarray:
    assert isinstance(checkpoint.controller, GreedyController)
    return checkpoint.controller.q.weights


def _info(checkpoint: Checkpoint) -> dict[str, float]:
    assert checkpoint.info is not None
    return checkpoint.info


# --- the planning update ------------------------------------------------------------------


def _two_state_q() -> tuple[TileQFunction, np.ndarray, np.ndarray]:
    # 4 tiles of width 0.25 on [0, 1], 2 tilings shifted by half a tile (5 tiles each):
    # s = 0.2 has tiles [0, 6], s' = 0.8 has tiles [3, 8]; they share none.
    coder = TileCoder(low=[0.0], high=[1.0], n_tilings=2, n_tiles=4, offsets="uniform")
    s, s_next = coder(np.array([0.2])), coder(np.array([0.8]))
    np.testing.assert_array_equal([s, s_next], [[0, 6], [3, 8]])
    weights = np.ones((coder.n_features, 2))  # Q = 2 everywhere ...
    weights[[3, 8]] = [0.5, 1.5]  # ... except Q(s', .) = (1, 3)
    return TileQFunction(coder, weights), s, s_next


def test_planning_batch_by_hand() -> None:
    q, s, s_next = _two_state_q()
    before = q.weights.copy()
    # Three samples (s, a=0) -> terminal with r = -1, one (s, a=1) -> s' not terminal, r = -1.
    delta = planning_update(
        q,
        tiles=np.array([s, s, s, s]),
        actions=np.array([0, 0, 0, 1]),
        rewards=np.full(4, -1.0),
        next_tiles=np.array([s_next] * 4),
        terminal=np.array([True, True, True, False]),
        discount=0.9,
        learning_rate=0.5,
    )
    # δ = -1 - 2 = -3 (terminal); δ = -1 + 0.9 * 3 - 2 = -0.3 (bootstrapped from max Q(s')).
    np.testing.assert_allclose(delta, [-3.0, -3.0, -3.0, -0.3])
    q_s = q.values(s)
    # (s, 0) was sampled 3 times: it moves as 3 sequential updates of α = 0.5 towards the same
    # target do, 2 + (1 - 0.5^3)(-3) = -0.625; each of its 2 weights by -2.625 / 2.
    np.testing.assert_allclose(q_s, [-0.625, 2.0 + 0.5 * -0.3])
    np.testing.assert_allclose(q.weights[[0, 6], 0], 1.0 - 1.3125)
    np.testing.assert_allclose(q.weights[[0, 6], 1], 1.0 - 0.075)
    untouched = np.ones_like(before, dtype=bool)
    untouched[[0, 6]] = False
    np.testing.assert_array_equal(q.weights[untouched], before[untouched])

    # The same as Q-CMAC's sequential TD update, applied three times to (s, 0).
    sequential, _, _ = _two_state_q()
    for _ in range(3):
        sequential.td_update(s, 0, -1.0, 0.5 / 2)
    np.testing.assert_allclose(sequential.values(s)[0], q_s[0])


def test_a_batch_of_disjoint_samples_is_sequential_q_learning(rng) -> None:
    coder = TileCoder(low=[0.0], high=[1.0], n_tilings=4, n_tiles=50)
    q = TileQFunction(coder, rng.normal(size=(coder.n_features, 3)))
    sequential = q.copy()
    # States 0.1 apart share no tile (width 0.02); the next states lie in [0.5, 1].
    s = coder(np.arange(5)[:, None] * 0.1)
    s_next = coder(rng.uniform(0.5, 1.0, size=(5, 1)))
    a, r, terminal = rng.integers(3, size=5), rng.normal(size=5), np.array([0, 1, 0, 0, 1], bool)
    planning_update(q, s, a, r, s_next, terminal, 0.95, 0.3)
    for j in range(5):
        target = r[j] if terminal[j] else r[j] + 0.95 * sequential.values(s_next[j]).max()
        sequential.td_update(s[j], int(a[j]), target, 0.3 / 4)
    np.testing.assert_allclose(q.weights, sequential.weights)


# --- the learner ----------------------------------------------------------------------------


def test_without_planning_it_is_q_cmac() -> None:
    core = MountainCarCore()
    problem = PolicySearchProblem(core, policy_for(core), episodes=4)
    plain = list(q_cmac(problem, QCMACSettings(), np.random.default_rng(5)))
    dyna = list(dyna_q(problem, DynaQSettings(planning_samples=0), np.random.default_rng(5)))
    for p, d in zip(plain, dyna, strict=True):
        assert _info(d) == _info(p) | {"planning_td_error": 0.0}
        np.testing.assert_array_equal(_weights(d), _weights(p))


def test_checkpoints_snapshots_and_determinism() -> None:
    core = MountainCarCore(max_steps=100)
    problem = PolicySearchProblem(core, policy_for(core), episodes=3)
    settings = DynaQSettings(planning_samples=2500, planning_batch=1000)

    def run() -> tuple[list[Any], list[np.ndarray]]:
        checkpoints, copies = [], []
        for c in dyna_q(problem, settings, np.random.default_rng(11)):
            checkpoints.append(c)
            copies.append(_weights(c).copy())
        return checkpoints, copies

    checkpoints, copies = run()
    assert [c.episodes for c in checkpoints] == [1, 2, 3] and checkpoints[-1].episodes == 3
    # Later learning (real and planning updates) leaves earlier controllers untouched.
    for c, weights in zip(checkpoints, copies, strict=True):
        np.testing.assert_array_equal(_weights(c), weights)
    assert not np.array_equal(copies[0], copies[1])
    assert all(_info(c)["planning_td_error"] > 0.0 for c in checkpoints)
    again, _ = run()
    for c, d in zip(checkpoints, again, strict=True):
        assert c.info == d.info
        np.testing.assert_array_equal(_weights(c), _weights(d))


@pytest.mark.parametrize("mode", ["taken", "uniform"])
def test_planning_replays_the_actions_taken_at_the_sampled_states(
    monkeypatch: pytest.MonkeyPatch, mode: str
) -> None:
    """Sutton's Dyna-Q plans with "a random action previously taken in S": every planning
    sample pairs a visited state with the real action taken there. The uniform draw pairs it
    with either of mountain car's two actions, and disagrees with the real one half the time."""
    import bayesrl.policies.baselines.dyna_q as dq

    queried: list[tuple[np.ndarray, np.ndarray]] = []  # (s, a) of every planning sample
    real_fit = dq.fit_linear_dynamics

    class Spy:
        def __init__(self, model: Any) -> None:
            self.model = model

        def predict(self, s: np.ndarray, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            queried.append((s.copy(), np.asarray(a).copy()))
            return self.model.predict(s, a)

    taken: dict[bytes, set[float]] = {}  # real (s, a) pairs
    real_episode = dq.q_learning_episode

    def recording(problem: Any, q: Any, actions: np.ndarray, *args: Any) -> Any:
        run = real_episode(problem, q, actions, *args)
        for s, a in zip(run.observations[:-1], actions[run.actions], strict=True):
            taken.setdefault(s.tobytes(), set()).add(float(a))
        return run

    monkeypatch.setattr(dq, "fit_linear_dynamics", lambda *a, **k: Spy(real_fit(*a, **k)))
    monkeypatch.setattr(dq, "q_learning_episode", recording)
    core = MountainCarCore(max_steps=60)
    problem = PolicySearchProblem(core, policy_for(core), episodes=3)
    settings = DynaQSettings(planning_samples=600, planning_batch=200, planning_actions=mode)
    list(dyna_q(problem, settings, np.random.default_rng(2)))
    assert len(queried) == 9
    rows = [
        (row.tobytes(), float(a))
        for s, acts in queried
        for row, a in zip(s, acts.ravel(), strict=True)
    ]
    assert len(rows) == 1800
    agree = np.mean([a in taken[row] for row, a in rows])
    if mode == "taken":
        assert agree == 1.0
    else:
        # A uniform action agrees with probability |taken(s)| / 2 (the thesis's mountain
        # car has two actions; a state visited twice may have both).
        assert core.action_space.n == 2
        expected = np.mean([len(taken[row]) / 2 for row, _ in rows])
        assert expected < 0.6
        assert abs(agree - expected) < 4 * np.sqrt(expected * (1 - expected) / len(rows))


@pytest.mark.parametrize("env_id", SINGLE_AGENT_ENV_IDS)
def test_every_domain_runs_and_the_greedy_controller_is_vectorised(env_id: str, rng) -> None:
    core = make_core(env_id, max_steps=30)
    problem = PolicySearchProblem(core, policy_for(core), episodes=2)
    settings = DynaQSettings(planning_samples=500, planning_batch=200)
    checkpoints = list(dyna_q(problem, settings, rng))
    assert [c.episodes for c in checkpoints] == [1, 2]
    assert all(np.isfinite(_weights(c)).all() for c in checkpoints)
    obs = core.observe(core.reset(16, rng))
    core.validate_action(checkpoints[-1].controller(obs, rng), 16)


def test_an_exact_model_solves_mountain_car_in_fewer_real_steps() -> None:
    # The "hand" features fit mountain car's dynamics exactly away from the walls, so the
    # simulated transitions are real ones and planning replaces real experience.
    core = MountainCarCore()
    problem = PolicySearchProblem(core, policy_for(core), episodes=5)
    settings = DynaQSettings(planning_samples=50_000, model_features="hand")
    dyna = list(dyna_q(problem, settings, np.random.default_rng(0)))
    plain = list(q_cmac(problem, settings.q, np.random.default_rng(0)))
    dyna_steps = [_info(c)["steps"] for c in dyna]
    plain_steps = [_info(c)["steps"] for c in plain]
    # Measured over seeds 0-9: DYNA-Q's second real episode always reaches the goal (the
    # first, from optimistic values, hits the 400-step cap); Q-CMAC's first success comes
    # in episode 3-5, or not at all. Real steps in 5 episodes: DYNA-Q 992-1257 (1113 for
    # seed 0), Q-CMAC 1842-2000 (1842).
    assert dyna_steps[0] == 400 and dyna_steps[1] < 400
    assert plain_steps[:2] == [400, 400]
    assert sum(dyna_steps) < 1400 < 1800 < sum(plain_steps)
    # Mean greedy return from 50 evaluation starts after 5 episodes: DYNA-Q -184 (-184 to
    # -119 over seeds 0-9); Q-CMAC -400, no start reaches the goal (-400 to -196).
    assert evaluate(core, dyna[-1].controller, 50, np.random.default_rng(7)) > -220
    assert evaluate(core, plain[-1].controller, 50, np.random.default_rng(7)) < -300


# --- settings -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"planning_samples": -1}, "planning_samples"),
        ({"planning_samples": 1.5}, "planning_samples"),
        ({"planning_samples": True}, "planning_samples"),
        ({"planning_batch": 0}, "planning_batch"),
        ({"model_features": "exact"}, "model_features"),
        ({"planning_actions": "greedy"}, "planning_actions"),
        ({"q": {"n_tilings": 4}}, "q must be a QCMACSettings"),
    ],
)
def test_bad_settings_name_the_field(kwargs: dict[str, Any], field: str) -> None:
    with pytest.raises(ValueError, match=field):
        DynaQSettings(**kwargs)


def test_hand_features_without_a_hand_model_fail_before_any_episode(rng) -> None:
    core = CartPoleCore()
    problem = PolicySearchProblem(core, policy_for(core), episodes=1)
    with pytest.raises(ValueError, match='kind="hand" is not defined for CartPoleCore'):
        next(dyna_q(problem, DynaQSettings(model_features="hand"), rng))


@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")  # the NaNs
@pytest.mark.parametrize(
    ("discount", "advice"),
    [
        (1.0, "set dyna_q.q.discount below 1"),
        (0.99, r"dyna_q\.planning_actions=taken\), or lower dyna_q\.q\.learning_rate"),
    ],
)
def test_action_values_that_diverge_in_planning_stop_the_run_naming_the_episode(
    monkeypatch: pytest.MonkeyPatch, discount: float, advice: str
) -> None:
    """A model predicting rewards near the float limit: the first planning batches drive the
    CMAC's weights to inf and NaN, and the learner stops after that episode with an error
    that names it and the discount, instead of acting greedily on NaN values."""
    import bayesrl.policies.baselines.dyna_q as dq

    real_fit = dq.fit_linear_dynamics

    class Exploding:
        def __init__(self, model: Any) -> None:
            self.model = model

        def predict(self, s: np.ndarray, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            s_next, r = self.model.predict(s, a)
            return s_next, np.full_like(r, -1e308)

    monkeypatch.setattr(dq, "fit_linear_dynamics", lambda *a, **k: Exploding(real_fit(*a, **k)))
    core = CartPoleCore(max_steps=20)
    problem = PolicySearchProblem(core, policy_for(core), episodes=3)
    settings = DynaQSettings(
        planning_samples=2000, planning_batch=500, q=QCMACSettings(discount=discount)
    )
    message = re.escape(f"after episode 1's planning (discount {discount}): ") + ".*" + advice
    with pytest.raises(FloatingPointError, match=message):
        list(dyna_q(problem, settings, np.random.default_rng(0)))
