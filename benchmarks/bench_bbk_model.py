"""How well the return GP predicts held-out policies: SE kernel against the behaviour kernel
with either estimator between evaluated policies (``bo.bbk_gram``: importance or own) and
either estimator of the KLs (``bo.bbk_divergence``: log-ratio, the thesis's, or
rao-blackwell, the per-state KL sums; a kernel row is named gram/divergence), and the
behaviour kernel over pooled states (``bo.bbk_states=pooled``, row ``pooled``).

For each domain: n policies θ ~ U[−1, 1]^d with one episode each, generated as in
``bench_bo.py`` (same seed, horizon and data), are the training data. The GP is fitted
exactly as in one BO iteration (``BOSettings()`` defaults, α by its ``alpha_mode``). It then
predicts ``N_TEST`` new uniformly random policies, whose "true" return is the mean of
``TEST_EPISODES`` fresh episodes. Printed per kernel:

- ``corr``, ``rmse``: Pearson correlation and root-mean-square error of the posterior mean
  against the held-out returns;
- ``|z|<2``: the fraction of held-out returns within two posterior standard deviations
  (about 0.95 for a calibrated model; near 0 when the variance collapsed);
- ``shrunk``: the fraction of test points whose cross-covariances the behaviour kernel
  shrank, because with the raw estimates their joint covariance with the data is not valid
  (see ``BehaviourKernel``; before the shrinkage, GPyTorch clamped a negative variance
  there);
- ``clamped``: the fraction whose predictive variance GPyTorch still clamped to its floor;
- ``top-10``: the mean true return of the 10 test policies with the highest posterior mean.

The last lines are the RMSE of the own-state kernel's default (importance/rao-blackwell) over
its previous default's (importance/log-ratio), and of the pooled kernel over the own-state
default's, averaged over the domains (measured in the same run; below 1 is better).

Run: ``.venv/bin/python benchmarks/bench_bbk_model.py``.
"""

from __future__ import annotations

import dataclasses
import warnings
from typing import Any

import numpy as np
import torch
from gpytorch.kernels import Kernel, ScaleKernel

from bayesrl.envs.rollout import rollout
from bayesrl.inference.return_gp import fit_return_gp
from bayesrl.models.return_gp import BehaviourKernel, return_gp, squared_exponential_kernel
from bayesrl.policies.bo import behaviour_kernel_for
from bench_bo import SETTINGS, make_data

torch.set_num_threads(1)

#: (env id, training policies, core arguments): the arm twice, ours and fig5.7's linear arm.
DOMAINS: tuple[tuple[str, int, dict[str, Any]], ...] = (
    ("bayesrl/PlanarArm-v0", 60, {}),
    ("bayesrl/PlanarArm-v0", 60, {"kinematics": "linear", "reward_mode": "squared-distance"}),
    ("bayesrl/CartPole-v0", 60, {}),
    ("bayesrl/MountainCar-v0", 100, {}),
)
N_TEST = 100
TEST_EPISODES = 5
TEST_SEED = 5
KERNELS = (
    "se",
    "own/log-ratio",
    "importance/log-ratio",
    "own/rao-blackwell",
    "importance/rao-blackwell",
    "pooled",
)
PREVIOUS = "importance/log-ratio"


def evaluate(env_id: str, n: int, core_kwargs: dict[str, Any]) -> dict[str, dict[str, float]]:
    data = make_data(env_id, n, **core_kwargs)
    rng = np.random.default_rng(TEST_SEED)
    test = rng.uniform(-1.0, 1.0, size=(N_TEST, data.policy.dim))
    truth = rollout(data.core, data.policy, test, TEST_EPISODES, rng, data.horizon).mean_returns()
    x = torch.as_tensor(test, dtype=torch.float64)[:, None, :]
    rows: dict[str, dict[str, float]] = {}
    for name in KERNELS:
        kernel: Kernel
        if name == "se":
            kernel = squared_exponential_kernel(data.policy.dim, SETTINGS.rho)
        elif name == "pooled":
            settings = dataclasses.replace(SETTINGS, bbk_states="pooled")
            kernel = ScaleKernel(behaviour_kernel_for(data.policy, data.bank, settings))
        else:
            gram, divergence = name.split("/")
            settings = dataclasses.replace(
                SETTINGS, bbk_states="own", bbk_gram=gram, bbk_divergence=divergence
            )
            kernel = ScaleKernel(behaviour_kernel_for(data.policy, data.bank, settings))
        model = fit_return_gp(return_gp(data.train_x, data.train_y, kernel, None))
        shrunk = 0.0
        if isinstance(kernel, ScaleKernel) and isinstance(kernel.base_kernel, BehaviourKernel):
            behaviour = kernel.base_kernel
            model.eval()
            with torch.no_grad():
                d = behaviour._new_divergences(x[:, 0], torch.zeros(N_TEST, dtype=torch.bool))
                factor = behaviour._cross_shrink(d)
            shrunk = float((factor < 1).double().mean()) if factor is not None else 0.0
        with torch.no_grad(), warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="Negative variance values detected")
            latent = model.posterior(x)
        mean = latent.mean.squeeze().numpy()
        variance = latent.variance.squeeze().numpy()
        sd = np.sqrt(variance)
        floor = variance.min()
        rows[name] = {
            "corr": float(np.corrcoef(mean, truth)[0, 1]),
            "rmse": float(np.sqrt(np.mean((mean - truth) ** 2))),
            "within_2sd": float(np.mean(np.abs(truth - mean) < 2 * sd)),
            "shrunk": shrunk,
            "clamped": float(np.mean(variance <= floor * (1 + 1e-6))) if floor < 1e-6 else 0.0,
            "top10": float(truth[np.argsort(-mean)[:10]].mean()),
        }
    print(
        f"\n{env_id}{''.join(f' {k}={v}' for k, v in core_kwargs.items())}, n = {n} training "
        f"policies; held-out truth: mean {truth.mean():.1f}, "
        f"sd {truth.std():.1f}, best {truth.max():.1f}"
    )
    print(
        f"{'kernel':<26}{'corr':>7}{'rmse':>9}{'|z|<2':>8}{'shrunk':>8}{'clamped':>9}{'top-10':>9}"
    )
    for name, r in rows.items():
        print(
            f"{name:<26}{r['corr']:>7.3f}{r['rmse']:>9.1f}{r['within_2sd']:>8.2f}"
            f"{r['shrunk']:>8.2f}{r['clamped']:>9.2f}{r['top10']:>9.1f}"
        )
    return rows


def main() -> None:
    print(
        f"bench_bbk_model: return-GP prediction of {N_TEST} held-out random policies "
        f"(truth: mean of {TEST_EPISODES} episodes), BOSettings defaults "
        f"(bbk_gram={SETTINGS.bbk_gram!r}, bbk_divergence={SETTINGS.bbk_divergence!r}, "
        f"alpha_mode={SETTINGS.alpha_mode!r})"
    )
    results = [evaluate(env_id, n, kwargs) for env_id, n, kwargs in DOMAINS]
    default = f"{SETTINGS.bbk_gram}/{SETTINGS.bbk_divergence}"
    ratio = float(np.mean([r[default]["rmse"] / r[PREVIOUS]["rmse"] for r in results]))
    pooled = float(np.mean([r["pooled"]["rmse"] / r[default]["rmse"] for r in results]))
    print(f"\nbench_bbk_model: {default} / {PREVIOUS} rmse ratio = {ratio:.3f}")
    print(f"bench_bbk_model: pooled / {default} rmse ratio = {pooled:.3f}")


if __name__ == "__main__":
    main()
