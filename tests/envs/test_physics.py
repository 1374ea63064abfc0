"""Physical sanity of every domain: controllers that must succeed or fail, invariants."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from bayesrl.envs import AcrobotCore, BicycleCore, CartPoleCore, MountainCarCore, PlanarArmCore
from bayesrl.envs.acrobot import _derivatives, foot_position
from bayesrl.envs.bicycle import bicycle_features
from bayesrl.envs.cartpole import state_feedback
from bayesrl.envs.planar_arm import LINEAR_REST_POSE, tip_position
from bayesrl.envs.rollout import run_controller
from bayesrl.inference.linear_dynamics import fit_linear_dynamics


def test_mountain_car_pumping_reaches_goal_and_push_left_never_does(rng) -> None:
    core = MountainCarCore()
    pump = run_controller(core, core.reference_controller(), 64, rng)
    assert pump.terminated.all()
    assert pump.lengths.max() < 400
    left = run_controller(core, lambda obs, _: np.zeros(len(obs), dtype=np.int64), 64, rng)
    assert not left.terminated.any()
    assert (left.lengths == 400).all()
    np.testing.assert_array_equal(left.returns(), -400.0)


def test_acrobot_energy_pumping_swings_up(rng) -> None:
    core = AcrobotCore()
    traj = run_controller(core, core.reference_controller(), 32, rng)
    assert traj.terminated.mean() >= 0.9
    final = traj.observations[np.arange(32), traj.lengths]
    assert (foot_position(final)[traj.terminated, 1] > 1.0).all()
    idle = run_controller(core, lambda obs, _: np.ones(len(obs), dtype=np.int64), 32, rng)
    assert not idle.terminated.any()


def _acrobot_energy(s: np.ndarray) -> np.ndarray:
    """Kinetic + potential energy of the Sutton & Barto acrobot (unit masses and lengths,
    centres of mass at 0.5, link moments of inertia 1)."""
    t1, t2, w1, w2 = s[..., 0], s[..., 1], s[..., 2], s[..., 3]
    d11 = 0.25 + 1.0 + 0.25 + np.cos(t2) + 2.0
    d12 = 0.25 + 0.5 * np.cos(t2) + 1.0
    d22 = 0.25 + 1.0
    kinetic = 0.5 * d11 * w1**2 + d12 * w1 * w2 + 0.5 * d22 * w2**2
    potential = -9.8 * 0.5 * np.cos(t1) - 9.8 * (np.cos(t1) + 0.5 * np.cos(t1 + t2))
    return kinetic + potential


def test_acrobot_equations_conserve_energy_without_torque() -> None:
    s0 = np.array([2.0, 1.0, 0.5, -0.5])
    sol = solve_ivp(
        lambda _, y: _derivatives(y[None], np.zeros(1))[0], (0, 20), s0, rtol=1e-11, atol=1e-11
    )
    energies = _acrobot_energy(sol.y.T)
    np.testing.assert_allclose(energies, _acrobot_energy(s0), rtol=1e-7)


def test_acrobot_rk4_step_conserves_energy_over_one_swing() -> None:
    core = AcrobotCore()
    state = np.array([[1.0, -0.5, 0.0, 0.0]])
    e0 = _acrobot_energy(state[0])
    for _ in range(10):
        state = core.step(state, np.array([1]), None).state
    assert abs(_acrobot_energy(state[0]) - e0) < 0.05 * abs(e0)


def test_cartpole_pd_balances_for_1000_steps_and_earns_the_bonus(rng) -> None:
    core = CartPoleCore()
    traj = run_controller(core, lambda obs, _: state_feedback(obs, core.force_bound), 16, rng)
    assert (traj.lengths == 1000).all() and not traj.terminated.any()
    assert (traj.rewards[:, -1] > 1000.0).all()
    assert (traj.returns() > 1990.0).all()
    idle = run_controller(core, lambda obs, _: np.zeros((len(obs), 1)), 16, rng)
    assert idle.terminated.all() and idle.lengths.max() < 200


def test_cartpole_reward_by_hand() -> None:
    core = CartPoleCore(angle_cost=2.0, position_cost=0.5)
    state = np.array([[1.0, 0.0, 0.1, 0.0, 0.0]])
    result = core.step(state, np.array([[0.0]]), None)
    x, theta = result.state[0, 0], result.state[0, 2]
    assert x == 1.0 and theta == 0.1  # explicit Euler: positions move with the old velocities
    assert result.reward[0] == pytest.approx(1.0 - 2.0 * 0.01 - 0.5 * 1.0)
    penalty = CartPoleCore(reward_mode="penalty", fall_penalty=50.0)
    fallen = penalty.step(np.array([[0.0, 0.0, 0.5, 0.0, 0.0]]), np.array([[0.0]]), None)
    assert fallen.terminated[0]
    assert fallen.reward[0] == pytest.approx(-1.0 * 0.25 - 50.0)


def test_cartpole_is_mirror_symmetric() -> None:
    core = CartPoleCore()
    state = np.array([[0.3, -0.2, 0.05, 0.4, 0.0]])
    mirror = state * np.array([-1, -1, -1, -1, 1])
    for force in (-0.6, 0.1, 1.0):
        a = core.step(state, np.array([[force]]), None).state
        b = core.step(mirror, np.array([[-force]]), None).state
        np.testing.assert_allclose(b, a * np.array([-1, -1, -1, -1, 1]), atol=1e-15)


def test_planar_arm_forward_kinematics_by_hand() -> None:
    angles = np.array([[0.0, 0.0, 0.0], [0.0, np.pi / 2, 0.0], [np.pi / 2, -np.pi / 2, np.pi]])
    np.testing.assert_allclose(
        tip_position(angles), [[3.0, 0.0], [1.0, 2.0], [0.0, 1.0]], atol=1e-12
    )


def test_planar_arm_reaches_target_with_jacobian_transpose(rng) -> None:
    core = PlanarArmCore()
    traj = run_controller(core, core.reference_controller(), 32, rng)
    assert traj.terminated.all()
    assert (traj.rewards[np.arange(32), traj.lengths - 1] > 9.0).all()


def test_planar_arm_velocity_settles_at_dt_over_one_minus_damping() -> None:
    core = PlanarArmCore(target=(0.0, 0.5))
    state = np.zeros((1, 6))
    for _ in range(200):
        state = core.step(state, np.array([[1, 0, 1]]), None).state
    np.testing.assert_allclose(state[0, 3:], [0.5, -0.5, 0.5], rtol=1e-8)


def test_bicycle_noop_falls_and_lean_correction_keeps_it_up(rng) -> None:
    core = BicycleCore(max_steps=5000)
    noop = run_controller(core, lambda obs, _: np.full(len(obs), 4), 16, rng)
    assert noop.terminated.all()
    assert noop.lengths.max() < 500
    balanced = run_controller(core, core.reference_controller(), 16, rng)
    assert not balanced.terminated.any()
    assert balanced.lengths.min() >= 10 * noop.lengths.max()


def test_bicycle_upright_equilibrium_and_gravity() -> None:
    core = BicycleCore(displacement_noise=0.0)
    upright = core.reset(1, None)
    after = core.step(upright, np.array([4]), None)
    np.testing.assert_array_equal(after.state[0, :4], 0.0)
    leaning = upright.copy()
    leaning[0, 0] = 0.01
    after = core.step(leaning, np.array([4]), None)
    assert after.state[0, 1] > 0.0  # gravity accelerates the lean


def test_bicycle_is_mirror_symmetric() -> None:
    core = BicycleCore(displacement_noise=0.0)
    state = core.reset(1, None)
    state[0, :4] = [0.05, -0.1, 0.2, 0.3]
    mirror = state.copy()
    mirror[0, :4] *= -1
    swap = {0: 1, 1: 0, 2: 3, 3: 2, 4: 4}
    for action in range(5):
        a = core.step(state, np.array([action]), None).state[0, :4]
        b = core.step(mirror, np.array([swap[action]]), None).state[0, :4]
        np.testing.assert_allclose(b, -a, atol=1e-15)


def test_bicycle_fall_penalty_and_squared_change_reward() -> None:
    core = BicycleCore(displacement_noise=0.0)
    state = core.reset(1, None)
    state[0, 0] = np.pi / 15 - 1e-6
    state[0, 1] = 0.5
    result = core.step(state, np.array([4]), None)
    assert result.terminated[0]
    change = (state[0, 0] - result.state[0, 0]) ** 2
    assert result.reward[0] == pytest.approx(-change - 10.0)


def test_bicycle_keeps_frame_length_and_features() -> None:
    core = BicycleCore()
    rng = np.random.default_rng(0)
    state = core.reset(1, rng)
    for _ in range(300):
        state = core.step(state, np.array([1]), rng).state
    front, back = state[0, 4:6], state[0, 6:8]
    assert np.hypot(*(front - back)) == pytest.approx(1.11)
    obs = core.observe(state)
    phi = bicycle_features(obs)
    assert phi.shape == (1, 20)
    w, wd, t, _, psi = obs[0] / np.array([np.pi / 15, 1.0, 80 * np.pi / 180, 1.0, np.pi])
    psi_bar = np.sign(psi) - psi
    np.testing.assert_allclose(phi[0, [0, 5, 13, 19]], [1.0, w * wd, w**2 * t, psi_bar * t])
    np.testing.assert_array_equal(bicycle_features(obs, 14), phi[:, :14])


def _random_torques(obs, rng):
    return rng.integers(0, 2, (len(obs), 3))


@pytest.mark.parametrize(
    ("kwargs", "exact"),
    [({"kinematics": "linear", "reward_mode": "squared-distance"}, True), ({}, False)],
)
def test_the_linear_arm_is_exactly_linear_in_mboas_generic_features(kwargs, exact, rng) -> None:
    """Sec. 5.3.5: the arm's transition and reward are linear, so MBOA's least-squares fit on
    the generic features (eq. 5.4) predicts fresh transitions exactly. Fitted on random
    torques, which never reach the goal (the goal bonus is an indicator, outside the span);
    the forward arm's kinematics and −‖d‖ are not in the span, and its fit is off."""
    core = PlanarArmCore(**kwargs)
    train = run_controller(core, _random_torques, 16, rng)
    test = run_controller(core, _random_torques, 16, rng)
    assert not (train.terminated.any() or test.terminated.any())
    model = fit_linear_dynamics(train, core)
    n = test.mask.shape[1]
    s, s_next = test.observations[:, :n][test.mask], test.observations[:, 1 : n + 1][test.mask]
    next_obs, reward = model.predict(s, test.actions[test.mask])
    obs_error = np.abs(next_obs - s_next).max()
    reward_error = np.abs(reward - test.rewards[test.mask]).max()
    if exact:
        assert obs_error < 1e-9 and reward_error < 1e-9
    else:
        assert obs_error > 1e-3 and reward_error > 1e-2


