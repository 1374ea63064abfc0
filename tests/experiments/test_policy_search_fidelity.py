"""Ch. 5 fidelity: the thesis's online curves, the bicycle's torque, mountain car's start and
the linear arm in the thesis figures."""

from __future__ import annotations

import numpy as np
import pytest

from bayesrl.envs.rollout import rollout, run_controller
from bayesrl.errors import ConfigError
from bayesrl.experiments.base import apply_settings
from bayesrl.experiments.policy_search import (
    ARM_LINEAR_THRESHOLD,
    EXPERIMENT,
    THRESHOLDS,
    ExperienceRecorder,
    first_solved_episode,
    make_problem,
    run_cell,
)
from bayesrl.experiments.registry import get_figure
from bayesrl.policies.baselines.direct_search import RandomSearchSettings, random_search


def _config(**settings: object):  # type: ignore[no-untyped-def]
    return apply_settings(EXPERIMENT.default_config(), settings)


def test_the_recorder_sees_every_experience_episode_and_its_return() -> None:
    """Random search's incumbent estimate after x episodes is the best return of the first x
    episodes it ran: the recorder must hold exactly those returns, in order."""
    config = _config(env="cartpole", episodes=12, value="online", gamma=0.97)
    problem = make_problem(config)
    assert isinstance(problem.core, ExperienceRecorder)
    checkpoints = list(random_search(problem, RandomSearchSettings(), np.random.default_rng(0)))
    returns = problem.core.returns
    assert problem.core.n_episodes == checkpoints[-1].episodes == 12
    for cp in checkpoints:
        assert cp.info is not None
        assert returns[: cp.episodes].max() == pytest.approx(cp.info["incumbent_estimate"])
    # The same episodes on the bare core give the same discounted returns (common seeds).
    thetas = np.random.default_rng(5).uniform(-1, 1, size=(3, problem.policy.dim))
    recorder = ExperienceRecorder(problem.core.core, gamma=0.97)
    bare = rollout(problem.core.core, problem.policy, thetas, 2, np.random.default_rng(9))
    rollout(recorder, problem.policy, thetas, 2, np.random.default_rng(9))
    np.testing.assert_allclose(recorder.returns, bare.returns(0.97).reshape(-1), rtol=1e-12)


def test_online_curve_is_the_mean_return_of_the_episodes_run() -> None:
    settings = {"env": "cartpole", "episodes": 12, "eval_every": 4, "eval_episodes": 3}
    online = run_cell(
        _config(**settings, value="online"), "random-search", np.random.default_rng(1)
    )
    incumbent = run_cell(_config(**settings), "random-search", np.random.default_rng(1))
    assert [x for x, _ in online.rows] == [x for x, _ in incumbent.rows] == [4.0, 8.0, 12.0]
    # The online value is the mean of the returns of the episodes in (x - 4, x], replayed
    # here from the same learner seed.
    config = _config(**settings, value="online")
    problem = make_problem(config)
    learn_rng, _ = np.random.default_rng(1).spawn(2)
    list(random_search(problem, config.random_search, learn_rng))
    returns = problem.core.returns
    expected = [returns[i : i + 4].mean() for i in (0, 4, 8)]
    np.testing.assert_allclose([v for _, v in online.rows], expected, rtol=1e-12)
    assert online.rows != incumbent.rows
    # The first solving episode is read from those same returns; the incumbent curve runs
    # no recorder, so it has none.
    first = online.metrics["first_solved_episode"]
    assert first == first_solved_episode(returns, config.solved_return)
    assert "first_solved_episode" not in incumbent.metrics


def test_first_solved_episode_counts_from_one_and_includes_the_threshold() -> None:
    assert first_solved_episode(np.array([-400.0, -250.0, -200.0, -120.0]), -200.0) == 3
    assert first_solved_episode(np.array([-130.0]), -200.0) == 1
    assert first_solved_episode(np.array([-400.0, -201.0]), -200.0) is None
    assert first_solved_episode(np.array([]), -200.0) is None


