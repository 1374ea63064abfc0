"""Proximal policy optimisation through Stable-Baselines3: a deep model-free baseline.

PPO (Schulman et al. 2017, "Proximal Policy Optimization Algorithms", arXiv:1707.06347) as
implemented by Stable-Baselines3 (Raffin et al. 2021, "Stable-Baselines3: Reliable
Reinforcement Learning Implementations", JMLR 22(268)). It searches its own MLP policy class,
not the thesis's parametric policies, so it shows what a generic deep learner achieves on the
same episode budget.

Stable-Baselines3 is an optional dependency: ``pip install bayesrl[baselines]``.
"""

from __future__ import annotations

import contextlib
import copy
import random
from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from bayesrl.envs.core import Controller, CoreEnv
from bayesrl.policies.learners import Checkpoint, PolicySearchProblem
from bayesrl.utils import FloatArray, check_nonnegative, check_positive, check_positive_int

if TYPE_CHECKING:
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.policies import BasePolicy


def _check_unit_interval(name: str, value: Any) -> float:
    """Return ``value`` as a float, or raise ``ValueError`` unless it lies in [0, 1]."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.number):
        raise ValueError(f"{name} must be a number in [0, 1], got {value!r}")
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"{name} must lie in [0, 1], got {value!r}")
    return float(value)


@dataclass(frozen=True)
class PPOSettings:
    """Settings of :func:`ppo`: Stable-Baselines3's PPO hyper-parameters, with its defaults.

    Learning rate and clip range are constants: the learner trains one rollout per ``learn``
    call, so Stable-Baselines3's progress-based schedules would not see the run's progress.

    Raises:
        ValueError: naming the first field out of range.
    """

    n_steps: int = 2048
    """Environment steps per rollout; the policy is updated once per rollout."""
    batch_size: int = 64
    """Minibatch size of the gradient steps; at most ``n_steps`` (ideally a divisor of it)."""
    n_epochs: int = 10
    """Passes over each rollout when optimising the clipped surrogate."""
    learning_rate: float = 3e-4
    """Adam step size."""
    gamma: float | None = 0.99
    """Discount of PPO's advantages and value targets; ``None`` uses ``problem.gamma``.

    ``problem.gamma`` is the discount of the return the experiment scores (often 1). PPO's
    γ < 1 trades bias for lower-variance advantages; it shapes learning only, and a policy
    trained with 0.99 is still scored on ``problem.gamma``.
    """
    gae_lambda: float = 0.95
    """λ of generalised advantage estimation (1 = Monte-Carlo advantages, 0 = one-step TD)."""
    clip_range: float = 0.2
    """ε of the clipped probability ratio, the trust region of PPO."""
    clip_range_vf: float | None = None
    """Clipping of the value-function update around the old values; ``None`` disables it."""
    normalize_advantage: bool = True
    """Standardise advantages within each minibatch (needs ``batch_size`` ≥ 2)."""
    ent_coef: float = 0.0
    """Weight of the entropy bonus in the loss."""
    vf_coef: float = 0.5
    """Weight of the value-function loss in the loss."""
    max_grad_norm: float = 0.5
    """Global gradient-norm clipping threshold."""
    target_kl: float | None = None
    """Stop a rollout's epochs once the approximate KL to the old policy exceeds 1.5 × this.

    ``None`` never stops early."""
    net_arch: tuple[int, ...] = (64, 64)
    """Hidden-layer widths of the policy and of the (separate) value network, tanh units.

    ``()`` gives linear heads on the raw observation."""
    deterministic: bool = True
    """Checkpoint controllers act with the policy's mode (argmax, or the Gaussian mean).

    With ``False`` they sample, drawing from the controller's ``rng``."""
    torch_threads: int = 1
    """Torch intra-op threads while training and in the controllers.

    Results depend on the thread count (float reductions split differently), and the
    networks are too small to gain from more: extra threads only contend
    (docs/decisions.md)."""

    def __post_init__(self) -> None:
        check_positive_int("n_steps", self.n_steps)
        check_positive_int("batch_size", self.batch_size)
        if self.batch_size > self.n_steps:
            raise ValueError(
                f"batch_size must be at most n_steps={self.n_steps}, got {self.batch_size!r}"
            )
        if self.normalize_advantage and self.batch_size < 2:
            raise ValueError(
                f"batch_size must be at least 2 with normalize_advantage, got {self.batch_size!r}"
            )
        check_positive_int("n_epochs", self.n_epochs)
        check_positive("learning_rate", self.learning_rate)
        if self.gamma is not None:
            _check_unit_interval("gamma", self.gamma)
        _check_unit_interval("gae_lambda", self.gae_lambda)
        check_positive("clip_range", self.clip_range)
        if self.clip_range_vf is not None:
            check_positive("clip_range_vf", self.clip_range_vf)
        check_nonnegative("ent_coef", self.ent_coef)
        check_nonnegative("vf_coef", self.vf_coef)
        check_positive("max_grad_norm", self.max_grad_norm)
        if self.target_kl is not None:
            check_positive("target_kl", self.target_kl)
        if not isinstance(self.net_arch, tuple):
            raise ValueError(f"net_arch must be a tuple of layer widths, got {self.net_arch!r}")
        if not all(
            isinstance(w, int | np.integer) and not isinstance(w, bool) and w > 0
            for w in self.net_arch
        ):
            raise ValueError(f"net_arch must hold positive integer widths, got {self.net_arch!r}")
        check_positive_int("torch_threads", self.torch_threads)


