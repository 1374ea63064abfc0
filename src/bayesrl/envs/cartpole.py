"""Cart-pole balancing with a bounded force, the thesis's balance variant (ch. 5, 6)."""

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

GRAVITY = 9.8
MASS_CART = 1.0
MASS_POLE = 0.1
TOTAL_MASS = MASS_CART + MASS_POLE
HALF_LENGTH = 0.5
POLEMASS_LENGTH = MASS_POLE * HALF_LENGTH
TAU = 0.02
THETA_THRESHOLD = 12 * 2 * np.pi / 360
X_THRESHOLD = 2.4
ACTION_MODES = ("continuous", "discrete")
REWARD_MODES = ("balance", "penalty")
FEATURE_SCALE = np.array([X_THRESHOLD, 2.0, THETA_THRESHOLD, 2.0])
#: The typical box's half-widths (:meth:`CartPoleCore.typical_box`): the ch. 6 feature scale.
TYPICAL_SCALE = np.array([X_THRESHOLD / 2, 1.0, 0.1, 0.5])
FEATURE_SCALES = {"failure": FEATURE_SCALE, "typical": TYPICAL_SCALE}


def cartpole_features(obs: FloatArray, scale: FloatArray = FEATURE_SCALE) -> FloatArray:
    """φ(s) = (x / 2.4, ẋ / 2, ω / 12°, ω̇ / 2): the state scaled by its failure bounds, or by
    the half-widths ``scale`` (:data:`FEATURE_SCALES`).

    The thesis (sec. 5.3.4, 6.4.1) writes the features as (v, v′, ω, ω′) and calls v "the
    velocity"; we read (v, v′) as the cart's position and its rate of change, the two cart
    state variables, since the reward penalises the cart's distance from the centre. The
    scaling is ours: holding the pole needs a force gain above (M + m)·g ≈ 10.8 N/rad on ω,
    out of reach of parameters in the thesis's box [−1, 1]^4 on the raw state.
    """
    return np.asarray(obs, dtype=np.float64) / scale


#: The reference controller's gains on (x, ẋ, ω, ω̇), in newtons per unit of each
#: (:func:`state_feedback`).
REFERENCE_GAINS = np.array([1.0, 2.0, 30.0, 5.0])


#: Logit contrast of the ch. 6 expert's target policy (:func:`target_along_gains`).
PREFERENCE_TARGET_CONTRAST = 8.0


def target_along_gains(
    feature_scale: str = "typical", contrast: float = PREFERENCE_TARGET_CONTRAST
) -> FloatArray:
    """θ* of the ch. 6 cart-pole expert: a softmax policy over (push left, none, push right).

    Its push-right minus push-left logits are ``contrast`` times the unit vector of the
    reference gains (:data:`REFERENCE_GAINS`) on the features of ``feature_scale``, the
    no-push logit 0: a hand-designed target inside the learner's policy class, as the model
    of sec. 6.2 assumes (the expert's answers come from a latent θ*). At contrast 8 it
    balances for the whole 1000-step episode from most starts (mean return about −2 against
    −0.8 for the bang-bang reference and −100 for the prior's policies), which the bang-bang
    reference itself cannot be taught as: near upright a linear softmax is close to
    uniform, so its answers pulled the exact posterior towards failing policies
    (docs/decisions.md). Flattened as the softmax policy's 3 x 4 parameters.
    """
    direction = REFERENCE_GAINS * FEATURE_SCALES[feature_scale]
    direction = direction / np.linalg.norm(direction)
    theta = np.zeros((3, 4))
    theta[2], theta[0] = contrast / 2 * direction, -contrast / 2 * direction
    return theta.ravel()


def state_feedback(obs: FloatArray, force_bound: float = 5.0) -> FloatArray:
    """The reference controller: F = 1·x + 2·ẋ + 30·ω + 5·ω̇ newtons, as the action F / F_max.

    The positive position gains are the non-minimum-phase sign: to bring the cart back the
    controller first lets the pole lean towards the centre.
    """
    return np.clip(obs[:, :4] @ REFERENCE_GAINS / force_bound, -1.0, 1.0)[:, None]


