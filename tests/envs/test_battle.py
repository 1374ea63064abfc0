"""The tactical battle: damage, ranges, episode ends, features, roll-outs, experts, rendering."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from bayesrl.envs.battle import (
    ACTION_FEATURE_NAMES,
    EXPERT_ROLES,
    MAPS,
    UNIT_FEATURE_NAMES,
    BattleCore,
    BattleMap,
    BattleTrajectories,
    counter_uniform,
    evaluate,
    expert_theta,
    play,
    render_battle,
)

F = {name: i for i, name in enumerate(ACTION_FEATURE_NAMES)}
NO_RNG = np.random.default_rng(0)  # step draws nothing from it


def duel(friendly, enemy, **kwargs) -> BattleCore:
    """A core on a custom 40 x 20 map without start jitter."""
    return BattleCore(
        BattleMap("duel", 40, 20, tuple(friendly), tuple(enemy)), jitter=0.0, **kwargs
    )


def start(core: BattleCore, n: int = 1, seed: int = 0) -> np.ndarray:
    return core.reset(n, np.random.default_rng(seed))


def test_maps_have_the_compositions_of_table_4_1() -> None:
    table = {1: (5, 1, 0, 2, 0, 1), 2: (5, 1, 1, 2, 1, 1), 3: (16, 1, 2, 4, 2, 5)}
    table |= {4: (7, 1, 0, 2, 0, 2), 5: (8, 1, 1, 4, 1, 2)}
    for number, counts in table.items():
        c = MAPS[number].composition
        got = (
            c["friendly"]["archer"],
            c["friendly"]["ballista"],
            c["friendly"]["knight"],
            c["enemy"]["tower"],
            c["enemy"]["ballista"],
            c["enemy"]["knight"],
        )
        assert got == counts


def test_hit_damage_table_by_hand() -> None:
    core = duel([("archer", 1, 1), ("ballista", 1, 3), ("knight", 1, 5)], [("tower", 30, 10)])
    a, b, k, t = 0, 1, 2, 3
    expected = {
        (a, t): max(3 - 20, 1) + 6,  # 7
        (b, t): max(80 - 20, 1) + 0,  # 60
        (k, t): max(8 - 20, 1) + 4,  # 5
        (a, k): max(3 - 4, 1) + 6,  # 7
        (k, a): max(8 - 0, 1) + 4,  # 12
        (k, b): max(8 - 5, 1) + 4,  # 7
        (b, a): 80,
        (t, a): max(4 - 0, 1) + 12,  # 16
        (t, b): max(4 - 5, 1) + 12,  # 13
    }
    for (i, j), dmg in expected.items():
        assert core.hit_damage[i, j] == dmg
    # mean of dmg − U{0, ..., (dmg + 2) // 2 − 1}: 7 → 5.5, 60 → 45, 16 → 12
    assert core.mean_hit[a, t] == 5.5 and core.mean_hit[b, t] == 45.0 and core.mean_hit[t, a] == 12


def test_archer_on_tower_removes_7_minus_a_uniform_of_0_to_3() -> None:
    """One epoch of an archer 3 tiles from a tower: one hit each way, rolls from the key."""
    core = duel([("archer", 10, 10)], [("tower", 13, 10)])
    n = 2000
    state = start(core, n)
    result = core.step(state, np.full((n, 1), 2), NO_RNG)
    loss = 130 - core.hp(result.state)[:, 1]
    # Both fire in sub-step 0 of epoch 0 (cooldowns start at 0); the next shots come at cycles
    # 60 (tower) and 65 (archer), after the epoch.
    roll = np.floor(counter_uniform(core.keys(state), 2, 0, 2) * np.array([4, 9]))
    np.testing.assert_array_equal(loss, 7 - roll[:, 0])
    np.testing.assert_array_equal(40 - core.hp(result.state)[:, 0], 16 - roll[:, 1])
    assert set(np.unique(loss)) == {4.0, 5.0, 6.0, 7.0}
    assert abs(loss.mean() - 5.5) < 0.1
    np.testing.assert_allclose(result.reward, 0.01 * loss)  # enemy damage only, no kill
    np.testing.assert_array_equal(core.targets(result.state)[:, 1], 0)  # tower shoots archer


def test_archer_walks_at_its_speed_and_stops_at_its_range() -> None:
    core = duel([("archer", 10, 10)], [("tower", 20, 10)])
    state = start(core)
    first = core.step(state, np.array([[2]]), NO_RNG).state
    x, _ = core.positions(first)
    assert x[0, 0] == pytest.approx(10 + 6.2 * 50 / 100)  # 3.1 tiles, out of reach (6.9 > 4.5)
    assert core.hp(first)[0, 1] == 130
    second = core.step(first, np.array([[2]]), NO_RNG).state
    x, _ = core.positions(second)
    assert x[0, 0] == pytest.approx(20 - 4)  # stops at range 4
    assert 130 - 7 <= core.hp(second)[0, 1] <= 130 - 4  # one hit (at 4.42 tiles: within 4.5)
    assert 40 - 16 <= core.hp(second)[0, 0] <= 40 - 8  # the tower hit once (reach 6.5)


def test_ballista_cannot_hit_closer_than_its_minimum_range() -> None:
    """Friendly ballista on an enemy knight: at 1 tile it never fires, at 3 tiles it does."""
    near = duel([("ballista", 10, 10)], [("knight", 11, 10)])
    state = start(near)
    for _ in range(4):
        state = near.step(state, np.array([[2]]), NO_RNG).state
    assert near.hp(state)[0, 1] == 90  # silent
    assert near.hp(state)[0, 0] < 110  # while the knight hits it
    x, _ = near.positions(state)
    assert x[0, 0] == 10  # and it holds its ground
    far = duel([("ballista", 10, 10)], [("knight", 13, 10)])
    state = far.step(start(far), np.array([[2]]), NO_RNG).state
    assert 90 - 76 <= far.hp(state)[0, 1] <= 90 - 38  # one hit of 76 − U{0..38}


def test_friendly_fire_kill_clips_hp_at_zero_and_costs_damage_and_kill() -> None:
    core = duel([("ballista", 10, 10), ("archer", 15, 10)], [("tower", 38, 2)])
    result = core.step(start(core, 5), np.tile([2, 0], (5, 1)), NO_RNG)
    hp = core.hp(result.state)
    np.testing.assert_array_equal(hp[:, 1], 0.0)  # 40 HP, hits of 40..80: dead, not negative
    np.testing.assert_allclose(result.reward, -(0.01 * 40 + 1.0))
    assert not result.terminated.any()
    assert not core.alive(result.state)[:, 1].any()


def test_last_enemy_killed_terminates_with_the_win_bonus() -> None:
    core = duel([("ballista", 10, 10)], [("archer", 15, 10)])
    result = core.step(start(core, 3), np.full((3, 1), 2), NO_RNG)
    assert result.terminated.all() and core.won(result.state).all()
    np.testing.assert_allclose(result.reward, 0.01 * 40 + 1.0 + 10.0)
    assert core.terminal(core.observe(result.state)).all()


def test_hp_never_negative_and_rewards_within_bounds_in_random_battles() -> None:
    core = BattleCore(1)
    low, high = core.return_bounds()
    assert low == pytest.approx(-(0.01 * (5 * 40 + 110) + 6))  # −9.1
    assert high == pytest.approx(0.01 * (2 * 130 + 90) + 3 + 10)  # 16.5
    rng = np.random.default_rng(3)
    state = core.reset(64, rng)
    total = np.zeros(64)
    done = np.zeros(64, dtype=bool)
    for _ in range(core.max_epochs):
        action = rng.integers(0, core.n_actions, size=(64, core.n_friendly))
        result = core.step(state, action, rng)
        assert np.all(core.hp(result.state) >= 0)
        total += np.where(done, 0.0, result.reward)
        done |= result.terminated
        state = np.where(done[:, None], state, result.state)
    assert np.all((total >= low) & (total <= high))
    assert done.sum() > 0


def test_truncates_at_max_epochs() -> None:
    env = gym.make("bayesrl/TacticalBattle-v0", map=1, max_epochs=3).unwrapped
    env.reset(seed=0)
    flags = [env.step(np.zeros(6, dtype=np.int64))[2:4] for _ in range(3)]
    assert flags == [(False, False), (False, False), (False, True)]
    core = BattleCore(1, max_epochs=7)
    waiting = np.zeros((core.n_friendly, len(ACTION_FEATURE_NAMES)))
    waiting[:, F["noop"]] = 50.0  # (far from an expert: only the time limit ends this)
    out = play(core, waiting, 4, np.random.default_rng(0))
    np.testing.assert_array_equal(out.lengths, 7)
    assert not out.won.any() and out.features.shape[1] == 7
    np.testing.assert_array_equal(out.actions, 0)


def test_check_env_with_rendering_and_seeded_determinism() -> None:
    env = gym.make("bayesrl/TacticalBattle-v0", map=2, render_mode="rgb_array")
    check_env(env.unwrapped)

    def run(seed: int) -> list[np.ndarray]:
        env = gym.make("bayesrl/TacticalBattle-v0", map=2)
        obs, _ = env.reset(seed=seed)
        env.action_space.seed(seed)
        out = [obs]
        for _ in range(20):
            obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
            out.append(np.append(obs, reward))
            if terminated or truncated:
                obs, _ = env.reset()
        return out

    first, again, other = run(8), run(8), run(9)
    assert all(np.array_equal(a, b) for a, b in zip(first, again, strict=True))
    assert not np.array_equal(first[0], other[0])  # the start jitter differs


def test_episode_is_a_function_of_its_key_whatever_the_batch() -> None:
    """A batch of battles equals each of its rows played alone from the same start state."""
    core = BattleCore(2)
    theta = expert_theta(core)
    batch = play(core, theta, 6, np.random.default_rng(3))
    starts = core.reset(6, np.random.default_rng(3))
    np.testing.assert_array_equal(starts, core.reset_from_keys(core.keys(starts)))
    for i in range(6):
        alone = play(core, theta, 1, None, start=starts[i : i + 1])
        length = alone.lengths[0]
        assert length == batch.lengths[i]
        np.testing.assert_array_equal(alone.actions[0], batch.actions[i, :length])
        np.testing.assert_array_equal(alone.rewards[0], batch.rewards[i, :length])
        assert alone.logp[0] == batch.logp[i]
        assert alone.won[0] == batch.won[i]
    assert len(np.unique(batch.returns)) > 1  # the battles differ


def test_logp_equals_a_recomputation_from_the_recorded_decisions() -> None:
    core = BattleCore(1)
    rng = np.random.default_rng(4)
    theta = rng.normal(0.0, 1.0, (5, core.n_friendly, len(ACTION_FEATURE_NAMES)))
    out = play(core, theta, 5, np.random.default_rng(1))
    d = out.decisions()
    assert len(d.actions) == out.active.sum()
    assert d.features.dtype == np.float32 and d.features.shape[1:] == (core.n_actions, 20)
    logits = np.einsum("raf,rf->ra", d.features.astype(np.float64), theta[d.episode, d.unit])
    logits = np.where(d.mask, logits, -np.inf)
    log_z = np.log(np.exp(logits - logits.max(1, keepdims=True)).sum(1)) + logits.max(1)
    per_decision = logits[np.arange(len(d.actions)), d.actions] - log_z
    direct = np.zeros(5)
    np.add.at(direct, d.episode, per_decision)
    np.testing.assert_allclose(out.logp, direct, rtol=1e-5)
    assert np.all(d.mask[np.arange(len(d.actions)), d.actions])  # chose valid actions only
    np.testing.assert_allclose(
        out.returns, evaluate(core, theta, 5, np.random.default_rng(1)).returns
    )


def test_concatenate_pads_to_the_longest_episode() -> None:
    core = BattleCore(1, max_epochs=4)
    short = play(core, expert_theta(core), 2, np.random.default_rng(0))
    longer = play(BattleCore(1, max_epochs=6), expert_theta(core), 3, np.random.default_rng(1))
    joined = BattleTrajectories.concatenate([short, longer])
    assert joined.features.shape[:2] == (5, 6)
    assert joined.active[:2, 4:].sum() == 0
    np.testing.assert_array_equal(joined.returns, np.concatenate([short.returns, longer.returns]))
    np.testing.assert_array_equal(joined.lengths, [4, 4, 6, 6, 6])


def test_n_prior_counts_earlier_units_choosing_each_target() -> None:
    core = BattleCore(1)
    state = start(core, 2)
    previous = np.array([[7, 9, 7, 0], [0, 0, 8, 3]])  # actions of units 0..3
    g = core.action_features(state, 4, previous)
    counts = g[:, :, F["n_prior"]]
    expected = np.zeros((2, core.n_actions))
    expected[0, 7], expected[0, 9] = 2, 1
    expected[1, 8], expected[1, 3] = 1, 1  # no-op counts nothing
    np.testing.assert_array_equal(counts, expected)
    with pytest.raises(ValueError, match="previous"):
        core.action_features(state, 4, previous[:, :3])


def test_action_features_by_hand_at_the_start_of_map_1() -> None:
    core = BattleCore(1, jitter=0.0)
    state = start(core)
    g = core.action_features(state, 5, np.zeros((1, 5), dtype=np.int64))[0]  # the ballista
    assert g.shape == (core.n_actions, 20)
    np.testing.assert_array_equal(g[0], np.eye(20)[F["noop"]] + np.eye(20)[F["persist"]])
    tower, knight, archer = 1 + 6, 1 + 8, 1 + 0
    assert g[tower, F["tower"]] == 1 and g[tower, F["enemy"]] == 1 and g[tower, F["mobile"]] == 0
    assert g[knight, F["knight"]] == 1 and g[knight, F["mobile"]] == 1
    assert g[archer, F["friend"]] == 1 and g[archer, F["enemy"]] == 0
    assert g[tower, F["outranges_me"]] == 0  # 6 < 8
    diagonal = np.hypot(36, 20)
    assert g[tower, F["distance"]] == pytest.approx(np.hypot(31 - 3, 6 - 10) / diagonal, rel=1e-6)
    assert g[tower, F["danger"]] == 0  # standing 8 tiles off: outside reach 6.5 of both
    assert g[tower, F["damage"]] == pytest.approx(45 / 130, rel=1e-6)
    assert g[archer, F["one_hit_kill"]] == 1 and g[tower, F["one_hit_kill"]] == 0  # 80 ≥ 40
    assert g[knight, F["threat"]] == 1  # the only enemy mobile unit is nearest the ballista
    assert g[tower, F["undefended"]] == 0  # the knight lives
    archer_g = core.action_features(state, 0, np.zeros((1, 0), dtype=np.int64))[0]
    assert archer_g[tower, F["outranges_me"]] == 1  # 6 > 4
    assert archer_g[tower, F["danger"]] == 1  # 4 tiles from a tower is inside its reach
    assert archer_g[knight, F["danger"]] == 0
    assert archer_g[tower, F["damage"]] == pytest.approx(5.5 / 130, rel=1e-6)
    assert g[1 + 2, F["in_range"]] == 1  # archer 2, 2 tiles off: exactly the minimum range
    assert g[tower, F["in_range"]] == 0 and archer_g[1 + 1, F["in_range"]] == 1


def test_action_mask() -> None:
    core = BattleCore(1)
    state = start(core, 2)
    state[1, 2 * core.n_units + 8] = 0.0  # the enemy knight of system 1 is dead
    state[1, 2 * core.n_units + 3] = 0.0  # and so is archer 3
    mask = core.action_mask(state, 0)
    assert mask[0].sum() == core.n_actions - 1 and not mask[0, 1]  # all but itself
    assert not mask[1, 9] and not mask[1, 4] and mask[1, 0] and mask[1, 7]
    np.testing.assert_array_equal(core.action_mask(state, 3)[1], np.eye(core.n_actions)[0])
    orders = core.orders(state, np.array([[9, 0, 0, 0, 0, 1]] * 2))
    assert orders[0, 0] == 8 and orders[1, 0] == -1  # dead target: no-op
    assert orders[0, 5] == 0 and orders[1, 5] == 0


def test_unit_features_by_hand() -> None:
    core = BattleCore(1)
    f = core.unit_features()
    assert f.shape == (6, len(UNIT_FEATURE_NAMES))
    enemy = [26.0, np.hypot(26, 8), np.hypot(20, 4)]
    friend = [2, 4, 6, 8, np.hypot(2, 4)]
    expected = [40, 0, 3, 6, 4, 6.2, np.mean(enemy), min(enemy), np.mean(friend)]
    np.testing.assert_allclose(f[0], expected)
    np.testing.assert_allclose(f[5, :6], [110, 5, 80, 0, 8, 3.1])


@pytest.mark.parametrize("number", [1, 2, 3, 4, 5])
def test_expert_wins_and_random_policy_does_not(number: int) -> None:
    core = BattleCore(number)
    theta = expert_theta(core)
    assert np.all(np.abs(theta) <= 10)
    expert = evaluate(core, theta, 200, np.random.default_rng(100 + number))
    assert expert.won.mean() >= 0.95
    random = evaluate(core, np.zeros_like(theta), 200, np.random.default_rng(200 + number))
    if number in (4, 5):
        assert random.won.sum() == 0
    else:
        assert random.won.mean() <= 0.05
    assert expert.returns.mean() > random.returns.mean() + 10


def test_expert_rows_follow_the_unit_types() -> None:
    core = BattleCore(5)
    theta = expert_theta(core)
    for u, kind in enumerate(core.unit_types[: core.n_friendly]):
        np.testing.assert_array_equal(theta[u], EXPERT_ROLES[kind])


def test_render_colours_units_by_side_and_by_override() -> None:
    env = gym.make("bayesrl/TacticalBattle-v0", map=1, render_mode="rgb_array").unwrapped
    env.reset(seed=0)
    image = env.render()
    assert image.shape == (20 * 16, 36 * 16, 3) and image.dtype == np.uint8
    core = env.core
    x, y = (p[0] for p in core.positions(env.state[None]))

    def ring(img: np.ndarray, k: int) -> tuple[int, ...]:  # inside the disc, off the type dot
        return tuple(img[int(y[k] * 16), int(x[k] * 16 + 0.38 * 16)])

    assert ring(image, 0) == (200, 40, 40)  # friendly red
    assert ring(image, 8) == (40, 80, 210)  # enemy blue (the knight)
    assert tuple(image[int(y[0] * 16), int(x[0] * 16)]) == (250, 215, 60)  # archer dot
    env.role_colors = [(0, 255, 0)] * 5 + [(255, 0, 255)]
    recoloured = env.render()
    assert ring(recoloured, 0) == (0, 255, 0) and ring(recoloured, 5) == (255, 0, 255)
    dead = env.state.copy()
    dead[2 * core.n_units + 0] = 0.0
    assert ring(render_battle(core, dead), 0) != (200, 40, 40)