def test_thesis_figures_plot_online_curves_and_the_thesis_bicycle() -> None:
    for fig in ("fig5.4", "fig5.5", "fig5.6", "fig5.7", "fig5.8"):
        assert get_figure(fig).settings["value"] == "online"
    config = _config(**get_figure("fig5.8").settings)
    core = make_problem(config).core
    assert isinstance(core, ExperienceRecorder)
    torques = np.unique(np.abs(core.core.actions[:, 0]))  # type: ignore[attr-defined]
    np.testing.assert_allclose(torques, [0.0, 1.0])  # T in {-1, 0, 1} (sec. 5.3.6)
    default = make_problem(_config(env="bicycle")).core
    np.testing.assert_allclose(np.unique(np.abs(default.actions[:, 0])), [0.0, 2.0])  # type: ignore[attr-defined]


def test_fig54_starts_mountain_car_at_the_valley_floor() -> None:
    # Sec. 5.3.2: "accelerate a car from a fixed position at the base of a hill". The
    # figure's episodes all start at x = -pi/6 (the minimum of the hill's height sin 3x),
    # v = 0; the experiment's default keeps Gymnasium's x ~ U[-0.6, -0.4].
    fig = _config(**get_figure("fig5.4").settings)
    starts = make_problem(fig).core.reset(64, np.random.default_rng(0))[:, :2]
    np.testing.assert_array_equal(starts, np.tile([-np.pi / 6, 0.0], (64, 1)))
    assert -np.pi / 6 == pytest.approx(
        np.arange(-1.2, 0.6, 1e-4)[np.argmin(np.sin(3 * np.arange(-1.2, 0.6, 1e-4)))], abs=1e-4
    )
    default = make_problem(_config(env="mountain-car")).core.reset(64, np.random.default_rng(0))
    assert default[:, 0].min() >= -0.6 and default[:, 0].max() <= -0.4
    assert np.unique(default[:, 0]).size == 64


def test_fig54_policy_box_holds_a_policy_that_solves_mountain_car() -> None:
    # The thesis bounds every policy parameter to [-1, 1] (sec. 5.3.1); the feature scale is
    # ours. At fig5.4's speed scale the box's edge holds energy pumping (push with the
    # motion) near-deterministic: it reaches the goal within the solved line's 200 steps.
    # With the speed cap 0.07 as the scale the same parameters leave it too random to.
    theta = np.zeros((2, 8))
    theta[1, 1], theta[0, 1] = 1.0, -1.0  # logit(right) - logit(left) = 2 v / scale
    returns = {}
    for name, settings in (
        ("fig5.4", get_figure("fig5.4").settings),
        ("cap", {**get_figure("fig5.4").settings, "mountain_car_speed_scale": 0.07}),
    ):
        problem = make_problem(_config(**settings))
        runs = problem.run_policies(
            np.repeat(theta.reshape(1, -1), 32, 0), np.random.default_rng(5)
        )
        returns[name] = float(runs.mean_returns().mean())
    solved = _config(**get_figure("fig5.4").settings).solved_return
    assert returns["fig5.4"] > solved + 30 and returns["cap"] < solved - 100, returns
    core = make_problem(_config(**get_figure("fig5.4").settings)).core.core
    np.testing.assert_allclose(core.features(np.array([[-0.5, 0.005]]))[0, 1], 0.5)
    with pytest.raises(ConfigError, match="mountain_car_speed_scale must lie in"):
        _config(env="mountain-car", mountain_car_speed_scale=0.5).validate()


def test_fig57_runs_the_thesis_linear_arm_with_its_own_solved_return() -> None:
    # Sec. 5.3.5: "the transition and reward function of the arm task are linear functions".
    fig = _config(**get_figure("fig5.7").settings)
    core = make_problem(fig).core.core  # inside the online curve's ExperienceRecorder
    assert (core.kinematics, core.reward_mode) == ("linear", "squared-distance")
    assert fig.solved_return == ARM_LINEAR_THRESHOLD
    default = _config(env="arm")
    assert make_problem(default).core.kinematics == "forward"
    assert default.solved_return == THRESHOLDS["arm"]
    # The threshold separates the reference controller from random torques on the linear arm.
    rng = np.random.default_rng(3)
    reference = run_controller(core, core.reference_controller(), 32, rng).rewards.sum(axis=1)
    flips = run_controller(core, lambda obs, r: r.integers(0, 2, (len(obs), 3)), 32, rng)
    assert reference.min() > ARM_LINEAR_THRESHOLD > flips.rewards.sum(axis=1).max()