class CartPoleCore(ScalarCore):
    """Batched cart-pole: Gymnasium's ``CartPole-v1`` equations (explicit Euler, τ = 0.02).

    State = (x, ẋ, ω, ω̇, t) with t the step count (for the 1000-step bonus); the
    observation drops t. See :class:`CartPoleEnv`.
    """

    observation_names: ClassVar[tuple[str, ...]] = ("x", "x_dot", "omega", "omega_dot")

    name: ClassVar[str] = "cartpole"
    kernel_actions: ClassVar[FloatArray] = np.array([[-1.0], [0.0], [1.0]])
    preference_task: ClassVar[PreferenceTask] = PreferenceTask(
        {
            "action_mode": "discrete",
            "reward_mode": "penalty",
            "max_steps": 1000,
            "feature_scale": "typical",
        },
        K=20,
        horizon=1000,
        description="softmax over (left, none, right) with push-right minus push-left logits "
        "8 × the unit direction of the linear state feedback 1·x + 2·ẋ + 30·ω + 5·ω̇ on the "
        "typical-box features (an in-class θ*)",
        target_theta=lambda core: target_along_gains(core.feature_scale),
    )

    def __init__(
        self,
        action_mode: str = "continuous",
        reward_mode: str = "balance",
        force_bound: float = 5.0,
        max_steps: int = 1000,
        angle_cost: float = 1.0,
        position_cost: float = 0.1,
        bonus: float = 1000.0,
        fall_penalty: float = 100.0,
        feature_scale: str = "failure",
    ) -> None:
        self.action_mode = check_choice("action_mode", action_mode, ACTION_MODES)
        self.feature_scale = check_choice("feature_scale", feature_scale, tuple(FEATURE_SCALES))
        self._scale = FEATURE_SCALES[self.feature_scale]
        self.reward_mode = check_choice("reward_mode", reward_mode, REWARD_MODES)
        self.force_bound = check_positive("force_bound", force_bound)
        self.max_steps = check_positive_int("max_steps", max_steps)
        self.angle_cost = check_nonnegative("angle_cost", angle_cost)
        self.position_cost = check_nonnegative("position_cost", position_cost)
        self.bonus = check_nonnegative("bonus", bonus)
        self.fall_penalty = check_nonnegative("fall_penalty", fall_penalty)
        big = np.finfo(np.float64).max
        high = np.array([X_THRESHOLD * 2, big, THETA_THRESHOLD * 2, big])
        self.observation_space = spaces.Box(low=-high, high=high, dtype=np.float64)
        if self.action_mode == "continuous":
            self.action_space = spaces.Box(low=-1.0, high=1.0, shape=(1,), dtype=np.float64)
        else:
            self.action_space = spaces.Discrete(3)
        self.n_features = 4

    def force(self, action: NDArray[Any]) -> FloatArray:
        """The force on the cart: F·a for continuous a in [−1, 1], or −F, 0, +F for 0, 1, 2."""
        if self.action_mode == "continuous":
            return self.force_bound * np.asarray(action, dtype=np.float64)[:, 0]
        return (np.asarray(action) - 1.0) * self.force_bound

    def reset(self, n: int, rng: np.random.Generator) -> FloatArray:
        n = check_positive_int("n", n)
        return np.concatenate([rng.uniform(-0.05, 0.05, size=(n, 4)), np.zeros((n, 1))], axis=1)

    def step(self, state: FloatArray, action: NDArray[Any], rng: np.random.Generator) -> StepResult:
        x, x_dot, theta, theta_dot, t = (state[:, i] for i in range(5))
        force = self.force(action)
        costheta, sintheta = np.cos(theta), np.sin(theta)
        temp = (force + POLEMASS_LENGTH * np.square(theta_dot) * sintheta) / TOTAL_MASS
        thetaacc = (GRAVITY * sintheta - costheta * temp) / (
            HALF_LENGTH * (4.0 / 3.0 - MASS_POLE * np.square(costheta) / TOTAL_MASS)
        )
        xacc = temp - POLEMASS_LENGTH * thetaacc * costheta / TOTAL_MASS
        # Written column by column into one array (no stacking copies).
        next_state = np.empty_like(state)
        x = np.add(x, TAU * x_dot, out=next_state[:, 0])
        np.add(x_dot, TAU * xacc, out=next_state[:, 1])
        theta = np.add(theta, TAU * theta_dot, out=next_state[:, 2])
        np.add(theta_dot, TAU * thetaacc, out=next_state[:, 3])
        t = np.add(t, 1.0, out=next_state[:, 4])
        failed = (np.abs(x) > X_THRESHOLD) | (np.abs(theta) > THETA_THRESHOLD)  # terminal()
        cost = self.angle_cost * theta**2 + self.position_cost * x**2
        if self.reward_mode == "balance":
            reward = 1.0 - cost + np.where(~failed & (t == self.max_steps), self.bonus, 0.0)
        else:
            reward = -cost - np.where(failed, self.fall_penalty, 0.0)
        return StepResult(next_state, reward, failed)

    def observe(self, state: FloatArray) -> FloatArray:
        return state[:, :4]

    # -- one system in Python floats: the same operations in the same order as ``step`` ----

    render_fps: ClassVar[int] = 50  # 1 / τ

    def reset_one(self, rng: np.random.Generator) -> tuple[float, ...]:
        return tuple(self.reset(1, rng)[0].tolist())

    def step_one(
        self, state: tuple[float, ...], action: Any, rng: np.random.Generator
    ) -> tuple[tuple[float, ...], float, bool]:
        x, x_dot, theta, theta_dot, t = state
        if self.action_mode == "continuous":
            force = self.force_bound * float(action[0])
        else:
            force = (action - 1.0) * self.force_bound
        costheta, sintheta = math.cos(theta), math.sin(theta)
        temp = (force + POLEMASS_LENGTH * (theta_dot * theta_dot) * sintheta) / TOTAL_MASS
        thetaacc = (GRAVITY * sintheta - costheta * temp) / (
            HALF_LENGTH * (4.0 / 3.0 - MASS_POLE * (costheta * costheta) / TOTAL_MASS)
        )
        xacc = temp - POLEMASS_LENGTH * thetaacc * costheta / TOTAL_MASS
        x = x + TAU * x_dot
        x_dot = x_dot + TAU * xacc
        theta = theta + TAU * theta_dot
        theta_dot = theta_dot + TAU * thetaacc
        t = t + 1.0
        failed = abs(x) > X_THRESHOLD or abs(theta) > THETA_THRESHOLD
        cost = self.angle_cost * (theta * theta) + self.position_cost * (x * x)
        if self.reward_mode == "balance":
            reward = 1.0 - cost + (self.bonus if not failed and t == self.max_steps else 0.0)
        else:
            reward = -cost - (self.fall_penalty if failed else 0.0)
        return (x, x_dot, theta, theta_dot, t), reward, failed

    def observe_one(self, state: tuple[float, ...]) -> FloatArray:
        return np.array(state[:4])

    def frame(self, state: FloatArray, path: FloatArray | None = None) -> NDArray[np.uint8]:
        """The cart (black) on its track, the pole (tan) on its axle (blue), Gymnasium's picture;
        red marks at the ±2.4 m track bounds."""
        canvas = Canvas(600, 400, scale=600 / (2.5 * X_THRESHOLD), origin=(0.0, 0.0))
        cart_y = -0.5
        canvas.line((-2 * X_THRESHOLD, cart_y - 0.15), (2 * X_THRESHOLD, cart_y - 0.15), (0, 0, 0))
        for bound in (-X_THRESHOLD, X_THRESHOLD):
            canvas.bar((bound, cart_y - 0.3), (bound, cart_y), 0.03, (200, 40, 40))
        x, theta = float(state[0]), float(state[2])
        w, h = 0.5, 0.3
        canvas.polygon(
            [(x - w / 2, cart_y - h / 2), (x - w / 2, cart_y + h / 2),
             (x + w / 2, cart_y + h / 2), (x + w / 2, cart_y - h / 2)],
            (0, 0, 0),
        )  # fmt: skip
        axle = (x, cart_y + h / 4)
        tip = (x + 2 * HALF_LENGTH * math.sin(theta), axle[1] + 2 * HALF_LENGTH * math.cos(theta))
        canvas.bar(axle, tip, 0.1, (202, 152, 101))
        canvas.circle(axle, 5, (129, 132, 203))
        return canvas.to_array()

    def terminal(self, obs: FloatArray) -> NDArray[np.bool_]:
        return np.asarray(
            (np.abs(obs[..., 0]) > X_THRESHOLD) | (np.abs(obs[..., 2]) > THETA_THRESHOLD)
        )

    def features(self, obs: FloatArray) -> FloatArray:
        """φ(s): the state over ``feature_scale``'s half-widths. ``failure`` (the default,
        ch. 5: :func:`cartpole_features`) divides by the failure bounds; ``typical`` (the
        ch. 6 preference task) by :meth:`typical_box`, where a balancing policy keeps the
        system. A softmax policy that imitates the bang-bang target needs a logit contrast
        of about 10–19 per unit of the failure-scaled features, several times what
        θ* ~ N(0, 2 I) (sec. 6.4.1) puts on it; on the typical scale the features near
        balance are 2–4 times larger and the needed contrast is within the prior's reach."""
        return cartpole_features(obs, self._scale)

    def observation_box(self) -> tuple[FloatArray, FloatArray]:
        """x ∈ ±2.4, ẋ ∈ ±3, ω ∈ ±0.21 (the 12° failure angle), ω̇ ∈ ±3.5."""
        high = np.array([X_THRESHOLD, 3.0, 0.21, 3.5])
        return -high, high

    def typical_box(self) -> tuple[FloatArray, FloatArray]:
        """Where a balancing policy keeps the system: half the track (±1.2 m), ±1 m/s,
        ±0.1 rad (about half the 12° failure angle) and ±0.5 rad/s."""
        return -TYPICAL_SCALE.copy(), TYPICAL_SCALE.copy()

    def reference_controller(self) -> Controller:
        """:func:`state_feedback`: as a force, or bang-bang on its sign (discrete actions)."""
        bound = self.force_bound

        def force(obs: FloatArray, rng: np.random.Generator | None = None) -> FloatArray:
            return state_feedback(obs, bound)

        def bang_bang(obs: FloatArray, rng: np.random.Generator | None = None) -> NDArray[Any]:
            return (np.sign(state_feedback(obs)[:, 0]) + 1).astype(np.int64)

        return force if self.action_mode == "continuous" else bang_bang

    def query_starts(self, n: int, rng: np.random.Generator) -> FloatArray:
        """P̂0 for cart-pole: x ∈ ±1.2, ẋ ∈ ±0.5, ω ∈ ±6°, ω̇ ∈ ±0.5 (half the failure bounds)."""
        scale = np.array([X_THRESHOLD / 2, 0.5, THETA_THRESHOLD / 2, 0.5])
        state = rng.uniform(-1.0, 1.0, (n, 4)) * scale
        return np.concatenate([state, np.zeros((n, 1))], axis=1)


