"""Randløv & Alstrøm's (1998) bicycle, as used by LSPI (thesis sec. 5.3.6, 6.4.1)."""

from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from bayesrl.envs.core import (
    Controller,
    CoreEnv,
    PreferenceTask,
    ScalarCore,
    StepResult,
    env_metadata,
)
from bayesrl.envs.rendering import Canvas
from bayesrl.utils import (
    FloatArray,
    check_choice,
    check_nonnegative,
    check_positive,
    check_positive_int,
)

DT = 0.01
SPEED = 10.0 / 3.6
G = 9.82
D_CM = 0.3
C = 0.66
H = 0.94
L = 1.11
R = 0.34
M_C = 15.0
M_D = 1.7
M_P = 60.0
M = M_C + M_P
SIGMA_DOT = SPEED / R
I_BIKE = 13.0 / 3.0 * M_C * H**2 + M_P * (H + D_CM) ** 2
I_DC = M_D * R**2
I_DV = 1.5 * M_D * R**2
I_DL = 0.5 * M_D * R**2
MAX_HANDLEBAR = 80.0 * np.pi / 180.0
FALL_ANGLE = np.pi / 15.0
REWARD_MODES = ("squared-change", "lean")
FEATURE_SETS = (20, 14)
DEFAULT_MAX_STEPS = {"squared-change": 60_000, "lean": 30_000}

# State columns.
OMEGA, OMEGA_DOT, THETA, THETA_DOT, X_F, Y_F, X_B, Y_B, PSI = range(9)


def bicycle_features(obs: FloatArray, n_features: int = 20) -> FloatArray:
    """The LSPI bicycle basis (Lagoudakis & Parr 2003), one copy per action in the policy.

    (1, ω, ω̇, ω², ω̇², ωω̇, θ, θ̇, θ², θ̇², θθ̇, ωθ, ωθ², ω²θ, ψ, ψ², ψθ, ψ̄, ψ̄², ψ̄θ) with ψ the
    angle to the goal and ψ̄ = sgn(ψ)·π − ψ. With 5 actions the softmax policy has 100
    parameters (thesis sec. 5.3.6). ``n_features=14`` keeps only the balance terms (no ψ).

    The angles enter scaled to [−1, 1] by their ranges (ours): ω / (π/15), θ / 80°, and ψ, ψ̄
    / π; the rates ω̇, θ̇ (rad/s) are already of order one. Without it, the lean ω ≤ 0.21
    would barely move the logits of a policy in the thesis's search box [−1, 1]^100.

    Args:
        obs: ``... x 5`` observations (ω, ω̇, θ, θ̇, ψ).
        n_features: 20 (thesis) or 14.
    """
    if n_features not in FEATURE_SETS:
        raise ValueError(f"n_features must be 20 or 14, got {n_features!r}")
    w, wd, t, td, psi = (obs[..., i] for i in range(5))
    psi_bar = (np.sign(psi) * np.pi - psi) / np.pi
    w, t, psi = w / FALL_ANGLE, t / MAX_HANDLEBAR, psi / np.pi
    cols = [np.ones_like(w), w, wd, w**2, wd**2, w * wd, t, td, t**2, td**2, t * td, w * t]
    cols += [w * t**2, w**2 * t]
    if n_features == 20:
        cols += [psi, psi**2, psi * t, psi_bar, psi_bar**2, psi_bar * t]
    return np.stack(cols, axis=-1)


def _wrap_angle(x: FloatArray) -> FloatArray:
    return (x + np.pi) % (2.0 * np.pi) - np.pi


def _sign(x: float) -> float:
    """``np.sign`` of one float (0.0 at zero)."""
    return 1.0 if x > 0 else (-1.0 if x < 0 else 0.0)


# The one-system step's tan, arctan, arcsin and arctan2 are numpy's, on one float: numpy
# builds for AVX-512 use their own SIMD versions of these, which differ from the C library's
# (math's) in the last bit (0.1–8% of arguments, measured), while numpy on one value runs
# the same loop as on a batch. sin, cos and sqrt are the C library's in numpy too.
def _tan(x: float) -> float:
    return float(np.tan(x))


def _atan(x: float) -> float:
    return float(np.arctan(x))


