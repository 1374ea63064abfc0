"""Policy search on the thesis's chapter-5 benchmarks (figs. 5.4–5.8).

Every algorithm gets the same budget of episodes of experience on the same domain and, for
the direct-search methods, the same policy space (the thesis's softmax over φ(s), the
linear-Gaussian policy on cart-pole) in the box [−1, 1]^d. At every ``eval_every`` episodes
the policy the algorithm would recommend at that point is run for ``eval_episodes`` fresh
episodes; their mean return is the curve's value. Evaluation episodes are not experience.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from tqdm.auto import tqdm

from bayesrl.envs import make_core
from bayesrl.envs.core import BatchedCore
from bayesrl.envs.rollout import evaluate
from bayesrl.errors import ConfigError
from bayesrl.experiments.base import CellResult, Experiment, Figure, in_range, positive_int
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
from bayesrl.utils import check_integer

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
        return THRESHOLDS[self.env] if math.isnan(self.threshold) else self.threshold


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
    env_id, kwargs = ENV_SPECS[config.env]
    core: BatchedCore = make_core(env_id, **kwargs)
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

    The value at x is the mean return of ``eval_episodes`` fresh episodes of the policy
    recommended by the last checkpoint with at most x episodes of experience.
    """
    problem = make_problem(config)
    learner, settings_key = LEARNERS[algorithm]
    learn_rng, eval_rng = rng.spawn(2)
    grid = list(range(config.eval_every, config.episodes + 1, config.eval_every))
    rows: list[tuple[float, float]] = []

    def record(x: int, checkpoint: Checkpoint) -> None:
        value = evaluate(
            problem.core,
            checkpoint.controller,
            config.eval_episodes,
            eval_rng,
            problem.max_steps,
            problem.gamma,
        )
        rows.append((float(x), value))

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
    return CellResult(
        rows=rows,
        metrics={
            "episodes_to_threshold": reached[0] if reached else None,
            "final_value": rows[-1][1],
        },
    )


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
    x_label="episodes of experience",
    value_label="return of the recommended policy",
    value_definition=(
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

FIGURES = (
    Figure(
        id="fig5.4",
        title="mountain car: BOA (SE, BBK), MBOA (poor, hand features), Combined; 40 runs",
        experiment="policy-search",
        algorithms=(*_THESIS_METHODS, "mboa-hand", "mboa-bbk", *_MODEL_FREE),
        settings={"env": "mountain-car", "episodes": 200, "eval_every": 10},
        runs=40,
        quick_settings={**_QUICK, "episodes": 40},
        quick_runs=4,
    ),
    Figure(
        id="fig5.5",
        title="acrobot: BOA (SE, BBK), MBOA, Combined, model-free baselines; 40 runs",
        experiment="policy-search",
        algorithms=(*_THESIS_METHODS, "mboa-bbk", *_MODEL_FREE, "lspi"),
        settings={"env": "acrobot", "episodes": 200, "eval_every": 10},
        runs=40,
        quick_settings={**_QUICK, "episodes": 40},
        quick_runs=4,
    ),
    Figure(
        id="fig5.6",
        title="cart-pole: MBOA and BOA-BBK balance in ~30 episodes, Q/OLPOMDP need >= 1250",
        experiment="policy-search",
        algorithms=(*_THESIS_METHODS, *_MODEL_FREE, "lspi"),
        settings={"env": "cartpole", "episodes": 1500, "eval_every": 50},
        runs=20,
        quick_settings={**_QUICK, "episodes": 60},
        quick_runs=4,
    ),
    Figure(
        id="fig5.7",
        title="planar arm: BBK fixes on a near-optimal policy almost immediately",
        experiment="policy-search",
        algorithms=(*_THESIS_METHODS, *_MODEL_FREE),
        settings={"env": "arm", "episodes": 1200, "eval_every": 50},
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
        },
        runs=20,
        quick_settings={**_QUICK, "episodes": 30, "horizon": 2000, "eval_episodes": 2},
        quick_runs=4,
    ),
)