class CartPoleEnv(CoreEnv):
    """
    ## Description

    Keep a pole upright on a cart that must also stay near the centre of a bounded track
    (thesis sec. 5.3.4, 6.4.1). Physics are Gymnasium's ``CartPole-v1`` (g = 9.8, cart 1.0,
    pole 0.1, half-length 0.5, τ = 0.02, explicit Euler); the agent's force is bounded more
    tightly (5 N rather than 10 N) and the reward penalises unstable behaviour.

    ## Action Space

    - ``action_mode="continuous"`` (ch. 5, the linear policy a = θ·φ(s) + ε):
      ``Box(-1, 1, (1,))``; the force on the cart is ``force_bound``·a.
    - ``action_mode="discrete"`` (ch. 6, softmax over 3 actions): ``Discrete(3)``, force
      −``force_bound``, 0, +``force_bound``.

    ## Observation Space

    ``Box(float64, (4,))``: cart position x, cart velocity ẋ, pole angle ω (rad), pole angular
    velocity ω̇.

    ## Rewards

    - ``"balance"`` (ch. 5): 1 − ``angle_cost``·ω² − ``position_cost``·x² per step, plus
      ``bonus`` on the step that reaches ``max_steps`` without failing.
    - ``"penalty"`` (ch. 6): −``angle_cost``·ω² − ``position_cost``·x² per step and
      −``fall_penalty`` on failure (without it falling early would be cheapest).

    ## Starting State

    (x, ẋ, ω, ω̇) each ~ U(−0.05, 0.05), as Gymnasium.

    ## Episode End

    Terminated when |ω| > 12° or |x| > 2.4; truncated after ``max_steps``.

    ## Arguments

    - ``action_mode`` (str, default ``"continuous"``).
    - ``reward_mode`` (str, default ``"balance"``).
    - ``force_bound`` (float, default 5.0 N): bound on the force ("more restricted").
    - ``max_steps`` (int, default 1000).
    - ``angle_cost`` (float, default 1.0, ours), ``position_cost`` (float, default 0.1,
      ours), ``bonus`` (float, default 1000), ``fall_penalty`` (float, default 100, ours).

    - ``render_mode`` (``None``, ``"rgb_array"`` or ``"human"``).

    The policy features φ(s) are :func:`cartpole_features`.
    """

    metadata = env_metadata(CartPoleCore)

    def __init__(self, render_mode: str | None = None, **kwargs: Any) -> None:
        super().__init__(CartPoleCore(**kwargs), render_mode)
