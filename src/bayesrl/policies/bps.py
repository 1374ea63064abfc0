"""Bayesian Policy Search over role-based team policies (thesis ch. 4, algorithms 6–7).

The loop of algorithm 6, with the role DP prior of :mod:`bayesrl.models.role_prior`:

1. act ``episodes_per_iteration`` battles with the current policy (line 2) and store them
   with that behaviour policy (line 3);
2. sample q(θ, c, φ) ∝ Û(θ) ∏ G0(θ_j) P(c | φ) for ``draws`` steps (lines 5–8, algorithm 7,
   :func:`bayesrl.inference.role_prior.fit_role_posterior`);
3. execute the draw maximising Û (line 9, eq. 4.11), and repeat.

:class:`BayesianPolicySearch` also learns from expert play (:meth:`~BayesianPolicySearch.
observe` the expert's battles, then :meth:`~BayesianPolicySearch.infer`), and starts a new
task from roles learned on earlier ones (sec. 4.4, :func:`transferred_roles`). The
fixed-structure baselines BPS-Independent and BPS-Single are the same loop with
``structure="independent"`` or ``"single"``.

Choices where the thesis is silent: the first policy is θ = 0 (uniform over valid actions)
without transfer, and each new unit playing the role of its most similar transferred unit
with transfer. Without transfer every sampling run starts from "every unit in its own
slot", each slot's parameters at the unit's current θ_{c_u}, so that merging roles (which
Gibbs moves do easily) rather than splitting them (which they rarely do: a fresh slot's
parameters come from G0) is what the chain must find. With transfer it starts from the
current policy's roles, so transferred roles are reused unless new ones do better.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import arviz as az
import numpy as np
from tqdm.auto import tqdm

from bayesrl.envs.battle import (
    ACTION_FEATURE_NAMES,
    N_ACTION_FEATURES,
    UNIT_FEATURE_NAMES,
    BattleCore,
    evaluate,
    play,
)
from bayesrl.inference.role_prior import (
    Battles,
    ImportanceDiagnostics,
    RoleExperience,
    SelectedPolicy,
    fit_role_posterior,
    importance_diagnostics,
    nearest_transferred_roles,
    select_policy,
)
from bayesrl.models.role_prior import (
    Estimator,
    Structure,
    TransferredRoles,
    build_role_prior,
    fixed_assignments,
)
from bayesrl.utils import FloatArray, check_choice, check_integer, check_positive

SearchEstimator = Literal["ordinary", "weighted", "auto"]
ESTIMATORS: tuple[SearchEstimator, ...] = ("ordinary", "weighted", "auto")


@dataclass(frozen=True)
class BPSSettings:
    """Settings of Bayesian Policy Search. Defaults are ours (the thesis gives none)."""

    structure: Structure = "dp"
    """Role structure: dp (sampled), independent (one role per unit), single (one role)."""
    episodes_per_iteration: int = 10
    """n, battles acted with each selected policy (alg. 6, line 2)."""
    draws: int = 100
    """T, MCMC draws per iteration from which the policy is selected (alg. 6, line 5)."""
    tune: int = 100
    """Tuning steps before the draws (NUTS step size and mass matrix)."""
    max_treedepth: int = 4
    """NUTS tree-depth cap: at most 2^max_treedepth − 1 leapfrog steps per draw."""
    max_roles: int | None = None
    """Role slots of the task (the DP truncation); None: one per unit."""
    sigma: float = 3.0
    """Standard deviation of G0 = N(0, σ²I) over role parameters."""
    alpha: float = 1.0
    """DP concentration α of eq. 4.7."""
    estimator: SearchEstimator = "ordinary"
    """Importance-sampling estimate of Û: ordinary (unnormalised), weighted (Shelton) or
    auto (ours: ordinary while every stored battle was observed, weighted once BPS has
    played its own; :attr:`BayesianPolicySearch.estimator`). Ordinary learns from expert
    battles, where the weighted estimate is flat; from BPS's own battles the ordinary Û
    rests on one battle chosen by its weight, not its return
    (:attr:`BPSIteration.importance`). Auto did not beat ordinary on fig4.6's transfer
    (2 runs, docs/decisions.md), so ordinary stays the default."""
    eval_episodes: int = 20
    """Fresh battles that score each selected policy (not experience)."""

    def __post_init__(self) -> None:
        check_choice("structure", self.structure, ("dp", "independent", "single"))
        check_choice("estimator", self.estimator, ESTIMATORS)
        check_integer("episodes_per_iteration", self.episodes_per_iteration, minimum=1)
        check_integer("draws", self.draws, minimum=1)
        check_integer("tune", self.tune, minimum=0)
        check_integer("max_treedepth", self.max_treedepth, minimum=1)
        check_integer("eval_episodes", self.eval_episodes, minimum=1)
        if self.max_roles is not None:
            check_integer("max_roles", self.max_roles, minimum=1)
        check_positive("sigma", self.sigma)
        check_positive("alpha", self.alpha)


@dataclass(frozen=True)
class Evaluation:
    """A policy's score on fresh battles: mean total reward and fraction won."""

    mean_return: float
    win_rate: float
    episodes: int


