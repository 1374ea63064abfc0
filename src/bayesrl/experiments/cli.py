"""The ``bayesrl`` command line.

``bayesrl demo`` rolls out each environment's hand-written reference controller and a batch
of uniformly random policies from the thesis's policy class on the batched cores, and
prints their returns: a first look at every domain and at how far a learner must go.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence

import numpy as np

from bayesrl.envs import ENVIRONMENTS, make_core
from bayesrl.policies import policy_for, rollout
from bayesrl.policies.reference import reference_controller, run_controller

#: Shorter episode caps for the demo where the thesis's are long (bicycle: 60,000 steps).
DEMO_MAX_STEPS = {"bayesrl/Bicycle-v0": 5000}


def demo(episodes: int, seed: int) -> str:
    """Return the demo's table: mean ± sd return of the reference and of random policies."""
    lines = [
        f"{'environment':<24}{'d':>5}{'reference return':>22}{'random-policy return':>24}"
        f"{'ref. length':>13}",
    ]
    seeds = np.random.SeedSequence(seed).spawn(len(ENVIRONMENTS))
    for env_id, seq in zip(ENVIRONMENTS, seeds, strict=True):
        kwargs = {"max_steps": DEMO_MAX_STEPS[env_id]} if env_id in DEMO_MAX_STEPS else {}
        core = make_core(env_id, **kwargs)
        rng = np.random.default_rng(seq)
        ref = run_controller(core, reference_controller(core), episodes, rng)
        policy = policy_for(core)
        thetas = rng.uniform(-1.0, 1.0, size=(episodes, policy.dim))
        rand = rollout(core, policy, thetas, 1, rng)
        r_ref, r_rand = ref.returns(), rand.returns()
        lines.append(
            f"{env_id:<24}{policy.dim:>5}"
            f"{r_ref.mean():>13.1f} ± {r_ref.std():<6.1f}"
            f"{r_rand.mean():>15.1f} ± {r_rand.std():<6.1f}"
            f"{ref.lengths.mean():>13.0f}"
        )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="bayesrl", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p_demo = sub.add_parser("demo", help="roll out reference and random policies on every env")
    p_demo.add_argument("--episodes", type=int, default=16, help="episodes per controller")
    p_demo.add_argument("--seed", type=int, default=0, help="master seed")
    args = parser.parse_args(argv)

    if args.command == "demo":
        if args.episodes <= 0:
            print(f"bayesrl: --episodes must be positive, got {args.episodes}", file=sys.stderr)
            return 2
        start = time.perf_counter()
        print(demo(args.episodes, args.seed))
        print(f"demo wall time: {time.perf_counter() - start:.1f} s")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
