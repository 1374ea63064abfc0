"""Policy search on the thesis's chapter-5 benchmarks (figs. 5.4–5.8).

Every algorithm gets the same budget of episodes of experience on the same domain and, for
the direct-search methods, the same policy space (the thesis's softmax over φ(s), the
linear-Gaussian policy on cart-pole) in the box [−1, 1]^d. The curve's value (``value``):

- ``incumbent``: at every ``eval_every`` episodes the policy the algorithm would recommend
  at that point is run for ``eval_episodes`` fresh episodes; their mean return is the value.
  Evaluation episodes are not experience.
- ``online`` (the thesis's figs. 5.4–5.8: "the total return per episode" of the policies
  actually run): the mean return of the experience episodes (x − eval_every, x] themselves,
  recorded by :class:`ExperienceRecorder`; no evaluation episodes are run.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from tqdm.auto import tqdm

from bayesrl.envs import make_core
from bayesrl.envs.core import BatchedCore, CoreWrapper, StepResult
from bayesrl.envs.rollout import evaluate
from bayesrl.errors import ConfigError
from bayesrl.experiments.base import CellResult, Experiment, Figure, in_range, positive_int
from bayesrl.experiments.claims import (
    Check,
    Claim,
    Improvement,
    at,
    final,
    first_solved,
    improvement,
    solved_at,
)
from bayesrl.models.policy import policy_for
from bayesrl.policies.baselines.direct_search import (
    CMAESSettings,
    RandomSearchSettings,
    cma_es,
    random_search,
)
from bayesrl.policies.baselines.dyna_q import DynaQSettings, dyna_q
from bayesrl.policies.baselines.lspi import LSPISettings, lspi, lspi_memory, lspi_memory_advice
from bayesrl.policies.baselines.olpomdp import OLPOMDPSettings, olpomdp
from bayesrl.policies.baselines.ppo import PPOSettings, ppo
from bayesrl.policies.baselines.q_cmac import QCMACSettings, q_cmac
from bayesrl.policies.bo import BOSettings, boa, boa_bbk, mboa, mboa_bbk, mboa_hand
from bayesrl.policies.learners import Checkpoint, Learner, PolicySearchProblem
from bayesrl.utils import FloatArray, check_integer

EnvName = Literal["mountain-car", "acrobot", "cartpole", "arm", "bicycle"]

#: Experiment env name -> (registered id, constructor arguments of the chapter-5 variant).
ENV_SPECS: dict[str, tuple[str, dict[str, Any]]] = {
    "mountain-car": ("bayesrl/MountainCar-v0", {}),
    "acrobot": ("bayesrl/Acrobot-v0", {"reward_mode": "swing-up"}),
    "cartpole": ("bayesrl/CartPole-v0", {"action_mode": "continuous", "reward_mode": "balance"}),
    "arm": ("bayesrl/PlanarArm-v0", {}),
    "bicycle": ("bayesrl/Bicycle-v0", {"reward_mode": "squared-change"}),
}

#: Most points a learning curve may have (episodes / eval_every).
MAX_CURVE_POINTS = 10_000

#: Default "solved" return per domain (ours; the thesis states them in words).
THRESHOLDS: dict[str, float] = {
    "mountain-car": -200.0,  # goal within 200 steps
    "acrobot": -200.0,  # foot over the line within 200 steps
    "cartpole": 1000.0,  # balanced all 1000 steps (only the bonus takes a return past 1000)
    "arm": -100.0,  # tip in the goal region quickly (the reference controller beats it)
    "bicycle": -1.0,  # did not fall (a fall costs 10)
}

#: Solved return of the linear arm (``arm_dynamics="linear"``, reward −‖d‖² per step): the
#: reference controller gets −141 on average (worst −176 in 64 episodes), uniformly random
#: torques −1544; the forward arm's −100 is ~1.8x its reference's −57, and so is this.
ARM_LINEAR_THRESHOLD = -250.0


@dataclass(frozen=True)
class PolicySearchConfig:
    """Settings of the ``policy-search`` experiment."""

    env: EnvName = "cartpole"
    """Benchmark domain, chapter-5 variant: mountain-car, acrobot, cartpole, arm, bicycle."""
    episodes: int = 200
    """Evaluation budget: episodes of experience each algorithm may use."""
    episodes_per_policy: int = 1
    """Episodes that estimate the return of one candidate policy (random search, CMA-ES)."""
    horizon: int = 0
    """Maximum steps per episode; 0 uses the domain's cap (400, 500, 1000, 200, 60000)."""
    gamma: float = 1.0
    """Discount of the return that is maximised and reported."""
    eval_every: int = 10
    """Episodes of experience between two points of the learning curve."""
    eval_episodes: int = 10
    """Fresh episodes estimating the recommended policy's return at each curve point."""
    threshold: float = math.nan
    """Return that counts as solved in the headline metric; NaN uses the domain's default."""
    value: Literal["incumbent", "online"] = "incumbent"
    """Curve value: the recommended policy's return on fresh episodes (incumbent), or the
    mean return of the experience episodes themselves (online: the thesis's curves)."""
    online_after_stop: Literal["incumbent", "carry"] = "incumbent"
    """value=online, after a learner stops before the episode budget (BO at
    bo.max_policies): the episodes it would run from then on are its last recommendation's,
    so the curve continues with that policy's return on eval_episodes fresh episodes
    (incumbent). carry repeats the last window of experience instead (the code before this
    key): a return of exploration episodes, not of the policy kept."""
    bicycle_torque: float = 2.0
    """Bicycle: handlebar torque T of the (±T, 0) actions; 2 is LSPI's, 1 the thesis's
    (sec. 5.3.6: T in {-1, 0, 1}), used by fig5.8."""
    mountain_car_start: Literal["uniform", "fixed"] = "uniform"
    """Mountain car: x0 ~ U[-0.6, -0.4] (Gymnasium's) or x0 = -pi/6, the valley floor
    (sec. 5.3.2: "a fixed position at the base of a hill"), used by fig5.4."""
    mountain_car_speed_scale: float = 0.07
    """Mountain car: the speed that maps to 1 in the policy features. 0.07, the speed cap,
    leaves no policy in the box [-1, 1]^16 that reaches the goal within 200 steps from the
    valley floor; fig5.4 uses 0.01, a swing's speed (``FIG54_SPEED_SCALE``)."""
    arm_dynamics: Literal["forward", "linear"] = "forward"
    """Planar arm: forward kinematics and reward -|d| (ours), or the thesis's linear arm
    (sec. 5.3.5: "the transition and reward function of the arm task are linear"): the tip
    moves by the rest pose's constant Jacobian and the reward is -|d|^2; used by fig5.7."""
    random_search: RandomSearchSettings = field(default_factory=RandomSearchSettings)
    """Settings of random-search."""
    cma_es: CMAESSettings = field(default_factory=CMAESSettings)
    """Settings of cma-es."""
    olpomdp: OLPOMDPSettings = field(default_factory=OLPOMDPSettings)
    """Settings of olpomdp."""
    q_cmac: QCMACSettings = field(default_factory=QCMACSettings)
    """Settings of q-cmac."""
    lspi: LSPISettings = field(default_factory=LSPISettings)
    """Settings of lspi."""
    ppo: PPOSettings = field(default_factory=PPOSettings)
    """Settings of ppo."""
    dyna_q: DynaQSettings = field(default_factory=DynaQSettings)
    """Settings of dyna-q."""
    bo: BOSettings = field(default_factory=BOSettings)
    """Settings of the BO searches: boa-se, boa-bbk, mboa, mboa-hand, mboa-bbk."""

    def validate(self) -> None:
        positive_int("episodes", self.episodes)
        positive_int("episodes_per_policy", self.episodes_per_policy)
        positive_int("eval_every", self.eval_every)
        positive_int("eval_episodes", self.eval_episodes)
        check_integer("horizon", self.horizon, 0, ConfigError)
        in_range("gamma", self.gamma, 0.0, 1.0)
        in_range("bicycle_torque", self.bicycle_torque, 1e-6, 1e3)
        in_range("mountain_car_speed_scale", self.mountain_car_speed_scale, 1e-6, 0.07)
        if self.eval_every > self.episodes:
            raise ConfigError(
                f"eval_every must not exceed episodes ({self.episodes}), got {self.eval_every}"
            )
        if self.episodes_per_policy > self.episodes:
            raise ConfigError(
                f"episodes_per_policy must not exceed episodes ({self.episodes}), "
                f"got {self.episodes_per_policy}"
            )
        if self.episodes // self.eval_every > MAX_CURVE_POINTS:
            raise ConfigError(
                f"episodes / eval_every must give at most {MAX_CURVE_POINTS} curve points, got "
                f"episodes={self.episodes}, eval_every={self.eval_every}; raise eval_every"
            )
        if isinstance(self.threshold, bool) or not isinstance(self.threshold, int | float):
            raise ConfigError(f"threshold must be a number, got {self.threshold!r}")
        # The direct-search settings have no checks of their own.
        positive_int("random_search.batch", self.random_search.batch)
        sigma0 = self.cma_es.sigma0
        if isinstance(sigma0, bool) or not (
            isinstance(sigma0, int | float) and math.isfinite(sigma0) and sigma0 > 0
        ):
            raise ConfigError(f"cma_es.sigma0 must be a positive finite number, got {sigma0!r}")
        for name, value in (
            ("bo.rho", self.bo.rho),
            ("bo.alpha", self.bo.alpha),
            ("bo.acq.cma_sigma0", self.bo.acq.cma_sigma0),
        ):
            if not math.isfinite(value):
                raise ConfigError(f"{name} must be a positive finite number, got {value!r}")
        popsize = self.cma_es.popsize
        if (
            isinstance(popsize, bool)
            or not isinstance(popsize, int)
            or popsize in (1,)
            or popsize < 0
        ):
            raise ConfigError(
                f"cma_es.popsize must be 0 (pycma's default) or an integer >= 2, got {popsize!r}"
            )

    @property
    def solved_return(self) -> float:
        if not math.isnan(self.threshold):
            return self.threshold
        if self.env == "arm" and self.arm_dynamics == "linear":
            return ARM_LINEAR_THRESHOLD
        return THRESHOLDS[self.env]