@pytest.mark.parametrize(
    ("figure", "run_id", "claim_id", "planning_actions"),
    [
        ("fig5.6", "claim5h-dyna-q", "5h", "uniform"),
        ("fig5.7", "claim5j-dyna-q", "5j", "taken"),
    ],
)
def test_dyna_q_is_its_own_run_with_a_discounted_plan(
    figure: str, run_id: str, claim_id: str, planning_actions: str
) -> None:
    # Undiscounted planning on fig5.6's cart-pole and fig5.7's arm overflows (the model never
    # terminates), so `reproduce` does not run dyna-q there; the claim reads it from its own
    # run, the figure's settings with a planning discount of 0.99 (and on the arm, where
    # planning with uniform actions diverges at 0.99 too, the actions it took), and the rest
    # from the figure.
    from bayesrl.experiments.claims import claim_specs
    from bayesrl.experiments.policy_search import CLAIM_RUNS, CLAIMS, DYNA_Q_PLANNING_DISCOUNT

    fig = get_figure(figure)
    assert "dyna-q" not in fig.algorithms and "mboa" in fig.algorithms
    (run,) = (r for r in CLAIM_RUNS if r.id == run_id)
    assert run.algorithms == ("dyna-q",) and run.runs == fig.runs
    departures = {"dyna_q.q.discount", "dyna_q.planning_actions"}
    assert {k: v for k, v in run.settings.items() if k not in departures} == fig.settings
    config = _config(**run.settings)
    assert config.dyna_q.q.discount == DYNA_Q_PLANNING_DISCOUNT == 0.99
    assert config.dyna_q.planning_actions == planning_actions
    default = _config(**fig.settings).dyna_q
    assert (default.q.discount, default.planning_actions) == (1.0, "uniform")
    assert f"discount={DYNA_Q_PLANNING_DISCOUNT}" in run.title
    (claim,) = (c for c in CLAIMS if c.id == claim_id)
    assert set(claim.sources) == {run_id, figure}
    assert run_id in claim_specs()[1]


@pytest.mark.parametrize("after_stop", ["incumbent", "carry"])
def test_online_curve_after_an_early_stop_is_the_kept_policy(
    monkeypatch: pytest.MonkeyPatch, after_stop: str
) -> None:
    """A search that stops early (as BO does at bo.max_policies) runs its kept policy from
    then on: the online curve's later points are that policy's return on eval_episodes fresh
    episodes, and the window that straddles the stop mixes the two."""
    from bayesrl.envs.rollout import evaluate
    from bayesrl.experiments import policy_search

    def stops_after_25(problem, settings, rng):  # type: ignore[no-untyped-def]
        for checkpoint in random_search(problem, settings, rng):
            if checkpoint.episodes > 25:
                return
            yield checkpoint

    monkeypatch.setitem(policy_search.LEARNERS, "random-search", (stops_after_25, "random_search"))
    settings = {"env": "cartpole", "episodes": 50, "eval_every": 10, "value": "online",
                "gamma": 0.97, "random_search.batch": 4}  # fmt: skip
    config = _config(**settings, online_after_stop=after_stop)
    rows = dict(run_cell(config, "random-search", np.random.default_rng(4)).rows)
    # The same learner and seeds again, by hand: its experience and the policy it keeps.
    problem = make_problem(_config(**settings))
    learn_rng, eval_rng = np.random.default_rng(4).spawn(2)
    last = list(stops_after_25(problem, config.random_search, learn_rng))[-1]
    returns = problem.core.returns
    assert last.episodes == 25 and len(returns) == 28  # batches of 4: episodes 25-28 ran
    np.testing.assert_allclose(rows[20.0], returns[10:20].mean())
    if after_stop == "carry":  # the code before the key: the last, partial window repeated
        np.testing.assert_allclose([rows[30.0], rows[40.0], rows[50.0]], returns[20:28].mean())
        return
    kept = evaluate(
        problem.core.core, last.controller, config.eval_episodes, eval_rng,
        problem.max_steps, problem.gamma,
    )  # fmt: skip
    np.testing.assert_allclose(rows[30.0], (returns[20:28].sum() + 2 * kept) / 10)
    np.testing.assert_allclose([rows[40.0], rows[50.0]], kept)
    assert kept != pytest.approx(returns[20:28].mean())