@dataclass
class BPSIteration:
    """One pass of algorithm 6: experience so far, the selected policy and its score."""

    episodes: int
    policy: SelectedPolicy
    evaluation: Evaluation
    idata: az.InferenceData | None = field(default=None, repr=False)
    importance: ImportanceDiagnostics | None = None
    """The weights behind the selected policy's Û (None before the first inference)."""
    estimator: Estimator | None = None
    """The Û estimator of this inference (None before the first inference)."""


def unit_names(core: BattleCore) -> list[str]:
    """Friendly units named by type and index: ``archer0``, …, ``ballista5``."""
    return [f"{kind}{u}" for u, kind in enumerate(core.unit_types[: core.n_friendly])]


def transferred_roles(
    policy: SelectedPolicy, unit_features: FloatArray, frozen: bool = True
) -> TransferredRoles:
    """The roles a selected policy uses, as the prior of a new task (sec. 4.4).

    Only occupied roles travel, renumbered in order of first use; the source units'
    features and assignments come along so the kernel-weighted CRP (eq. 4.8) can map new
    units to the roles of similar old ones.
    """
    used = list(dict.fromkeys(policy.assignment.tolist()))
    relabel = {old: new for new, old in enumerate(used)}
    return TransferredRoles(
        theta=np.asarray(policy.theta[used]),
        unit_features=np.asarray(unit_features, dtype=float),
        assignments=np.array([relabel[c] for c in policy.assignment.tolist()]),
        frozen=frozen,
    )


