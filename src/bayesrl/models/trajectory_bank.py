"""The trajectory bank: the observed policies' trajectories as the behaviour kernel reads them.

A :class:`TrajectoryBank` holds, per trajectory, the policy features φ(s_t), the actions a_t
and the mask of real steps, padded to a common horizon as torch tensors, with the parameter
vector of the policy that produced it; what the divergence estimators of
:mod:`bayesrl.models.divergence` need to evaluate log π(a_t | s_t, θ) for any θ. It is built
from the roll-out engine's :class:`~bayesrl.envs.rollout.Trajectories` and grows as the BO
loop evaluates policies.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import NDArray

from bayesrl.envs.rollout import Trajectories

#: ``features(observations ... x obs_dim) -> ... x n_features``: φ(s), e.g. ``core.features``.
FeatureFn = Callable[[NDArray[np.float64]], NDArray[np.float64]]


@dataclass
class TrajectoryBank:
    """The trajectories of n observed policies, flat, for the divergence estimators.

    Layout: the N trajectories of all policies are rows of one flat array, labelled by
    ``owner``; policy i owns ``E_i = (owner == i).sum() ≥ 1`` rows, in any order, so E may
    differ between policies without padding whole policies. Steps are padded to the longest
    trajectory T; padded steps have ``mask`` false, zero features and zero actions (finite
    log-probabilities, so they can be masked out without NaNs in gradients).

    The constructor converts the arrays to torch tensors (float64, int64 actions for
    discrete policies, bool mask) and checks their shapes. A bank with n = 0 is valid (a
    Bayesian-optimisation run before its first evaluation) but the estimators reject it.

    Attributes:
        features: ``N x T x F`` φ(s_t) at each step.
        actions: ``N x T`` (one softmax controller), ``N x T x k`` (k controllers, int64) or
            ``N x T x action_dim`` (linear-Gaussian, float64), as sampled.
        mask: ``N x T``, true for real steps.
        owner: ``N`` index in ``[0, n)`` of the policy that generated each trajectory.
        theta: ``n x d`` parameters θ_i of the observed policies.
        log_likelihood: ``N`` the policy part of log P(ξ | θ_owner(ξ)), Σ_t mask · log π.
    """

    features: torch.Tensor
    actions: torch.Tensor
    mask: torch.Tensor
    owner: torch.Tensor
    theta: torch.Tensor
    log_likelihood: torch.Tensor

    def __post_init__(self) -> None:
        self.features = torch.as_tensor(self.features, dtype=torch.float64)
        actions = torch.as_tensor(self.actions)
        self.actions = actions.to(torch.float64 if actions.is_floating_point() else torch.int64)
        self.mask = torch.as_tensor(self.mask).to(torch.bool)
        self.owner = torch.as_tensor(self.owner).to(torch.int64)
        self.theta = torch.as_tensor(self.theta, dtype=torch.float64)
        self.log_likelihood = torch.as_tensor(self.log_likelihood, dtype=torch.float64)
        if self.features.ndim != 3:
            raise ValueError(f"features must be N x T x F, got shape {tuple(self.features.shape)}")
        if self.theta.ndim != 2:
            raise ValueError(f"theta must be n x d, got shape {tuple(self.theta.shape)}")
        n_traj, horizon = self.features.shape[:2]
        checks = {
            "actions": (tuple(self.actions.shape[:2]), (n_traj, horizon)),
            "mask": (tuple(self.mask.shape), (n_traj, horizon)),
            "owner": (tuple(self.owner.shape), (n_traj,)),
            "log_likelihood": (tuple(self.log_likelihood.shape), (n_traj,)),
        }
        for name, (got, expected) in checks.items():
            if got != expected:
                raise ValueError(f"{name} has shape {got}, expected {expected}")
        if self.actions.ndim not in (2, 3):
            raise ValueError(
                f"actions must be N x T or N x T x k, got shape {tuple(self.actions.shape)}"
            )
        n = self.n_policies
        if n_traj and (int(self.owner.min()) < 0 or int(self.owner.max()) >= n):
            raise ValueError(f"owner must index the {n} rows of theta")
        if bool((self.counts == 0).any()):
            missing = torch.nonzero(self.counts == 0).flatten().tolist()
            raise ValueError(
                f"owner: every policy needs a trajectory, policies {missing} have none"
            )

    @property
    def n_policies(self) -> int:
        """n, the number of observed policies."""
        return int(self.theta.shape[0])

    @property
    def n_trajectories(self) -> int:
        """N, the number of trajectories of all policies."""
        return int(self.features.shape[0])

    @property
    def horizon(self) -> int:
        """T, the padded number of steps."""
        return int(self.features.shape[1])

    @property
    def counts(self) -> torch.Tensor:
        """``n`` int64: E_i, the number of trajectories of each policy."""
        return torch.bincount(self.owner, minlength=self.n_policies)

    def policies(self, start: int, stop: int | None = None) -> TrajectoryBank:
        """A new bank of policies ``start`` … ``stop − 1`` (to the last by default) and their
        trajectories, renumbered from 0; the steps keep this bank's padding."""
        stop = self.n_policies if stop is None else stop
        if not 0 <= start < stop <= self.n_policies:
            raise ValueError(
                f"policies [{start}, {stop}) must be a non-empty range within the bank's "
                f"{self.n_policies}"
            )
        rows = (self.owner >= start) & (self.owner < stop)
        return TrajectoryBank(
            features=self.features[rows],
            actions=self.actions[rows],
            mask=self.mask[rows],
            owner=self.owner[rows] - start,
            theta=self.theta[start:stop],
            log_likelihood=self.log_likelihood[rows],
        )

    @classmethod
    def from_trajectories(
        cls, trajectories: Trajectories | Sequence[Trajectories], features: FeatureFn
    ) -> TrajectoryBank:
        """Build a bank from roll-outs; every row of each record's ``theta`` is a policy.

        Args:
            trajectories: one :class:`~bayesrl.envs.rollout.Trajectories` (its
                ``theta_index`` says which of its P policies generated each episode) or a
                sequence of them (e.g. one per observed policy); policies are numbered in
                order, record by record.
            features: φ(s), normally the core's ``features``; evaluated at s_0 … s_{T−1}.

        Returns:
            A bank whose ``log_likelihood`` is the recorded behaviour log-probability
            Σ_t mask · ``log_probs`` of each episode.

        Raises:
            ValueError: if ``trajectories`` is empty or a policy of a record has no episode.
        """
        records = [trajectories] if isinstance(trajectories, Trajectories) else trajectories
        if len(records) == 0:
            raise ValueError("trajectories must contain at least one Trajectories record")
        banks = [_bank_from_record(record, features) for record in records]
        bank = banks[0]
        for other in banks[1:]:
            bank = _concatenate(bank, other)
        return bank

    def append(
        self, trajectories: Trajectories | Sequence[Trajectories], features: FeatureFn
    ) -> None:
        """Add newly evaluated policies in place (policy indices continue after n).

        Args:
            trajectories: as for :meth:`from_trajectories`.
            features: φ(s), as for :meth:`from_trajectories`.

        Raises:
            ValueError: if the new trajectories have other feature, parameter or action
                shapes than the bank. The step axis is padded to the longer of the two.
        """
        merged = _concatenate(self, TrajectoryBank.from_trajectories(trajectories, features))
        self.features, self.actions, self.mask = merged.features, merged.actions, merged.mask
        self.owner, self.theta = merged.owner, merged.theta
        self.log_likelihood = merged.log_likelihood


