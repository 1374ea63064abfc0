"""The person-in-the-loop expert of ch. 6: its buttons feed the posterior, its file resumes."""

from __future__ import annotations

import dataclasses
import io
import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from bayesrl.inference.preference import SamplerSettings
from bayesrl.policies.preference.domains import make_domain
from bayesrl.policies.preference.expert import AutomatedExpert
from bayesrl.policies.preference.human import HumanExpert, settings_from_dict, settings_to_dict
from bayesrl.policies.preference.learning import PreferenceDialogue, preference_learning
from bayesrl.policies.preference.pictures import query_animation, query_figure
from bayesrl.policies.preference.queries import QuerySettings

pytest.importorskip("ipywidgets")

SETTINGS = QuerySettings(
    n_candidates=4,
    ebc_posterior=16,
    ebc_prior=16,
    sampler=SamplerSettings(draws=60, tune=60, bank_size=8),
)


@pytest.fixture(scope="module")
def domain():
    return make_domain("mountain-car")


def _expert(domain, path: Path, **kw) -> HumanExpert:
    options = {"strategy": "qbd", "settings": SETTINGS, "seed": 7, "eval_episodes": 1}
    return HumanExpert(domain, path, min_look_seconds=0.0, **{**options, **kw})


def _lines(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_clicks_reach_the_posterior_and_the_file_and_a_resume_reproduces_them(
    domain, tmp_path: Path
) -> None:
    path = tmp_path / "answers.jsonl"
    human = _expert(domain, path)
    panel = human.widget  # builds the ipywidgets panel and draws the first query
    assert len(panel.children) == 8 and human._query_image.value[:4] == b"\x89PNG"
    first = human.query
    human.buttons["left"].click()
    tie_query = human.query
    human.buttons["can't tell"].click()
    assert human.query is not tie_query  # a tie drops the query, a new one is selected
    human.buttons["right"].click()

    # The answers are y = 1 (left is ξ_i), then 0; the tie is not in D.
    assert human.dialogue.responses == [1, 0]
    assert list(human.dialogue.posterior.bank.y) == [1, 0]
    assert len(human.dialogue.posterior.history) == 2
    assert human.checkpoint.n_queries == 2
    np.testing.assert_array_equal(human.dialogue.queries[0].start, first.start)

    # The same answers given to the learner directly, with the same seed: the same posterior.
    direct = PreferenceDialogue(domain, "qbd", SETTINGS, np.random.default_rng(7))
    for y in (1, None, 0):
        direct.propose()
        direct.answer(y)
    np.testing.assert_array_equal(direct.posterior.samples, human.dialogue.posterior.samples)

    # Every answer is on file as it came, after the session line.
    header, *answers = _lines(path)
    assert header["kind"] == "session" and header["seed"] == 7 and header["strategy"] == "qbd"
    assert [(a["answer"], a["y"]) for a in answers] == [
        ("left", 1),
        ("can't tell", None),
        ("right", 0),
    ]
    np.testing.assert_allclose(answers[0]["start"], first.start)

    # A closed notebook loses nothing: the file alone rebuilds the state, and it goes on.
    resumed = HumanExpert.resume(path, min_look_seconds=0.0, eval_episodes=1)
    assert resumed.dialogue.responses == [1, 0] and len(resumed.answers) == 3
    np.testing.assert_array_equal(
        resumed.dialogue.posterior.samples, human.dialogue.posterior.samples
    )
    np.testing.assert_array_equal(resumed.query.start, human.query.start)
    np.testing.assert_array_equal(resumed.checkpoint.theta_map, human.checkpoint.theta_map)
    resumed.answer("left")
    assert _lines(path)[-1]["query"] == 4 and resumed.dialogue.responses == [1, 0, 1]


def test_the_automated_expert_stands_in_through_the_same_path(domain, tmp_path: Path) -> None:
    """The stand-in's answers are the expert's on those queries, saved like a person's."""
    human = _expert(domain, tmp_path / "a.jsonl", strategy="random", n_queries=2)
    expert = AutomatedExpert(domain, SETTINGS.sigma_r, SETTINGS.expert_sims)
    human.answer_with(expert, 5, np.random.default_rng(11))
    assert human.done and human.query is None and len(human.answers) == 2
    with pytest.raises(RuntimeError, match="done"):
        human.answer("left")
    assert all(b.disabled for b in human.widget.children[3].children)
    # The same learner and expert, driven by hand with the same two generators.
    direct = PreferenceDialogue(domain, "random", SETTINGS, np.random.default_rng(7))
    expert_rng = np.random.default_rng(11)
    for _ in range(2):
        direct.answer(expert.answer(direct.propose(), expert_rng))
    ys = [a["y"] for a in _lines(tmp_path / "a.jsonl")[1:]]
    assert human.dialogue.responses == ys == direct.responses
    np.testing.assert_array_equal(human.dialogue.posterior.samples, direct.posterior.samples)


def test_the_dialogue_is_the_loop_of_preference_learning(domain) -> None:
    """preference_learning is propose / the automated expert / answer, drawn in that order."""
    rng = np.random.default_rng(5)
    maps = [cp.theta_map for cp in preference_learning(domain, "random", SETTINGS, 2, rng)]
    rng = np.random.default_rng(5)
    dialogue = PreferenceDialogue(domain, "random", SETTINGS, rng)
    expert = AutomatedExpert(domain, SETTINGS.sigma_r, SETTINGS.expert_sims)
    by_hand = [dialogue.checkpoint.theta_map]
    for _ in range(2):
        query = dialogue.propose()
        assert dialogue.propose() is query  # pending until answered
        by_hand.append(dialogue.answer(expert.answer(query, rng)).theta_map)
    np.testing.assert_array_equal(np.array(maps), np.array(by_hand))


def test_bad_answers_and_other_sessions_are_refused(domain, tmp_path: Path) -> None:
    path = tmp_path / "s.jsonl"
    human = _expert(domain, path, strategy="random")
    with pytest.raises(ValueError, match="answer must be one of 'left', 'right', \"can't tell\""):
        human.answer("up")
    with pytest.raises(ValueError, match="y must be 1"):
        human.dialogue.answer(2)
    human.answer("can't tell")
    with pytest.raises(ValueError, match=r"holds another session \(seed: file 7, given 8\)"):
        _expert(domain, path, strategy="random", seed=8)
    # A file whose recorded query is not what the learner replays is refused.
    lines = path.read_text().splitlines()
    record = json.loads(lines[1])
    record["start"] = [0.0, 0.0]
    path.write_text("\n".join([lines[0], json.dumps(record)]) + "\n")
    with pytest.raises(ValueError, match="line 2: the replayed query starts at"):
        HumanExpert.resume(path)
    path.write_text("\n".join([lines[0], json.dumps({**record, "answer": "up"})]) + "\n")
    with pytest.raises(ValueError, match="line 2: answer 'up' is not one of"):
        HumanExpert.resume(path)
    (tmp_path / "other.jsonl").write_text('{"kind": "answer"}\n')
    with pytest.raises(ValueError, match="not a HumanExpert session file"):
        HumanExpert.resume(tmp_path / "other.jsonl")
    with pytest.raises(ValueError, match="strategy must be one of"):
        PreferenceDialogue(domain, "best", SETTINGS, np.random.default_rng(0))  # type: ignore[arg-type]
    with pytest.raises(RuntimeError, match="call propose"):
        PreferenceDialogue(domain, "random", SETTINGS, np.random.default_rng(0)).answer(1)


def test_settings_survive_the_session_file() -> None:
    assert settings_from_dict(json.loads(json.dumps(settings_to_dict(SETTINGS)))) == SETTINGS


def test_a_session_file_older_than_ebc_ratio_resumes_at_the_thesis_ratio(
    domain, tmp_path: Path
) -> None:
    """Files written before the key existed hold no ebc_ratio: they are the thesis's ratio,
    and resume as such (not at today's default), query for query."""
    path = tmp_path / "old.jsonl"
    prior = dataclasses.replace(SETTINGS, ebc_ratio="prior")
    human = _expert(domain, path, strategy="ebc", settings=prior)
    human.answer("left")
    lines = _lines(path)
    del lines[0]["settings"]["ebc_ratio"]
    path.write_text("".join(json.dumps(line) + "\n" for line in lines))
    resumed = HumanExpert.resume(path, min_look_seconds=0.0, eval_episodes=1)
    assert resumed.settings.ebc_ratio == "prior" and resumed.dialogue.responses == [1]
    np.testing.assert_array_equal(resumed.query.start, human.query.start)
    _expert(domain, path, strategy="ebc", settings=prior)  # the settings it was made with
    predictive = dataclasses.replace(SETTINGS, ebc_ratio="predictive")
    with pytest.raises(ValueError, match="holds another session \\(settings: file"):
        _expert(domain, path, strategy="ebc", settings=predictive)


def test_query_pictures_show_both_trajectories_on_shared_axes(domain) -> None:
    dialogue = PreferenceDialogue(domain, "random", SETTINGS, np.random.default_rng(1))
    query = dialogue.propose()
    names = domain.core.observation_names
    fig = query_figure(query, names, "q")
    axes = np.array(fig.axes).reshape(-1, 2)
    assert axes.shape == (len(names) + 1, 2)  # x, v, then the action
    for r, (left, right) in enumerate(axes):
        assert left.get_ylim() == right.get_ylim()
        if r < len(names):  # the state rows start at the common start state
            np.testing.assert_allclose(left.lines[0].get_ydata(), query.obs_i[:, r])
            np.testing.assert_allclose(right.lines[0].get_ydata(), query.obs_j[:, r])
            assert left.lines[0].get_ydata()[0] == right.lines[0].get_ydata()[0]
    gif = Image.open(io.BytesIO(query_animation(query, names)))
    assert gif.format == "GIF" and gif.n_frames == domain.K + 1
    with pytest.raises(ValueError, match="must name the query's 2 observed state variables"):
        query_figure(query, ("x",))
