"""Policy parameterisations, the roll-out engine and (later) the agents and baselines."""

from bayesrl.policies.parametric import (
    LinearGaussianPolicy,
    Policy,
    SoftmaxPolicy,
    array_namespace,
    policy_for,
)
from bayesrl.policies.rollout import Trajectories, rollout, simulate

__all__ = [
    "LinearGaussianPolicy",
    "Policy",
    "SoftmaxPolicy",
    "Trajectories",
    "array_namespace",
    "policy_for",
    "rollout",
    "simulate",
]