def _asin(x: float) -> float:
    return float(np.arcsin(x))


def _atan2(y: float, x: float) -> float:
    return float(np.arctan2(y, x))


def lean_correcting(obs: FloatArray, rng: np.random.Generator | None = None) -> NDArray[np.int64]:
    """The reference controller: steer into the fall.

    Turn the handlebars towards the set point θ* = 2.5·ω + 0.5·ω̇ (radians): push torque
    towards θ* when the handlebar rate does not already carry it there, else do nothing.
    """
    omega, omega_dot, theta, theta_dot = obs[:, 0], obs[:, 1], obs[:, 2], obs[:, 3]
    target = 2.5 * omega + 0.5 * omega_dot
    error = target - (theta + 0.1 * theta_dot)
    action = np.full(len(obs), 4, dtype=np.int64)
    action[error > 0.002] = 1
    action[error < -0.002] = 0
    return action


class BicycleCore(ScalarCore):
    """Batched bicycle balancing and riding dynamics. See :class:`BicycleEnv`.

    State columns: ω, ω̇, θ, θ̇, x_f, y_f, x_b, y_b, ψ (heading). The observation is
    (ω, ω̇, θ, θ̇, ψ_goal) with ψ_goal the angle from the heading to the goal.
    """

    observation_names: ClassVar[tuple[str, ...]] = (
        "omega",
        "omega_dot",
        "theta",
        "theta_dot",
        "psi",
    )

    name: ClassVar[str] = "bicycle"
    #: (torque ∈ {−1, 0, 1}, displacement ∈ {−0.02, 0, 0.02}) of each of the five actions.
    kernel_actions: ClassVar[FloatArray] = np.array(
        [[-1.0, 0.0], [1.0, 0.0], [0.0, -0.02], [0.0, 0.02], [0.0, 0.0]]
    )
    preference_task: ClassVar[PreferenceTask] = PreferenceTask(
        {"reward_mode": "lean", "max_steps": 30_000},
        K=300,
        horizon=30_000,
        description=(
            "turn the handlebars towards a set point proportional to the lean (steer into the fall)"
        ),
    )

    def __init__(
        self,
        reward_mode: str = "squared-change",
        max_steps: int | None = None,
        torque_scale: float = 2.0,
        displacement_noise: float = 0.02,
        fall_penalty: float = 10.0,
        lean_penalty: float = 1.0,
        goal: tuple[float, float] = (0.0, 1000.0),
        init_noise: float = 0.0,
        n_features: int = 20,
    ) -> None:
        self.reward_mode = check_choice("reward_mode", reward_mode, REWARD_MODES)
        if max_steps is None:
            max_steps = DEFAULT_MAX_STEPS[self.reward_mode]
        self.max_steps = check_positive_int("max_steps", max_steps)
        self.torque_scale = check_positive("torque_scale", torque_scale)
        self.displacement_noise = check_nonnegative("displacement_noise", displacement_noise)
        self.fall_penalty = check_nonnegative("fall_penalty", fall_penalty)
        self.lean_penalty = check_nonnegative("lean_penalty", lean_penalty)
        goal_arr = np.asarray(goal, dtype=np.float64)
        if goal_arr.shape != (2,) or not np.all(np.isfinite(goal_arr)):
            raise ValueError(f"goal must be a finite (x, y) pair, got {goal!r}")
        self.goal = goal_arr
        self._goal_x, self._goal_y = float(goal_arr[0]), float(goal_arr[1])
        self.init_noise = check_nonnegative("init_noise", init_noise)
        if n_features not in FEATURE_SETS:
            raise ValueError(f"n_features must be 20 or 14, got {n_features!r}")
        self.n_features = int(n_features)
        # (torque, displacement) of LSPI's five actions; index 4 is the no-op.
        self.actions = np.array(
            [[-1.0, 0.0], [1.0, 0.0], [0.0, -0.02], [0.0, 0.02], [0.0, 0.0]]
        ) * np.array([self.torque_scale, 1.0])
        self._actions_one = [(float(t), float(d)) for t, d in self.actions]
        big = np.finfo(np.float64).max
        high = np.array([np.pi, big, MAX_HANDLEBAR, big, np.pi])
        self.observation_space = spaces.Box(low=-high, high=high, dtype=np.float64)
        self.action_space = spaces.Discrete(5)

    def reset(self, n: int, rng: np.random.Generator) -> FloatArray:
        n = check_positive_int("n", n)
        state = np.zeros((n, 9))
        state[:, Y_F] = L  # back tyre at the origin, heading along +y
        if self.init_noise > 0:
            scale = self.init_noise * np.array([FALL_ANGLE, 1.0, MAX_HANDLEBAR, 1.0])
            state[:, :4] = rng.uniform(-1.0, 1.0, size=(n, 4)) * scale
        return state

    def step(self, state: FloatArray, action: NDArray[Any], rng: np.random.Generator) -> StepResult:
        omega, omega_dot = state[:, OMEGA], state[:, OMEGA_DOT]
        theta, theta_dot, psi = state[:, THETA], state[:, THETA_DOT], state[:, PSI]
        torque, displacement = self.actions[action, 0], self.actions[action, 1]
        if self.displacement_noise > 0:
            noise = rng.uniform(-1.0, 1.0, size=len(state))
            displacement = displacement + self.displacement_noise * noise

        # Inverse turning radii; all zero when the handlebars are straight (θ = 0).
        inv_r_f = np.abs(np.sin(theta)) / L
        inv_r_b = np.abs(np.tan(theta)) / L
        tan_t = np.abs(np.tan(theta))
        inv_r_cm = tan_t / np.sqrt((L - C) ** 2 * tan_t**2 + L**2)

        phi = omega + np.arctan(displacement / H)
        omega_ddot = (
            H * M * G * np.sin(phi)
            - np.cos(phi)
            * (
                I_DC * SIGMA_DOT * theta_dot
                + np.sign(theta) * SPEED**2 * (M_D * R * (inv_r_f + inv_r_b) + M * H * inv_r_cm)
            )
        ) / I_BIKE
        theta_ddot = (torque - I_DV * SIGMA_DOT * omega_dot) / I_DL

        new_omega_dot = omega_dot + DT * omega_ddot
        new_omega = omega + DT * new_omega_dot
        new_theta_dot = theta_dot + DT * theta_ddot
        new_theta = np.clip(theta + DT * new_theta_dot, -MAX_HANDLEBAR, MAX_HANDLEBAR)

        # Tyre contact points (Randløv & Alstrøm's update), then re-impose the frame length.
        step_len = SPEED * DT
        front = (
            psi
            + new_theta
            + np.sign(psi + new_theta)
            * np.arcsin(np.minimum(step_len * np.abs(np.sin(new_theta)) / (2 * L), 1.0))
        )
        back = psi + np.sign(psi) * np.arcsin(
            np.minimum(step_len * np.abs(np.tan(new_theta)) / (2 * L), 1.0)
        )
        x_f = state[:, X_F] - step_len * np.sin(front)
        y_f = state[:, Y_F] + step_len * np.cos(front)
        x_b = state[:, X_B] - step_len * np.sin(back)
        y_b = state[:, Y_B] + step_len * np.cos(back)
        length = np.hypot(x_f - x_b, y_f - y_b)
        x_b = x_f - (x_f - x_b) * L / length
        y_b = y_f - (y_f - y_b) * L / length
        new_psi = np.arctan2(-(x_f - x_b), y_f - y_b)

        fell = np.abs(new_omega) > FALL_ANGLE
        if self.reward_mode == "squared-change":
            reward = -((omega - new_omega) ** 2)
        else:
            reward = -self.lean_penalty * np.abs(new_omega)
        reward = reward - np.where(fell, self.fall_penalty, 0.0)
        next_state = np.stack(
            [new_omega, new_omega_dot, new_theta, new_theta_dot, x_f, y_f, x_b, y_b, new_psi],
            axis=-1,
        )
        return StepResult(next_state, reward, fell)

    # -- one system in Python floats: the same operations in the same order as ``step`` ----

    render_fps: ClassVar[int] = 50  # every other step of dt = 0.01 s in real time

    def reset_one(self, rng: np.random.Generator) -> tuple[float, ...]:
        return tuple(self.reset(1, rng)[0].tolist())

    def step_one(
        self, state: tuple[float, ...], action: Any, rng: np.random.Generator
    ) -> tuple[tuple[float, ...], float, bool]:
        omega, omega_dot, theta, theta_dot, x_f, y_f, x_b, y_b, psi = state
        torque, displacement = self._actions_one[action]
        if self.displacement_noise > 0:
            # rng.uniform(-1, 1) is -1 + 2·U: the same draw as the batched step's.
            displacement = displacement + self.displacement_noise * (-1.0 + 2.0 * rng.random())

        sin_t, tan_t = math.sin(theta), abs(_tan(theta))
        inv_r_f = abs(sin_t) / L
        inv_r_b = tan_t / L
        inv_r_cm = tan_t / math.sqrt((L - C) ** 2 * (tan_t * tan_t) + L**2)

        phi = omega + _atan(displacement / H)
        omega_ddot = (
            H * M * G * math.sin(phi)
            - math.cos(phi)
            * (
                I_DC * SIGMA_DOT * theta_dot
                + _sign(theta) * SPEED**2 * (M_D * R * (inv_r_f + inv_r_b) + M * H * inv_r_cm)
            )
        ) / I_BIKE
        theta_ddot = (torque - I_DV * SIGMA_DOT * omega_dot) / I_DL

        new_omega_dot = omega_dot + DT * omega_ddot
        new_omega = omega + DT * new_omega_dot
        new_theta_dot = theta_dot + DT * theta_ddot
        new_theta = min(max(theta + DT * new_theta_dot, -MAX_HANDLEBAR), MAX_HANDLEBAR)

        step_len = SPEED * DT
        sin_nt = math.sin(new_theta)
        front = (
            psi
            + new_theta
            + _sign(psi + new_theta) * _asin(min(step_len * abs(sin_nt) / (2 * L), 1.0))
        )
        back = psi + _sign(psi) * _asin(min(step_len * abs(_tan(new_theta)) / (2 * L), 1.0))
        x_f = x_f - step_len * math.sin(front)
        y_f = y_f + step_len * math.cos(front)
        x_b = x_b - step_len * math.sin(back)
        y_b = y_b + step_len * math.cos(back)
        # numpy's hypot (the C library's), not math.hypot: the two differ in the last bit.
        length = float(np.hypot(x_f - x_b, y_f - y_b))
        x_b = x_f - (x_f - x_b) * L / length
        y_b = y_f - (y_f - y_b) * L / length
        new_psi = _atan2(-(x_f - x_b), y_f - y_b)

        fell = abs(new_omega) > FALL_ANGLE
        if self.reward_mode == "squared-change":
            change = omega - new_omega
            reward = -(change * change)
        else:
            reward = -self.lean_penalty * abs(new_omega)
        reward = reward - (self.fall_penalty if fell else 0.0)
        next_state = (
            new_omega, new_omega_dot, new_theta, new_theta_dot, x_f, y_f, x_b, y_b, new_psi
        )  # fmt: skip
        return next_state, reward, fell

    def _goal_angle_one(self, state: tuple[float, ...]) -> float:
        to_goal = _atan2(-(self._goal_x - state[X_B]), self._goal_y - state[Y_B])
        return (to_goal - state[PSI] + math.pi) % (2.0 * math.pi) - math.pi

    def observe_one(self, state: tuple[float, ...]) -> FloatArray:
        return np.array((*state[:4], self._goal_angle_one(state)))

    def info_one(self, state: tuple[float, ...]) -> dict[str, Any]:
        return {
            "front_tyre": np.array(state[X_F : Y_F + 1]),
            "back_tyre": np.array(state[X_B : Y_B + 1]),
            "heading": np.float64(state[PSI]),
        }

    def frame(self, state: FloatArray, path: FloatArray | None = None) -> NDArray[np.uint8]:
        """The bicycle seen from above, and how far it has come.

        Left, a 6 m square around the bicycle on a 1 m ground grid: the tracks of the front
        (orange) and back (grey) tyres, the frame (black), the front wheel turned by the
        handlebar angle (red), the direction of the goal (a green arrow) and the lean ω as a
        bar across the frame (blue; full length at the fall angle). Right, the whole ride from
        the start (origin) to the goal (green disc), with the back tyre's track (grey).
        """
        if path is not None and len(path) > 2000:  # at most ~2000 track points to draw
            path = np.vstack([path[:: len(path) // 1000], path[-1:]])
        canvas = Canvas(800, 400, scale=400 / 6.0, origin=state[[X_B, Y_B]], anchor=(200, 200))
        # A 1 m ground grid, so that riding shows as the ground moving past.
        cx, cy = float(state[X_B]), float(state[Y_B])
        for k in range(-4, 5):
            gx, gy = math.floor(cx) + k, math.floor(cy) + k
            canvas.line((gx, cy - 4), (gx, cy + 4), (225, 225, 225))
            canvas.line((cx - 4, gy), (cx + 4, gy), (225, 225, 225))
        if path is not None and len(path) > 1:
            canvas.polyline(path[:, [X_B, Y_B]], (150, 150, 150), 2)
            canvas.polyline(path[:, [X_F, Y_F]], (240, 150, 40), 2)
        back, front = state[[X_B, Y_B]], state[[X_F, Y_F]]
        heading = front - back
        heading = heading / np.hypot(*heading)
        canvas.bar(back, front, 0.08, (0, 0, 0))
        wheel = float(state[PSI] + state[THETA])
        direction = np.array([-math.sin(wheel), math.cos(wheel)]) * 0.35
        canvas.bar(front - direction, front + direction, 0.1, (210, 40, 40))
        canvas.bar(back - heading * 0.35, back + heading * 0.35, 0.1, (60, 60, 60))
        lean = float(state[OMEGA]) / FALL_ANGLE
        side = np.array([heading[1], -heading[0]])
        middle = (back + front) / 2
        canvas.bar(middle, middle + side * 1.5 * lean, 0.12, (40, 80, 210))
        to_goal = self.goal - back
        to_goal = to_goal / max(float(np.hypot(*to_goal)), 1e-12)
        canvas.bar(back + to_goal * 2.0, back + to_goal * 4.0, 0.12, (40, 160, 60))
        canvas.rect_px(400, 0, 2, 400, (0, 0, 0))
        # The overview: the start, the goal and the ride at one scale.
        points = np.vstack([[0.0, 0.0], self.goal, state[[X_B, Y_B]]])
        if path is not None:
            points = np.vstack([points, path[:, [X_B, Y_B]]])
        low, high = points.min(axis=0), points.max(axis=0)
        span = max(float(np.max(high - low)), 1.0) * 1.15
        overview = Canvas(400, 400, scale=400 / span, origin=(low + high) / 2)
        overview.circle((0.0, 0.0), 4, (0, 0, 0))
        overview.circle(self.goal, 10, (40, 160, 60))
        if path is not None and len(path) > 1:
            overview.polyline(path[:, [X_B, Y_B]], (150, 150, 150), 2)
        overview.circle(state[[X_B, Y_B]], 5, (210, 40, 40))
        canvas.surface.blit(overview.surface, (402, 0), (0, 0, 398, 400))
        return canvas.to_array()

    def goal_angle(self, state: FloatArray) -> FloatArray:
        """Angle ψ from the heading to the direction of the goal, in [−π, π)."""
        to_goal = np.arctan2(-(self.goal[0] - state[:, X_B]), self.goal[1] - state[:, Y_B])
        return _wrap_angle(to_goal - state[:, PSI])

    def observe(self, state: FloatArray) -> FloatArray:
        return np.concatenate([state[:, :4], self.goal_angle(state)[:, None]], axis=1)

    def features(self, obs: FloatArray) -> FloatArray:
        return bicycle_features(obs, self.n_features)

    def terminal(self, obs: FloatArray) -> NDArray[np.bool_]:
        return np.asarray(np.abs(obs[..., 0]) > FALL_ANGLE)

    def info(self, state: FloatArray) -> dict[str, FloatArray]:
        return {
            "front_tyre": state[:, [X_F, Y_F]],
            "back_tyre": state[:, [X_B, Y_B]],
            "heading": state[:, PSI],
        }

    def observation_box(self) -> tuple[FloatArray, FloatArray]:
        """ω ∈ ±π/15 (the fall angle), ω̇ ∈ ±1 rad/s, θ ∈ ±80°, θ̇ ∈ ±4 rad/s, ψ ∈ ±π."""
        high = np.array([FALL_ANGLE, 1.0, MAX_HANDLEBAR, 4.0, np.pi])
        return -high, high

    def typical_box(self) -> tuple[FloatArray, FloatArray]:
        """The fall angle, the handlebar limit, ±2 and ±6 rad/s on the rates (a margin over
        what random play reaches, docs/decisions.md) and the goal angle's full turn."""
        high = np.array([FALL_ANGLE, 2.0, MAX_HANDLEBAR, 6.0, np.pi])
        return -high, high

    def reference_controller(self) -> Controller:
        """:func:`lean_correcting`."""
        return lean_correcting

    def query_starts(self, n: int, rng: np.random.Generator) -> FloatArray:
        """P̂0 for the bicycle: near-balanced states only (sec. 6.4.2).

        (ω, ω̇, θ, θ̇) uniform within ±(π/15 · 0.1, 0.1, 80° · 0.05, 0.1), i.e. a tenth of the
        fall angle; upright elsewhere, back tyre at the origin heading along +y. Most other
        states spiral into a fall whatever the policy does, which makes queries uninformative.
        """
        state = np.zeros((n, 9))
        state[:, Y_F] = L
        scale = np.array([0.1 * FALL_ANGLE, 0.1, 0.05 * MAX_HANDLEBAR, 0.1])
        state[:, :4] = rng.uniform(-1.0, 1.0, (n, 4)) * scale
        return state


class BicycleEnv(CoreEnv):
    """
    ## Description

    Balance (and optionally ride towards a goal) a bicycle at a constant 10 km/h by turning
    the handlebars and shifting the rider's weight (Randløv & Alstrøm 1998; Lagoudakis & Parr
    2003; thesis sec. 5.3.6, 6.4.1). Euler integration with dt = 0.01 s; the rider's
    displacement carries uniform noise. The lean angle uses atan(d/h), avoiding a known bug of
    one popular Python port.

    ## Action Space

    ``Discrete(5)``: (handlebar torque T, displacement d) =
    0: (−``torque_scale``, 0), 1: (+``torque_scale``, 0), 2: (0, −0.02), 3: (0, +0.02),
    4: (0, 0), the no-op. The thesis writes the torques as ±1; LSPI used ±2.

    ## Observation Space

    ``Box(float64, (5,))``: lean ω, its rate ω̇, handlebar angle θ (|θ| ≤ 80°), its rate
    θ̇, and the angle ψ from the heading to the goal.

    ## Rewards

    - ``"squared-change"`` (ch. 5): −(ω_t − ω_{t+1})² per step.
    - ``"lean"`` (ch. 6): −``lean_penalty``·|ω_{t+1}| per step.

    Both subtract ``fall_penalty`` on the step the bicycle falls.

    ## Starting State

    Upright, straight, at rest (all zeros), back tyre at the origin heading along +y; with
    ``init_noise`` > 0, (ω, ω̇, θ, θ̇) ~ U(±``init_noise``·(π/15, 1, 80°, 1)).

    ## Episode End

    Terminated when |ω| > π/15 (a fall); truncated after ``max_steps`` (default 60,000 =
    ten simulated minutes for ``"squared-change"``, 30,000 for ``"lean"``).

    ## Arguments

    ``reward_mode``, ``max_steps``, ``torque_scale`` (2.0), ``displacement_noise`` (0.02),
    ``fall_penalty`` (10.0), ``lean_penalty`` (1.0, ours), ``goal`` ((0, 1000), ours),
    ``init_noise`` (0.0), ``n_features`` (20, or 14 for the balance-only basis).

    The policy features φ(s) are :func:`bicycle_features`. ``info`` carries the tyre
    positions and the heading. ``render_mode`` is ``None``, ``"rgb_array"`` or ``"human"``.
    """

    metadata = env_metadata(BicycleCore)

    def __init__(self, render_mode: str | None = None, **kwargs: Any) -> None:
        super().__init__(BicycleCore(**kwargs), render_mode)