LEARNERS: dict[str, tuple[Learner, str]] = {
    "random-search": (random_search, "random_search"),
    "cma-es": (cma_es, "cma_es"),
    "olpomdp": (olpomdp, "olpomdp"),
    "q-cmac": (q_cmac, "q_cmac"),
    "lspi": (lspi, "lspi"),
    "ppo": (ppo, "ppo"),
    "dyna-q": (dyna_q, "dyna_q"),
    "boa-se": (boa, "bo"),
    "boa-bbk": (boa_bbk, "bo"),
    "mboa": (mboa, "bo"),
    "mboa-hand": (mboa_hand, "bo"),
    "mboa-bbk": (mboa_bbk, "bo"),
}

ALGORITHMS = {
    "random-search": "uniform random policies in [-1, 1]^d, best so far",
    "cma-es": "CMA-ES direct policy search with pycma (Hansen 2006)",
    "olpomdp": "online policy gradient (Baxter, Bartlett & Weaver 2001)",
    "q-cmac": "Q-learning with CMAC tile coding, annealed epsilon-greedy (Watkins & Dayan 1992)",
    "lspi": "least-squares policy iteration, RBF features (Lagoudakis & Parr 2003)",
    "ppo": "stable-baselines3 PPO (Schulman et al. 2017; Raffin et al. 2021)",
    "dyna-q": "DYNA-Q (Sutton 1990) with MBOA's linear models, planning between trials",
    "boa-se": "BOA, algorithm 10: GP with the squared-exponential kernel (eq. 5.3), max EI",
    "boa-bbk": "BOA with the behaviour-based kernel (sec. 5.2.1)",
    "mboa": "MBOA, algorithm 11: model-based mean from learned linear models (eq. 5.2, 5.4)",
    "mboa-hand": "MBOA with hand-constructed model features (mountain car, fig. 5.4(e))",
    "mboa-bbk": "Combined: MBOA's model-based mean with the behaviour-based kernel",
}