def _bank_from_record(record: Trajectories, features: FeatureFn) -> TrajectoryBank:
    phi = np.asarray(features(record.observations[:, :-1]), dtype=np.float64)
    if phi.ndim != 3 or phi.shape[:2] != record.mask.shape:
        raise ValueError(
            f"features must map B x (T+1) x obs_dim observations to B x T x F, "
            f"got shape {phi.shape} for mask shape {record.mask.shape}"
        )
    theta = np.atleast_2d(np.asarray(record.theta, dtype=np.float64))
    counts = np.bincount(record.theta_index, minlength=len(theta))
    if len(counts) > len(theta) or np.any(counts == 0):
        raise ValueError(
            f"trajectories: every row of theta needs an episode and theta_index must index "
            f"the {len(theta)} rows, got episode counts {counts.tolist()}"
        )
    actions = np.where(_broadcast_mask(record.mask, record.actions), record.actions, 0)
    return TrajectoryBank(
        features=torch.from_numpy(np.where(record.mask[..., None], phi, 0.0)),
        actions=torch.from_numpy(actions),
        mask=torch.from_numpy(record.mask),
        owner=torch.from_numpy(np.asarray(record.theta_index, dtype=np.int64)),
        theta=torch.from_numpy(theta),
        log_likelihood=torch.from_numpy(np.where(record.mask, record.log_probs, 0.0).sum(axis=1)),
    )


def _broadcast_mask(mask: NDArray[np.bool_], actions: NDArray[np.generic]) -> NDArray[np.bool_]:
    return mask.reshape(mask.shape + (1,) * (actions.ndim - 2))


def _pad_steps(x: torch.Tensor, horizon: int) -> torch.Tensor:
    pad = torch.zeros((x.shape[0], horizon - x.shape[1], *x.shape[2:]), dtype=x.dtype)
    return torch.cat([x, pad], dim=1)


def _concatenate(first: TrajectoryBank, second: TrajectoryBank) -> TrajectoryBank:
    """``first`` then ``second``; ``second``'s policies are renumbered after ``first``'s."""
    for name, a, b in (
        ("features", first.features.shape[2:], second.features.shape[2:]),
        ("theta", first.theta.shape[1:], second.theta.shape[1:]),
        ("actions", first.actions.shape[2:], second.actions.shape[2:]),
    ):
        if a != b:
            raise ValueError(
                f"{name}: trailing shape {tuple(b)} does not match the bank's {tuple(a)}"
            )
    if first.actions.dtype != second.actions.dtype:
        raise ValueError(
            f"actions: dtype {second.actions.dtype} does not match the bank's {first.actions.dtype}"
        )
    horizon = max(first.horizon, second.horizon)
    return TrajectoryBank(
        features=torch.cat([_pad_steps(b.features, horizon) for b in (first, second)]),
        actions=torch.cat([_pad_steps(b.actions, horizon) for b in (first, second)]),
        mask=torch.cat([_pad_steps(b.mask, horizon) for b in (first, second)]),
        owner=torch.cat([first.owner, second.owner + first.n_policies]),
        theta=torch.cat([first.theta, second.theta]),
        log_likelihood=torch.cat([first.log_likelihood, second.log_likelihood]),
    )