class BayesianPolicySearch:
    """Algorithm 6 with the role-based prior of algorithm 7 on one battle task.

    Args:
        core: the battle.
        settings: :class:`BPSSettings`.
        transferred: roles from earlier tasks (sec. 4.4); dp structure only.
        seed: seeds the battles and the sampler.
    """

    def __init__(
        self,
        core: BattleCore,
        settings: BPSSettings | None = None,
        transferred: TransferredRoles | None = None,
        seed: int = 0,
    ) -> None:
        self.core = core
        self.settings = settings or BPSSettings()
        if transferred is not None and self.settings.structure != "dp":
            raise ValueError(
                f"transferred roles need structure='dp', got {self.settings.structure!r}"
            )
        self.transferred = transferred
        self.rng = np.random.default_rng(seed)
        self.unit_features = np.asarray(core.unit_features(), dtype=float)
        self.experience = RoleExperience(self.unit_features, core.return_bounds())
        self.own_episodes = 0
        """Stored battles played by this search (:meth:`act`), not observed."""
        self.policy = self._initial_policy()
        self.history: list[BPSIteration] = []

    @property
    def n_units(self) -> int:
        return int(self.unit_features.shape[0])

    def _initial_policy(self) -> SelectedPolicy:
        if self.transferred is None:
            theta = np.zeros((1, N_ACTION_FEATURES))
            return SelectedPolicy(theta, np.zeros(self.n_units, dtype=int), np.zeros(0), np.nan)
        assignment = nearest_transferred_roles(self.unit_features, self.transferred)
        return SelectedPolicy(self.transferred.theta, assignment, np.zeros(0), np.nan)

    # -- acting ------------------------------------------------------------------------

    def act(self, n: int) -> Battles:
        """Play ``n`` battles with the current policy and store them (alg. 6, lines 2–3)."""
        theta_units = self.policy.theta_units
        battles = play(self.core, theta_units, n, self.rng)
        self.experience.add(battles, theta_units)
        self.own_episodes += n
        return battles

    def observe(self, battles: Battles, theta_units: FloatArray) -> None:
        """Store battles played by another log-linear policy (e.g. an expert's)."""
        self.experience.add(battles, theta_units)

    def evaluate(self, n: int | None = None, policy: SelectedPolicy | None = None) -> Evaluation:
        """Score ``policy`` (default: the current one) on ``n`` fresh battles."""
        n = self.settings.eval_episodes if n is None else check_integer("n", n, minimum=1)
        chosen = self.policy if policy is None else policy
        outcome = evaluate(self.core, chosen.theta_units, n, self.rng)
        return Evaluation(float(np.mean(outcome.returns)), float(np.mean(outcome.won)), n)

    # -- inference ---------------------------------------------------------------------

    @property
    def estimator(self) -> Estimator:
        """The Û estimator of the next inference: ``settings.estimator``, with ``"auto"``
        resolved by where the stored battles came from.

        ``"auto"`` (ours) is ``"ordinary"`` while every stored battle was observed
        (:meth:`observe`: an expert's demonstrations), and ``"weighted"`` once BPS has
        played its own (:meth:`act`). The thesis learns from 40 expert battles (sec. 4.5),
        all won: their returns are equal or nearly so, the weighted Û is then (nearly) the
        same for every θ, and only the ordinary one, which grows with the likelihood of the
        expert's actions, learns. From its own battles the ordinary Û follows the battle θ
        explains best, whatever its return, and the weighted one (the thesis's words,
        sec. 4.2) the best return (docs/decisions.md). Observed battles of a poor policy
        are the case neither serves: auto then imitates them.
        """
        chosen = self.settings.estimator
        if chosen != "auto":
            return chosen
        return "weighted" if self.own_episodes > 0 else "ordinary"

    def _n_new_slots(self) -> int:
        s = self.settings
        return {"dp": s.max_roles or self.n_units, "independent": self.n_units, "single": 1}[
            s.structure
        ]

    def _initvals(self) -> dict[str, Any]:
        """The chain's start (see the module docstring): the current policy's state with
        transferred roles, else every unit in its own slot at its current parameters."""
        s = self.settings
        current = self.policy.theta_units
        n_old = self.transferred.n_roles if self.transferred is not None else 0
        slots = self._n_new_slots()
        theta_new = np.zeros((slots, current.shape[1]))
        if self.transferred is not None:
            # Keep the current assignment: new slots hold the current draw's parameters
            # where it has them (after the first inference), else G0's mean.
            held = self.policy.theta[n_old:]
            theta_new[: len(held)] = held[:slots]
            assignment = self.policy.assignment.copy()
            if self.transferred.frozen:
                return {"theta_new": theta_new, "assignment": assignment}
            theta = np.concatenate([self.transferred.theta, theta_new])
            return {"theta": theta, "assignment": assignment}
        if s.structure == "single":
            theta_new[0] = current.mean(axis=0)
            return {"theta": theta_new}
        k = min(slots, self.n_units)
        theta_new[:k] = current[:k]
        if s.structure == "independent":
            return {"theta": theta_new}
        assignment = np.minimum(np.arange(self.n_units), slots - 1)
        return {"theta": theta_new, "assignment": assignment}

    def infer(self, progressbar: bool = False) -> BPSIteration:
        """Sample q (alg. 7) from all stored battles and select by eq. 4.11."""
        s = self.settings
        data, estimator = self.experience.data(), self.estimator
        model = build_role_prior(
            data,
            max_roles=self._n_new_slots(),
            sigma=s.sigma,
            alpha=s.alpha,
            structure=s.structure,
            estimator=estimator,
            transferred=self.transferred,
            action_feature_names=ACTION_FEATURE_NAMES,
            unit_feature_names=UNIT_FEATURE_NAMES,
            unit_names=unit_names(self.core),
        )
        idata = fit_role_posterior(
            model,
            draws=s.draws,
            tune=s.tune,
            seed=int(self.rng.integers(2**31)),
            initvals=self._initvals(),
            progressbar=progressbar,
            max_treedepth=s.max_treedepth,
        )
        fixed = None if s.structure == "dp" else fixed_assignments(s.structure, self.n_units)
        self.policy = select_policy(idata, fixed)
        iteration = BPSIteration(
            self.experience.n_episodes,
            self.policy,
            self.evaluate(),
            idata,
            importance_diagnostics(self.policy.theta_units, data),
            estimator,
        )
        self.history.append(iteration)
        return iteration

    def run(
        self,
        episodes: int,
        progress: bool = False,
        on_iteration: Callable[[BPSIteration], None] | None = None,
    ) -> list[BPSIteration]:
        """Algorithm 6 until ``episodes`` more battles of experience have been gathered.

        Returns the iterations, the first scoring the starting policy at the experience
        already stored (0 without expert data); ``on_iteration`` as in :meth:`search_until`.
        """
        check_integer("episodes", episodes, minimum=0)
        start = BPSIteration(self.experience.n_episodes, self.policy, self.evaluate())
        target = self.experience.n_episodes + episodes
        return [start, *self.search_until(target, progress, on_iteration)]

    def search_until(
        self,
        total: int,
        progress: bool = False,
        on_iteration: Callable[[BPSIteration], None] | None = None,
    ) -> list[BPSIteration]:
        """Algorithm 6's loop (act, then infer) until ``total`` battles are stored.

        ``on_iteration(iteration)`` is called after each inference: a checkpoint hook (a
        run killed after it goes on from :meth:`state` with :meth:`restore` and this method
        to the numbers of an uninterrupted one). Returns the new iterations only (none if
        ``total`` battles are stored already).
        """
        check_integer("total", total, minimum=0)
        iterations: list[BPSIteration] = []
        n = self.settings.episodes_per_iteration
        left = max(total - self.experience.n_episodes, 0)
        with tqdm(total=left, disable=not progress, desc="BPS", unit="episode") as bar:
            while self.experience.n_episodes < total:
                batch = min(n, total - self.experience.n_episodes)
                self.act(batch)
                iterations.append(self.infer())
                if on_iteration is not None:
                    on_iteration(iterations[-1])
                bar.update(batch)
        return iterations

    # -- saving ------------------------------------------------------------------------

    def state(self) -> dict[str, Any]:
        """Everything :meth:`restore` needs to go on exactly from here: the stored battles
        with their behaviour policies, the current policy and the generator's state
        (numpy arrays, builtins and this package's classes: what
        :class:`~bayesrl.experiments.base.CellState` saves). ``history`` is not in it. It
        holds this search's own objects, not copies: save (pickle) or deep-copy it before
        this search goes on, or the restored one shares its stored battles."""
        return {
            "rng": self.rng.bit_generator.state,
            "experience": self.experience,
            "own_episodes": self.own_episodes,
            "policy": self.policy,
        }

    def restore(self, state: Mapping[str, Any]) -> None:
        """Go on from a :meth:`state` of a search on the same battle (same units), whose
        settings and transferred roles this one was built with.

        Raises:
            ValueError: if ``state`` is not a search state of this battle's units.
        """
        experience, policy = state.get("experience"), state.get("policy")
        if not isinstance(experience, RoleExperience) or not isinstance(policy, SelectedPolicy):
            raise ValueError(
                "state must hold a RoleExperience and a SelectedPolicy (a "
                f"BayesianPolicySearch.state()), got keys {sorted(state)}"
            )
        if not np.array_equal(experience.unit_features, self.unit_features):
            raise ValueError(
                f"state's units ({experience.unit_features.shape[0]} with other features) are "
                f"not this battle's ({self.n_units})"
            )
        self.rng.bit_generator.state = state["rng"]
        self.experience = experience
        self.own_episodes = int(state["own_episodes"])
        self.policy = policy