class ExperienceRecorder(CoreWrapper):
    """A core that records the return of every episode run on it, in the order started.

    The learners' experience goes through it; evaluation episodes run on the wrapped core.
    Each system's state carries two extra columns, its episode's index and its step t, so
    the discounted return Σ γ^t r_t of every episode accumulates whatever subset of systems
    the roll-out engine steps; states stay opaque to the learners, which only pass them
    back (:class:`~bayesrl.envs.core.BatchedCore`).
    """

    def __init__(self, core: BatchedCore, gamma: float = 1.0) -> None:
        super().__init__(core)
        self.gamma = gamma
        self._returns = np.zeros(64)
        self.n_episodes = 0

    @property
    def returns(self) -> FloatArray:
        """The return of each episode started so far (an episode still running: so far)."""
        return self._returns[: self.n_episodes].copy()

    def reset(self, n: int, rng: np.random.Generator) -> FloatArray:
        state = np.asarray(self.core.reset(n, rng), dtype=np.float64)
        while self.n_episodes + n > len(self._returns):
            self._returns = np.concatenate([self._returns, np.zeros(len(self._returns))])
        ids = np.arange(self.n_episodes, self.n_episodes + n, dtype=np.float64)
        self.n_episodes += n
        return np.column_stack([state, ids, np.zeros(n)])

    def step(self, state: FloatArray, action: NDArray[Any], rng: np.random.Generator) -> StepResult:
        inner = self.core.step(state[:, :-2], action, rng)
        ids, t = state[:, -2].astype(np.int64), state[:, -1]
        np.add.at(self._returns, ids, self.gamma**t * np.asarray(inner.reward, dtype=float))
        next_state = np.column_stack([inner.state, state[:, -2], t + 1.0])
        return StepResult(next_state, inner.reward, inner.terminated)

    def observe(self, state: FloatArray) -> FloatArray:
        return self.core.observe(state[:, :-2])

    def info(self, state: FloatArray) -> dict[str, FloatArray]:
        return self.core.info(state[:, :-2])


def inapplicable(config: PolicySearchConfig) -> dict[str, str]:
    """The algorithms that cannot run on ``config.env``: those needing hand-constructed model
    features (sec. 5.3.2) on a domain without them."""
    env_id, kwargs = ENV_SPECS[config.env]
    if make_core(env_id, **kwargs).hand_model_features() is not None:
        return {}
    why = f"env={config.env!r} has no hand-constructed model features"
    out = {"mboa-hand": f"{why} (only mountain car has them)"}
    if config.bo.model_features == "hand":
        for name in ("mboa", "mboa-bbk"):
            out[name] = f"bo.model_features='hand' but {why}"
    if config.dyna_q.model_features == "hand":
        out["dyna-q"] = f"dyna_q.model_features='hand' but {why}"
    return out


def _rollout_bytes(core: BatchedCore, episodes: float, steps: int) -> float:
    """Bytes of :func:`~bayesrl.envs.rollout.simulate`'s record of ``episodes`` episodes:
    observations (T + 1), actions, rewards, log-probabilities and mask per step."""
    obs = core.observation_space.shape[0]
    act = int(np.prod(core.action_space.shape or (1,)))
    return episodes * (steps + 1) * (obs + act + 3) * 8.0