class _EpisodeEnv(gym.Wrapper[FloatArray, Any, FloatArray, Any]):
    """The roll-out engine's episode on a :class:`CoreEnv`, counting the episodes run.

    Truncates at ``horizon`` in place of the core's own cap, as
    :func:`~bayesrl.envs.rollout.simulate` does, so training episodes are the episodes the
    experiment scores even when ``horizon`` exceeds ``core.max_steps``.
    """

    def __init__(self, env: CoreEnv, horizon: int) -> None:
        super().__init__(env)
        self.horizon = horizon
        self.completed = 0
        self.steps_in_episode = 0

    @property
    def episodes(self) -> int:
        """Episodes with at least one step of experience, the running one included."""
        return self.completed + (self.steps_in_episode > 0)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[FloatArray, dict[str, Any]]:
        self.steps_in_episode = 0
        return self.env.reset(seed=seed, options=options)

    def step(self, action: Any) -> tuple[FloatArray, float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, _, info = self.env.step(action)
        self.steps_in_episode += 1
        truncated = not terminated and self.steps_in_episode >= self.horizon
        if terminated or truncated:
            self.completed += 1
        return obs, float(reward), terminated, truncated, info


class _GlobalGenerators:
    """The process-global generators Stable-Baselines3 trains with, kept apart from the caller's.

    SB3 samples actions from torch's global generator and shuffles minibatches with numpy's
    legacy global one, and ``PPO(seed=...)`` reseeds both (and :mod:`random`). The caller may
    use them between checkpoints, so each stretch of training swaps in the learner's own
    states and swaps the caller's back afterwards: the run depends on ``rng`` alone.
    """

    def __init__(self) -> None:
        # The learner's states start as the caller's; ``PPO(seed=...)``, constructed in the
        # first stretch, reseeds all three.
        self._learner = self._capture()

    @staticmethod
    def _capture() -> tuple[Any, ...]:
        import torch

        return (
            torch.get_rng_state(),
            np.random.get_state(),  # noqa: NPY002 - SB3 draws from the legacy global generator
            random.getstate(),
        )

    @staticmethod
    def _restore(states: tuple[Any, ...]) -> None:
        import torch

        torch_state, numpy_state, python_state = states
        torch.set_rng_state(torch_state)
        np.random.set_state(numpy_state)  # noqa: NPY002
        random.setstate(python_state)

    def __enter__(self) -> None:
        self._caller = self._capture()
        self._restore(self._learner)

    def __exit__(self, *exc: object) -> None:
        self._learner = self._capture()
        self._restore(self._caller)


@contextlib.contextmanager
def _torch_threads(n: int) -> Iterator[None]:
    """Run the block with ``n`` torch intra-op threads, then restore the caller's count."""
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def _controller(policy: BasePolicy, settings: PPOSettings, dtype: Any) -> Controller:
    """``policy`` (a frozen copy) as a batched controller returning actions of ``dtype``."""
    import torch

    def act(obs: FloatArray, rng: np.random.Generator) -> NDArray[Any]:
        with _torch_threads(settings.torch_threads):
            if settings.deterministic:
                actions, _ = policy.predict(obs, deterministic=True)
            else:
                # Sampling uses torch's global generator: seed a forked copy from ``rng``.
                with torch.random.fork_rng(devices=[]):
                    torch.manual_seed(int(rng.integers(2**63)))
                    actions, _ = policy.predict(obs, deterministic=False)
        return np.asarray(actions, dtype=dtype)

    return act


def ppo(
    problem: PolicySearchProblem, settings: PPOSettings, rng: np.random.Generator
) -> Iterator[Checkpoint]:
    """PPO (Schulman et al. 2017) with Stable-Baselines3 (Raffin et al. 2021) on ``problem``.

    Trains ``PPO("MlpPolicy")`` on one :class:`~bayesrl.envs.core.CoreEnv` over
    ``problem.core``, episodes truncated at ``problem.max_steps``. ``problem.policy`` and
    ``problem.episodes_per_policy`` are not used. The SB3 seed is drawn from ``rng``; SB3's
    global generators are kept apart from the caller's, so the run is the same for the same
    ``rng`` whatever the caller does between checkpoints.

    The policy changes only at PPO's updates, one per rollout of ``settings.n_steps`` steps,
    so a checkpoint follows each update, after a first one for the initial policy at 0
    episodes. Its ``episodes`` counts every episode with a step in
    the data so far, the one still running included, so it is never fewer than the episodes
    the policy was trained on. Training stops the moment the ``problem.episodes``-th episode
    ends, and the last checkpoint is at exactly ``problem.episodes``. Unless that episode
    ended on a rollout's last step, the steps of the unfinished last rollout count as
    experience but are not learned from, as when any SB3 callback stops training.
    Controllers act with a frozen copy of the policy at their checkpoint; ``info`` records
    the environment steps used so far, ``"timesteps"``.

    SB3 is imported and the model built when ``ppo`` is called; the returned iterator
    trains.

    Raises:
        ImportError: if Stable-Baselines3 is not installed.
    """
    try:
        from stable_baselines3 import PPO
        from stable_baselines3.common.callbacks import BaseCallback
    except ImportError as err:
        raise ImportError(
            "the ppo baseline needs Stable-Baselines3: pip install bayesrl[baselines]"
        ) from err

    class _StopAtBudget(BaseCallback):
        """Stops SB3 once the episode budget is spent, unless a rollout just filled."""

        def __init__(self, env: _EpisodeEnv, budget: int) -> None:
            super().__init__()
            self.env, self.budget = env, budget

        def _on_step(self) -> bool:
            # SB3 discards a rollout stopped by a callback, even one stopped on its last step.
            # Each ``learn`` call collects one rollout from a multiple of n_steps, so the
            # counter is a multiple again exactly on a rollout's last step.
            filled = self.num_timesteps % settings.n_steps == 0
            return filled or self.env.completed < self.budget

    env = _EpisodeEnv(CoreEnv(problem.core), problem.max_steps)
    seed = int(rng.integers(2**31 - 1))
    generators = _GlobalGenerators()
    with generators, _torch_threads(settings.torch_threads):
        model = PPO(
            "MlpPolicy",
            env,
            learning_rate=settings.learning_rate,
            n_steps=settings.n_steps,
            batch_size=settings.batch_size,
            n_epochs=settings.n_epochs,
            gamma=problem.gamma if settings.gamma is None else settings.gamma,
            gae_lambda=settings.gae_lambda,
            clip_range=settings.clip_range,
            clip_range_vf=settings.clip_range_vf,
            normalize_advantage=settings.normalize_advantage,
            ent_coef=settings.ent_coef,
            vf_coef=settings.vf_coef,
            max_grad_norm=settings.max_grad_norm,
            target_kl=settings.target_kl,
            policy_kwargs={"net_arch": list(settings.net_arch)},
            seed=seed,
            device="cpu",
            verbose=0,
        )
    # The live policy caches its last training distribution, whose autograd tensors cannot be
    # deep-copied; checkpoints copy this untouched twin and load the live weights into it.
    template = copy.deepcopy(model.policy)
    callback = _StopAtBudget(env, problem.episodes)
    return _train(model, template, env, callback, generators, problem, settings)


def _train(
    model: PPO,
    template: BasePolicy,
    env: _EpisodeEnv,
    callback: BaseCallback,
    generators: _GlobalGenerators,
    problem: PolicySearchProblem,
    settings: PPOSettings,
) -> Iterator[Checkpoint]:
    """The untrained policy at 0 episodes, then one rollout and update per ``learn`` call
    with a checkpoint after each (the first update may come many episodes in)."""
    yield _checkpoint(model, template, env, settings)
    while env.completed < problem.episodes:
        with generators, _torch_threads(settings.torch_threads):
            model.learn(settings.n_steps, callback=callback, reset_num_timesteps=False)
        yield _checkpoint(model, template, env, settings)


def _checkpoint(
    model: PPO, template: BasePolicy, env: _EpisodeEnv, settings: PPOSettings
) -> Checkpoint:
    frozen = copy.deepcopy(template)
    frozen.load_state_dict(model.policy.state_dict())
    controller = _controller(frozen, settings, env.action_space.dtype)
    return Checkpoint(env.episodes, controller, {"timesteps": float(model.num_timesteps)})