def test_linear_arm_tip_is_forward_kinematics_to_first_order_at_the_rest_pose(rng) -> None:
    core = PlanarArmCore(kinematics="linear")
    rest = np.asarray(LINEAR_REST_POSE)
    np.testing.assert_allclose(core.tip(rest[None]), tip_position(rest[None]), atol=1e-15)
    step = 1e-4 * rng.standard_normal((8, 3))
    # Forward kinematics and the linear tip differ by O(|step|^2), not O(|step|).
    gap = np.abs(core.tip(rest + step) - tip_position(rest + step)).max()
    assert gap < 1e-7 < np.abs(core.tip(rest + step) - core.rest_tip).max()
    assert np.linalg.matrix_rank(core.rest_jacobian) == 2
    assert np.linalg.matrix_rank(PlanarArmCore().rest_jacobian) == 1


def test_linear_arm_reaches_target_with_its_constant_jacobian(rng) -> None:
    core = PlanarArmCore(kinematics="linear", reward_mode="squared-distance")
    traj = run_controller(core, core.reference_controller(), 32, rng)
    assert traj.terminated.all()
    # Reward -d^2 per step: the last step's bonus 10 minus at most 0.1^2.
    last = traj.rewards[np.arange(32), traj.lengths - 1]
    assert (last >= 10.0 - core.goal_radius**2).all()
    state = core.reset(4, rng)
    result = core.step(state, np.array([[1, 0, 1]] * 4), rng)
    d = core.observe(result.state)[:, 6:8]
    np.testing.assert_allclose(result.reward, -(d**2).sum(axis=1), rtol=1e-14)