def _model_data_bytes(core: BatchedCore, kind: str, transitions: float) -> float:
    """Bytes of the learned linear models' data (eq. 5.4): per real transition, its
    transition and reward features and the next observation."""
    from bayesrl.models.linear_dynamics import default_features

    features = default_features(core, kind)
    obs = np.zeros((1, core.observation_space.shape[0]))
    action = np.asarray(core.action_space.sample())[None]
    width = features.transition(obs, action).shape[-1] + features.reward(obs, action, obs).shape[-1]
    return transitions * (width + obs.shape[-1]) * 8.0


def memory_estimate(config: PolicySearchConfig, algorithm: str) -> tuple[dict[str, float], str]:
    """Estimated bytes of one cell's big allocations, by array, and the settings that lower
    them (upper bounds: every episode is taken to last the full horizon).

    Counted: the roll-out records of the largest batch of episodes simulated together
    (evaluation included), LSPI's matrices (:func:`~bayesrl.policies.baselines.lspi.
    lspi_memory`), the BO searches' trajectory bank (behaviour kernel) and the learned
    models' transition data (MBOA, DYNA-Q)."""
    problem = make_problem(config)
    core, steps = problem.core, problem.max_steps
    batch = {
        "random-search": config.random_search.batch * config.episodes_per_policy,
        "cma-es": (config.cma_es.popsize or 4 + int(3 * math.log(problem.policy.dim)))
        * config.episodes_per_policy,
        "lspi": config.lspi.episodes_per_solve,
    }.get(algorithm, config.episodes_per_policy * max(1, config.bo.q))
    parts = {
        f"roll-out records ({max(batch, config.eval_episodes)} episodes x {steps} steps)": (
            _rollout_bytes(core, max(batch, config.eval_episodes), steps)
        )
    }
    advice = "lower horizon, eval_episodes or the batch settings"
    if algorithm == "lspi":
        parts.update(lspi_memory(config.lspi, core, steps))
        advice = lspi_memory_advice(core)
    policies = min(config.bo.max_policies, config.episodes // config.episodes_per_policy)
    if algorithm in ("boa-bbk", "mboa-bbk"):
        trajectories = float(policies * config.episodes_per_policy)
        width = core.n_features + int(np.prod(core.action_space.shape or (1,))) + 2
        parts[f"trajectory bank ({int(trajectories)} trajectories x {steps} steps)"] = (
            2 * trajectories * steps * width * 8.0
        )
        advice = "lower bo.max_policies, horizon or episodes"
    if algorithm in ("mboa", "mboa-bbk", "mboa-hand", "dyna-q"):
        kind = {"mboa-hand": "hand", "dyna-q": config.dyna_q.model_features}.get(
            algorithm, config.bo.model_features
        )
        episodes = (
            config.episodes if algorithm == "dyna-q" else policies * config.episodes_per_policy
        )
        parts[f"model data ({episodes} episodes x {steps} steps)"] = _model_data_bytes(
            core, kind, float(episodes) * steps
        )
        advice = "lower episodes, horizon or bo.max_policies"
    return parts, advice


def make_problem(config: PolicySearchConfig) -> PolicySearchProblem:
    """The configured domain and the thesis's policy class on it; with ``value=online`` the
    core is an :class:`ExperienceRecorder`."""
    env_id, kwargs = ENV_SPECS[config.env]
    if config.env == "bicycle":
        kwargs = {**kwargs, "torque_scale": config.bicycle_torque}
    if config.env == "mountain-car":
        kwargs = {
            **kwargs,
            "start": config.mountain_car_start,
            "speed_scale": config.mountain_car_speed_scale,
        }
    if config.env == "arm" and config.arm_dynamics == "linear":
        kwargs = {**kwargs, "kinematics": "linear", "reward_mode": "squared-distance"}
    core: BatchedCore = make_core(env_id, **kwargs)
    if config.value == "online":
        core = ExperienceRecorder(core, config.gamma)
    return PolicySearchProblem(
        core=core,
        policy=policy_for(core),
        episodes=config.episodes,
        episodes_per_policy=config.episodes_per_policy,
        horizon=config.horizon or None,
        gamma=config.gamma,
    )


def run_cell(
    config: PolicySearchConfig, algorithm: str, rng: np.random.Generator, progress: bool = False
) -> CellResult:
    """One run of ``algorithm``: its learning curve and per-run metrics.

    ``value=incumbent``: the value at x is the mean return of ``eval_episodes`` fresh
    episodes of the policy recommended by the last checkpoint with at most x episodes of
    experience. ``value=online``: the mean return of experience episodes (x − eval_every, x];
    episodes past a learner's early stop (BO at ``bo.max_policies``) are those of the policy
    it keeps, each valued at that policy's mean return on ``eval_episodes`` fresh episodes
    (``online_after_stop=incumbent``), or the last window is repeated (``carry``).
    """
    problem = make_problem(config)
    recorder = problem.core if isinstance(problem.core, ExperienceRecorder) else None
    eval_core = problem.core if recorder is None else recorder.core
    learner, settings_key = LEARNERS[algorithm]
    learn_rng, eval_rng = rng.spawn(2)
    grid = list(range(config.eval_every, config.episodes + 1, config.eval_every))
    rows: list[tuple[float, float]] = []

    def fresh(checkpoint: Checkpoint) -> float:
        return evaluate(
            eval_core,
            checkpoint.controller,
            config.eval_episodes,
            eval_rng,
            problem.max_steps,
            problem.gamma,
        )

    kept: dict[int, float] = {}  # value=online: the kept policy's return, by checkpoint

    def record(x: int, checkpoint: Checkpoint) -> None:
        if recorder is None:
            rows.append((float(x), fresh(checkpoint)))
            return
        start = max(0, x - config.eval_every)
        window = recorder.returns[start:x]
        missing = (x - start) - window.size  # episodes past the learner's stop
        if missing and config.online_after_stop == "carry":
            rows.append((float(x), float(window.mean()) if window.size else rows[-1][1]))
            return
        if missing:
            if id(checkpoint) not in kept:
                kept[id(checkpoint)] = fresh(checkpoint)
            total = float(window.sum()) + missing * kept[id(checkpoint)]
            rows.append((float(x), total / (x - start)))
            return
        rows.append((float(x), float(window.mean())))

    latest: Checkpoint | None = None
    bar = tqdm(total=config.episodes, desc=algorithm, unit="ep", leave=False, disable=not progress)
    for checkpoint in learner(problem, getattr(config, settings_key), learn_rng):
        if checkpoint.episodes > config.episodes:
            raise RuntimeError(
                f"{algorithm} used {checkpoint.episodes} episodes, "
                f"over the budget {config.episodes}"
            )
        while grid and grid[0] < checkpoint.episodes:
            if latest is None:
                raise RuntimeError(
                    f"{algorithm} skipped past x={grid[0]} before its first checkpoint"
                )
            record(grid.pop(0), latest)
        if grid and grid[0] == checkpoint.episodes:
            record(grid.pop(0), checkpoint)
        bar.update(checkpoint.episodes - (latest.episodes if latest else 0))
        latest = checkpoint
    bar.close()
    if latest is None:
        raise RuntimeError(f"{algorithm} yielded no checkpoint")
    for x in grid:  # a learner that stopped early keeps its last recommendation
        record(x, latest)

    reached = [x for x, v in rows if v >= config.solved_return]
    metrics: dict[str, Any] = {
        "episodes_to_threshold": reached[0] if reached else None,
        "final_value": rows[-1][1],
    }
    if recorder is not None:
        metrics["first_solved_episode"] = first_solved_episode(
            recorder.returns, config.solved_return
        )
    return CellResult(rows=rows, metrics=metrics)


def first_solved_episode(returns: FloatArray, solved_return: float) -> int | None:
    """The first experience episode (1-based) whose return reaches ``solved_return``, None
    if none of ``returns`` does.

    What it adds to ``episodes_to_threshold``: that one reads the curve, whose first point
    under ``value=online`` is the mean of episodes 1 to ``eval_every`` and so includes the
    initial design's random policies; a method that "immediately finds an optimal policy"
    (sec. 5.3.2) is seen here at the episode it does. Episodes past a learner's early stop
    were not run and are not counted.
    """
    hits = np.flatnonzero(np.asarray(returns, dtype=float) >= solved_return)
    return int(hits[0]) + 1 if hits.size else None


def headline(
    config: PolicySearchConfig, cells: Mapping[str, Sequence[CellResult]]
) -> dict[str, Any]:
    """Per algorithm: episodes until the solved return is first reached (median over runs,
    unreached runs counting as never), the fraction of runs that reach it, final value."""
    out: dict[str, Any] = {"threshold": config.solved_return}
    for algorithm, results in cells.items():
        reached = [r.metrics.get("episodes_to_threshold") for r in results]
        hits = sorted(float(x) for x in reached if x is not None)
        finals = [v for r in results if (v := r.metrics.get("final_value")) is not None]
        median = (
            float(np.median([*hits, *([math.inf] * (len(reached) - len(hits)))]))
            if reached
            else math.inf
        )
        out[algorithm] = {
            "median_episodes_to_threshold": median if math.isfinite(median) else None,
            "fraction_reaching_threshold": len(hits) / len(reached) if reached else 0.0,
            "final_value_mean": float(np.mean(finals)) if finals else None,
        }
    return out


EXPERIMENT = Experiment(
    name="policy-search",
    title="policy search on the chapter-5 benchmarks: BOA, MBOA, DYNA-Q and baselines",
    config_cls=PolicySearchConfig,
    algorithms=ALGORITHMS,
    run_cell=run_cell,
    # Added after committed figure runs began; these values are the code before them, so
    # those runs continue under them (bbk_max_states has no effect with bbk_states=own).
    added_keys={
        "mountain_car_start": "uniform",
        "mountain_car_speed_scale": 0.07,
        "arm_dynamics": "forward",
        "bo.bbk_states": "own",
        "bo.bbk_max_states": 1024,
        "online_after_stop": "carry",
        "dyna_q.planning_actions": "uniform",
        "bo.acq.cma_start": "random",
        "bo.recommend": "observed",
    },
    x_label="episodes of experience",
    value_label="return of the recommended policy",
    value_definition=(
        "value=online: mean return (discounted by gamma) of the experience episodes "
        "(x - eval_every, x] the algorithm ran (the thesis's curves; once a search has "
        "stopped, as BO does at bo.max_policies, the episodes it runs are its kept policy's, "
        "valued on eval_episodes fresh episodes); value=incumbent: "
        "mean return (discounted by gamma) of eval_episodes fresh episodes of the policy "
        "the algorithm recommends after x episodes of experience: the incumbent (highest "
        "estimated return so far) for random-search, cma-es and the BO searches, the current "
        "parameters for "
        "olpomdp, the greedy policy of the current Q for q-cmac, dyna-q and lspi, the current "
        "policy for ppo; evaluation episodes are not experience"
    ),
    headline=headline,
    inapplicable=inapplicable,
    memory_estimate=memory_estimate,
)

_MODEL_FREE = ("random-search", "cma-es", "olpomdp", "q-cmac", "ppo")
_THESIS_METHODS = ("boa-se", "boa-bbk", "mboa", "dyna-q")
_QUICK = {"eval_every": 10, "eval_episodes": 4, "bo.max_policies": 40}
_FIG57_SETTINGS = {
    "env": "arm",
    "episodes": 1200,
    "eval_every": 10,
    "value": "online",
    "arm_dynamics": "linear",
}
_FIG56_SETTINGS = {"env": "cartpole", "episodes": 1500, "eval_every": 10, "value": "online"}
#: DYNA-Q's planning discount on fig5.6's cart-pole and fig5.7's arm. The thesis gives none;
#: undiscounted planning bootstraps from model states that never terminate, and its action
#: values overflowed within a cell of each figure (docs/decisions.md, "DYNA-Q on the
#: cart-pole and the linear arm plans with discount 0.99"). 0.99 is the discount LSPI uses.
DYNA_Q_PLANNING_DISCOUNT = 0.99
#: On fig5.7's arm DYNA-Q also plans with the actions it took (``dyna_q.planning_actions``).
#: With uniform actions its CMAC weights diverge at discount 0.99 too, and at learning rate
#: 0.1 as well, only later (docs/decisions.md, "DYNA-Q on the arm plans with the actions it
#: took"); the cart-pole ran its 1500 episodes with uniform actions.
ARM_DYNA_Q_PLANNING_ACTIONS = "taken"
#: fig5.4's velocity scale in mountain car's policy features: a swing's speed, so that the
#: box [-1, 1]^16 holds the energy-pumping policy near-deterministic (-146 over 32 episodes
#: at its edge; -353 with the speed cap 0.07, where no policy in the box solves; docs/
#: decisions.md, "Policy features are scaled to the search box").
FIG54_SPEED_SCALE = 0.01

FIGURES = (
    Figure(
        id="fig5.4",
        title="mountain car: BOA (SE, BBK), MBOA (poor, hand features), Combined; 40 runs",
        experiment="policy-search",
        algorithms=(*_THESIS_METHODS, "mboa-hand", "mboa-bbk", *_MODEL_FREE),
        settings={
            "env": "mountain-car",
            "episodes": 200,
            "eval_every": 10,
            "value": "online",
            "mountain_car_start": "fixed",
            "mountain_car_speed_scale": FIG54_SPEED_SCALE,
        },
        runs=40,
        quick_settings={**_QUICK, "episodes": 40},
        quick_runs=4,
    ),
    Figure(
        id="fig5.5",
        title="acrobot: BOA (SE, BBK), MBOA, Combined, model-free baselines; 40 runs",
        experiment="policy-search",
        algorithms=(*_THESIS_METHODS, "mboa-bbk", *_MODEL_FREE, "lspi"),
        settings={"env": "acrobot", "episodes": 200, "eval_every": 10, "value": "online"},
        runs=40,
        quick_settings={**_QUICK, "episodes": 40},
        quick_runs=4,
    ),
    Figure(
        id="fig5.6",
        title="cart-pole: MBOA and BOA-BBK balance in ~30 episodes, Q/OLPOMDP need >= 1250 "
        "(DYNA-Q: claim5h-dyna-q)",
        experiment="policy-search",
        algorithms=(*(a for a in _THESIS_METHODS if a != "dyna-q"), *_MODEL_FREE, "lspi"),
        settings=_FIG56_SETTINGS,
        runs=20,
        quick_settings={**_QUICK, "episodes": 60},
        quick_runs=4,
    ),
    Figure(
        id="fig5.7",
        title="planar arm: BBK fixes on a near-optimal policy almost immediately "
        "(DYNA-Q: claim5j-dyna-q)",
        experiment="policy-search",
        algorithms=tuple(a for a in (*_THESIS_METHODS, *_MODEL_FREE) if a != "dyna-q"),
        settings=_FIG57_SETTINGS,
        runs=20,
        quick_settings={**_QUICK, "episodes": 60},
        quick_runs=4,
    ),
    Figure(
        id="fig5.8",
        title="bicycle: MBOA (linear ARD kernel, 20 initial policies) against LSPI; 300 episodes",
        experiment="policy-search",
        algorithms=("mboa", "lspi", "boa-bbk", "mboa-bbk", "dyna-q", *_MODEL_FREE),
        settings={
            "env": "bicycle",
            "episodes": 300,
            "eval_every": 20,
            "gamma": 0.99,
            "bo.se_kernel": "linear-ard",
            "bo.initial_policies": 20,
            # The thesis's MBOA searches for all 300 episodes; the default cap of 150
            # would hold the incumbent for the second half.
            "bo.max_policies": 300,
            "value": "online",
            "bicycle_torque": 1.0,
        },
        runs=20,
        quick_settings={**_QUICK, "episodes": 30, "horizon": 2000, "eval_episodes": 2},
        quick_runs=4,
    ),
)

_MC, _AC, _CP, _ARM, _BI = "fig5.4", "fig5.5", "fig5.6", "fig5.7", "fig5.8"
_CP_DYNA_Q, _ARM_DYNA_Q = "claim5h-dyna-q", "claim5j-dyna-q"


def _dyna_q_run(
    run_id: str,
    claim: str,
    domain: str,
    figure: str,
    settings: dict[str, Any],
    departures: dict[str, Any],
) -> Figure:
    """DYNA-Q alone on ``figure``'s settings plus ``departures``, its planning settings that
    differ from the thesis's (each one where the thesis's diverged in a measured run)."""
    told = ", ".join(f"{key.removeprefix('dyna_q.')}={value}" for key, value in departures.items())
    return Figure(
        id=run_id,
        title=f"{domain} ({figure}'s settings): DYNA-Q planning with {told} (claim {claim})",
        experiment="policy-search",
        algorithms=("dyna-q",),
        settings={**settings, **departures},
        runs=20,
        quick_settings={**_QUICK, "episodes": 60},
        quick_runs=4,
    )


_DISCOUNTED = {"dyna_q.q.discount": DYNA_Q_PLANNING_DISCOUNT}

#: Runs behind claims that no figure shows (``bayesrl claims`` reads them from results/).
CLAIM_RUNS = (
    _dyna_q_run(_CP_DYNA_Q, "5h", "cart-pole", _CP, _FIG56_SETTINGS, _DISCOUNTED),
    _dyna_q_run(
        _ARM_DYNA_Q,
        "5j",
        "planar arm",
        _ARM,
        _FIG57_SETTINGS,
        {**_DISCOUNTED, "dyna_q.planning_actions": ARM_DYNA_Q_PLANNING_ACTIONS},
    ),
)

CLAIMS = (
    Claim(
        id="5a",
        section="sec. 5.3.2",
        thesis="Visual inspection of the performance of BOA shows that many of the selected "
        "policies, which are unrelated according to the squared exponential kernel, produce "
        "similar action sequences [...] This redundant search is completely avoided when "
        "generalization is controlled by the BBK.",
        metric="mountain car: return after 200 episodes",
        predicate="boa-bbk better than boa-se",
        checks=(Check(final(_MC, "boa-bbk"), "better", final(_MC, "boa-se")),),
    ),
    Claim(
        id="5b",
        section="sec. 5.3.2",
        thesis="Once accurate domain models are available MBOA immediately finds an optimal "
        "policy. [...] With poor models, the performance of the MBOA algorithm degrades. [...] "
        "the performance of MBOA is no longer better than the performance of standard BOA with "
        "the model-free BBK.",
        # "Immediately" is read per episode: the curve's first point (x = eval_every) is the
        # mean of episodes 1-10, the initial design's random policy among them.
        metric="mountain car: the first experience episode that reaches the goal within 200 "
        "steps; final return",
        predicate="mboa-hand's first solving episode <= 10 (median); mboa not better than boa-bbk",
        checks=(
            Check(first_solved(_MC, "mboa-hand"), "<=", 10.0),
            Check(final(_MC, "boa-bbk"), "not below", final(_MC, "mboa")),
        ),
    ),
    Claim(
        id="5c",
        section="sec. 5.3.2",
        thesis="We show the performance of this combination, using the BBK as the kernel "
        "function for the MBOA algorithm, labeled Combined [...] The results are comparable to "
        "the case where MBOA has access to high quality domain models.",
        metric="mountain car: return after 200 episodes",
        predicate="mboa-bbk comparable to mboa-hand",
        checks=(Check(final(_MC, "mboa-bbk"), "comparable", final(_MC, "mboa-hand")),),
    ),
    Claim(
        id="5d",
        section="sec. 5.3.2",
        thesis="we have excluded the other model-free methods from the graph because they fail "
        "to improve within 200 episodes",
        metric="mountain car: last minus first curve value of each run",
        predicate="IQM improvement <= 10 for olpomdp and q-cmac",
        checks=(
            Check(improvement(_MC, "olpomdp"), "<=", 10.0),
            Check(improvement(_MC, "q-cmac"), "<=", 10.0),
        ),
    ),
    Claim(
        id="5e",
        section="sec. 5.3.3",
        thesis="MBOA is able to compensate for the domain model errors and exhibits the best "
        "performance [...] the behavior based kernel does outperform BOA with squared "
        "exponential kernel and it is competitive with the performance of MBOA.",
        metric="acrobot: return after 200 episodes",
        predicate="mboa not below any other method; boa-bbk better than boa-se and comparable "
        "to mboa",
        checks=(
            *(
                Check(final(_AC, "mboa"), "not below", final(_AC, other))
                for other in ("boa-se", "boa-bbk", "dyna-q", "mboa-bbk", "cma-es", "olpomdp")
            ),
            Check(final(_AC, "boa-bbk"), "better", final(_AC, "boa-se")),
            Check(final(_AC, "boa-bbk"), "comparable", final(_AC, "mboa")),
        ),
    ),
    Claim(
        id="5f",
        section="sec. 5.3.3",
        thesis="We were unable to construct accurate linear domain models for this task. "
        "Consequently, the DYNA-Q algorithm is unable to find a good policy. [...] combining "
        "the BBK with MBOA does not yield improved performance. The performance is comparable "
        "to MBOA.",
        metric="acrobot: return after 200 episodes",
        predicate="dyna-q worse than mboa; mboa-bbk comparable to mboa",
        checks=(
            Check(final(_AC, "dyna-q"), "worse", final(_AC, "mboa")),
            Check(final(_AC, "mboa-bbk"), "comparable", final(_AC, "mboa")),
        ),
    ),
    Claim(
        id="5g",
        section="sec. 5.3.4",
        thesis="MBOA effectively employs the models to rapidly identify the optimal policy. "
        "[...] BOA consistently identifies a policy which balances the pole for the full 1000 "
        "steps. Q-Learning and OLPOMDP require at least 1250 episodes before similar "
        "performance is achieved.",
        metric="cart-pole: median episodes until the curve balances the pole for 1000 steps",
        predicate="<= 30 for mboa and boa-bbk; >= 1250 for q-cmac and olpomdp",
        checks=(
            Check(solved_at(_CP, "mboa"), "<=", 30.0),
            Check(solved_at(_CP, "boa-bbk"), "<=", 30.0),
            Check(solved_at(_CP, "q-cmac"), ">=", 1250.0),
            Check(solved_at(_CP, "olpomdp"), ">=", 1250.0),
        ),
    ),
    Claim(
        id="5h",
        section="sec. 5.3.4",
        thesis="LSPI converges faster but cannot match the performance of either the BOA or "
        "MBOA algorithm. [...] After 30 episodes the DYNA-Q algorithm has found a solution "
        "comparable to that of MBOA.",
        metric="cart-pole: return after 1500 episodes; return at 30 episodes",
        predicate="lspi worse than boa-bbk and mboa; dyna-q comparable to mboa at x=30 "
        f"(dyna-q planning with discount {DYNA_Q_PLANNING_DISCOUNT}, its own run)",
        checks=(
            Check(final(_CP, "lspi"), "worse", final(_CP, "boa-bbk")),
            Check(final(_CP, "lspi"), "worse", final(_CP, "mboa")),
            Check(at(_CP_DYNA_Q, "dyna-q", 30), "comparable", at(_CP, "mboa", 30)),
        ),
    ),
    Claim(
        id="5i",
        section="sec. 5.3.5",
        thesis="The generalization of the divergence-based kernel, BOA(BBK), is particularly "
        "powerful in this case. [...] The agent fixes on an optimal policy almost immediately. "
        "[...] The other model-free alternatives require 1000 episodes before converging to "
        "the same result.",
        metric="planar arm: median episodes until the solved return",
        predicate="<= 50 for boa-bbk and mboa; >= 1000 for olpomdp, q-cmac and cma-es",
        checks=(
            Check(solved_at(_ARM, "boa-bbk"), "<=", 50.0),
            Check(solved_at(_ARM, "mboa"), "<=", 50.0),
            *(
                Check(solved_at(_ARM, other), ">=", 1000.0)
                for other in ("olpomdp", "q-cmac", "cma-es")
            ),
        ),
    ),
    Claim(
        id="5j",
        section="sec. 5.3.5",
        thesis="DYNA-Q found a policy comparable to the MBOA algorithm, but required more "
        "experience.",
        metric="planar arm: final return; episodes until the solved return",
        predicate="dyna-q's final return comparable to mboa's; its median episodes >= mboa's "
        f"(dyna-q planning with discount {DYNA_Q_PLANNING_DISCOUNT} and the actions it took, "
        "its own run)",
        checks=(
            Check(final(_ARM_DYNA_Q, "dyna-q"), "comparable", final(_ARM, "mboa")),
            Check(solved_at(_ARM_DYNA_Q, "dyna-q"), ">=", solved_at(_ARM, "mboa")),
        ),
    ),
    Claim(
        id="5k",
        section="sec. 5.3.6",
        thesis="All other implementations, including MBOA combined with the BBK, show no "
        "improvement in 300 episodes. [...] By contrast, after 300 episodes MBOA has found a "
        "balancing policy.",
        metric="bicycle: discounted return after 300 episodes (a fall costs 10); improvement",
        predicate="mboa's final return >= -1 (no fall); improvement <= 1 for boa-bbk, mboa-bbk "
        "and dyna-q",
        checks=(
            Check(final(_BI, "mboa"), ">=", THRESHOLDS["bicycle"]),
            *(
                Check(improvement(_BI, other), "<=", 1.0)
                for other in ("boa-bbk", "mboa-bbk", "dyna-q")
            ),
        ),
    ),
)

#: Changes of ours past the thesis's method, judged by its claims (``bayesrl claims``).
IMPROVEMENTS = (
    Improvement(
        settings={"bo.acq.cma_start": "both"},
        claims=("5b", "5c", "5e", "5f", "5g", "5h", "5i", "5j", "5k"),
        why="CMA-ES maximises MBOA's acquisition from a random start and from the best "
        "evaluated or Sobol point, and keeps the higher (the default starts at random only, "
        "and on fig5.6's cart-pole stays on log EI's plateau; docs/decisions.md); judged by "
        "every claim on an MBOA algorithm, the others' results read from the figure's own",
        affects=("mboa", "mboa-hand", "mboa-bbk"),
    ),
)
